"""``KeyframeProgressReward``: stage-wise progress reward from latent similarity to H stage targets (section III-B).

At reset a target source gives H targets per camera view. At every step the multi-view fusion similarity
``S_t(h) = sum_v w_v cos(z_t^v, target_h^v)`` of the new observation to the current target ``M_t`` is compared
with ``theta``; the stage advances by one when it is reached, and the reward is the step penalty plus the bonus
``G(n) = r_1 q^(n-1)`` of the stage just completed (the bonuses sum to ``total_bonus``). Completing all H stages is
success; optionally (``verified_key``, not the paper's rule) a success verified outside the reward completes them too.

The transform is a reward machine (Icarte et al., "Reward Machines", JAIR 2022) whose state is the stage ``M_t``:
it also writes the similarity of every observation to all H targets (``keyframe_similarities``), from which the
reward and next stage of a stored transition follow for any machine state, not only the one visited
(``counterfactual``, ``relabel_machine_state``: their counterfactual relabelling, CRM).

The episode state (targets, stage, last similarity, success) lives in the tensordict and is declared in the specs,
as TorchRL's stateful transforms do, so it survives partial resets of batched envs, is carried by collectors into
replay buffers, and ``forward`` on a stored transition recomputes its reward exactly as it was computed online.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from .._validation import finite_float, positive_int

# The paper's appendix table: per-task view weights (front, wrist) and similarity threshold; the protocol tasks,
# which the paper does not have, take the transform's defaults, and a task's difficulty variant takes its task's.
TASK_PRESETS: dict[str, dict] = {
    "petri_dish_delidding": {"view_weights": (0.5, 0.5), "threshold": 0.7},
    "centrifuge_tube_loading": {"view_weights": (0.4, 0.6), "threshold": 0.6},
    "liquid_transfer": {"view_weights": (0.3, 0.7), "threshold": 0.6},
    "tip_attachment": {"view_weights": (0.3, 0.7), "threshold": 0.8},
    "pipetting_protocol": {"view_weights": (0.5, 0.5), "threshold": 0.7},
    "sample_run": {"view_weights": (0.5, 0.5), "threshold": 0.7},
}
TASK_PRESETS["liquid_transfer_wide_tube"] = TASK_PRESETS["liquid_transfer"]
TASK_PRESETS["petri_dish_delidding_tight_grasp"] = TASK_PRESETS["petri_dish_delidding"]
TASK_PRESETS["pipetting_protocol_wide_tolerances"] = TASK_PRESETS["pipetting_protocol"]

# kf_torchrl's default stage rule beside the paper's presets: one setting for every task, no per-task tuning,
# chosen on development rollouts (held-out seeds 70000 on, not the reward benchmark's) of the lab tasks
# (docs/reward.md). The cells are the half of each view's grid cells that vary most across the demos' frames.
DEFAULT_RULE: dict = {"view_weights": (0.5, 0.5), "threshold": 0.5, "cell_quantile": 0.5}


def geometric_bonuses(horizon: int, total: float = 10.0, ratio: float = 1.3) -> torch.Tensor:
    """The H stage bonuses ``r_1 q^(n-1)``, n = 1..H, scaled so they sum to ``total``.

    Examples:
        >>> bonuses = geometric_bonuses(8)
        >>> round(bonuses.sum().item(), 6), round((bonuses[1] / bonuses[0]).item(), 6)
        (10.0, 1.3)
    """
    positive_int("horizon", horizon)
    finite_float("the bonus budget", total, minimum=0, inclusive=False)
    finite_float("the geometric ratio q", ratio, minimum=0, inclusive=False)
    powers = torch.tensor([ratio**n for n in range(horizon)], dtype=torch.float64)
    if not torch.isfinite(powers.sum()):
        raise ValueError(f"q = {ratio} over H = {horizon} stages overflows")
    return (total * powers / powers.sum()).float()


def fused_similarity(
    latents, targets, keys: Sequence[NestedKey], weights, centre=None, cell_masks=None
) -> torch.Tensor:
    """``sum_v w_v cos(z^v - c^v, t^v - c^v)`` over the last dim, for matching ``latents`` and ``targets`` per key.

    The similarity of the reward; recipes use it to score predicted targets the same way. With ``cell_masks`` (per
    key a ``[cells]`` mask over a grid latent laid out channels first, ``[C * cells]``, as the VQ encoder flattens
    its grid) each view's cosine is taken per cell, over its C channels, and averaged over the masked cells: a
    change confined to a few cells then moves the similarity as much as the cells it fills, where one cosine over
    the whole latent drowns it in the cells that never change.

    Examples:
        >>> z = {"a": torch.tensor([1.0, 0.0]), "b": torch.tensor([0.0, 1.0])}
        >>> fused_similarity(z, z, ("a", "b"), (0.3, 0.7)).item()
        1.0
        >>> grid = {"a": torch.tensor([1.0, 1.0, 1.0, 1.0])}  # 2 channels x 2 cells
        >>> other = {"a": torch.tensor([1.0, -1.0, 1.0, 1.0])}  # the second cell turned around
        >>> round(fused_similarity(grid, other, ("a",), (1.0,)).item(), 3)
        0.5
        >>> fused_similarity(grid, other, ("a",), (1.0,), cell_masks={"a": torch.tensor([False, True])}).item()
        0.0
    """
    total = 0.0
    for weight, key in zip(weights, keys):
        latent, target = latents[key].float(), targets[key].float()
        if centre is not None:
            latent, target = latent - centre[key], target - centre[key]
        if cell_masks is None:
            cosine = torch.nn.functional.cosine_similarity(latent, target, dim=-1)
        else:
            mask = cell_masks[key].float()
            cells = (-1, mask.shape[-1])
            cosine = torch.nn.functional.cosine_similarity(
                latent.unflatten(-1, cells), target.unflatten(-1, cells), dim=-2
            )
            cosine = (cosine * mask).sum(-1) / mask.sum()
        total = total + float(weight) * cosine
    return total


def varying_cells(latents: torch.Tensor, cells: int, centre: torch.Tensor | None = None, quantile: float = 0.5):
    """The cells of a grid latent (``[N, C * cells]``, channels first) that vary most across frames (say, every
    demo frame): a ``[cells]`` mask of those whose variance, summed over channels, is at least its ``quantile``
    over cells. No labels: the cells where the demos' scenes change, for ``fused_similarity``'s ``cell_masks``.

    Examples:
        >>> frames = torch.zeros(4, 2 * 4)  # 2 channels x 4 cells
        >>> frames[:, 3] = torch.arange(4.0)  # channel 0 of cell 3 changes
        >>> varying_cells(frames, cells=4, quantile=0.75).tolist()
        [False, False, False, True]
    """
    if not 0 <= quantile < 1:
        raise ValueError(f"quantile must be in [0, 1), got {quantile}")
    latents = latents.float() - (0 if centre is None else torch.as_tensor(centre).float())
    spread = latents.unflatten(-1, (-1, cells)).var(0).sum(0)
    return spread >= torch.quantile(spread, quantile)


class FixedTargets(TensorDictModuleBase):
    """A target source that gives every episode the same targets, e.g. the keyframes of one demonstration.

    Args:
        targets: a TensorDict (or dict) of one ``[H, D_v]`` tensor per latent key.
        targets_key: where the targets are written.

    Examples:
        >>> source = FixedTargets({"z": torch.eye(4)[:2]})  # H = 2 targets of a 4-d latent
        >>> source.out_keys
        [('keyframe_targets', 'z')]
        >>> out = source(TensorDict(batch_size=[3]))  # e.g. the reset tensordict of 3 envs
        >>> out["keyframe_targets", "z"].shape, out["keyframe_targets", "z"][2, 1].tolist()
        (torch.Size([3, 2, 4]), [0.0, 1.0, 0.0, 0.0])
        >>> source.to(torch.float64).targets["z"].dtype  # .to() converts the targets like a buffer
        torch.float64
    """

    def __init__(self, targets: TensorDictBase | dict, targets_key: NestedKey = "keyframe_targets"):
        super().__init__()
        self.targets = TensorDict(dict(targets.items()) if isinstance(targets, TensorDictBase) else targets, [])
        self.targets_key = targets_key
        self.in_keys, self.out_keys = [], [(targets_key, key) for key in self.targets.keys()]

    def _apply(self, fn, recurse=True):
        # The targets are a TensorDict, not a parameter or buffer, so nn.Module would not convert them: ``.to()``,
        # ``.double()``, ... apply to them as to a buffer (and they stay out of the state dict, as before).
        super()._apply(fn, recurse)
        self.targets = self.targets.apply(fn)
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.targets_key, self.targets.expand(tensordict.batch_size).clone())
        return tensordict


TargetSource = Callable[[TensorDictBase], TensorDictBase]
"""The target-source protocol: called with (a shallow copy of) the reset tensordict, which holds the initial
latents, it returns a tensordict holding one ``[*batch, H, D_v]`` entry per latent key under the transform's
``targets_key``. ``kf_torchrl.modules.GeneratorTargets`` (the default, the diffusion generator) and
``FixedTargets`` are such TensorDict modules; any callable with that behaviour works."""


class KeyframeProgressReward(Transform):
    """Stage-wise keyframe progress reward, as a TorchRL transform.

    Args:
        target_source: called at every reset (see ``TargetSource``): the generator (``GeneratorTargets``),
            ``FixedTargets`` (e.g. a demo's keyframes) or any callable that writes ``targets_key``.
        horizon: H, the number of stage targets.
        latent_keys: the per-view latents written by an encoding transform earlier in the pipeline, e.g.
            ``("image_latent", "wrist_image_latent")`` (front first).
        view_weights: ``w_v`` per latent key; ``threshold`` applies to their weighted sum of cosines.
        threshold: theta in (-1, 1]; the stage advances when ``S_t(M_t) >= threshold``. Or one theta per stage
            (H of them), e.g. set from held-out demos by ``demo_thresholds``.
        step_penalty: reward added every step (epsilon_step).
        total_bonus: sum of all stage bonuses.
        ratio: q, the ratio of consecutive stage bonuses.
        terminate_on_success: also set ``terminated`` and ``done`` once all stages are completed.
        centre: optional reference latent per latent key (e.g. the mean demo frame); cosines are then taken
            between ``z - centre`` and ``target - centre``. Latents whose static background dominates (as the VQ
            encoder's L2-normalised cells do) all have cosines near 1 to each other, which no threshold in the
            paper's range can separate; centring restores the contrast.
        verified_key: optional boolean entry of the step's tensordict that marks a success verified outside the
            reward (the env's ``is_success``, or a person's verdict on a robot, as the paper's ``human_verified``).
            On such a step the stages not yet reached are completed and their bonuses paid, so every verified
            success earns the full budget; without it, an episode that succeeds before matching its last targets
            forgoes their bonuses, and the reward pays it less than a failure that matched them all.
        cell_masks: optional ``[cells]`` mask per latent key of a grid latent (``[C * cells]``, channels first):
            each view's cosine is then taken per cell and averaged over the masked cells (``fused_similarity``),
            e.g. the cells that vary across the demos (``varying_cells``). None: one cosine over the whole latent,
            the paper's.
        reward_key: where the reward is written (it replaces the env's reward).
        targets_key, stage_key, similarity_key, success_key: where the episode state is kept.
        similarities_key: where the fused similarity of the observation to every one of the H targets is written
            (``[*batch, H]``; ``similarity_key`` holds the one of them the stage selects); it is what
            ``counterfactual`` reads, so a stored transition can be relabelled under any machine state.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> targets = TensorDict({"z": torch.eye(4)[:2]}, [])  # H = 2 targets of a 4-d latent
        >>> reward = KeyframeProgressReward(FixedTargets(targets), horizon=2, latent_keys=("z",),
        ...                                 view_weights=(1.0,), threshold=0.9)
        >>> state = reward._reset(TensorDict(), TensorDict({"z": torch.zeros(4)}))
        >>> step = TensorDict({"z": torch.eye(4)[0], "reward": torch.zeros(1), "done": torch.zeros(1, dtype=torch.bool),
        ...                    "terminated": torch.zeros(1, dtype=torch.bool)})
        >>> out = reward._step(state, step)
        >>> out["keyframe_stage"].item(), round(out["reward"].item(), 3)
        (1, 4.298)
        >>> out["keyframe_similarities"].tolist()  # to target 0 and target 1
        [1.0, 0.0]
        >>> stored = TensorDict({"keyframe_stage": torch.tensor([0]), "next": out}, [])
        >>> crm = reward.counterfactual(stored)  # the same step, had the episode been at stage m = 0, 1, 2
        >>> crm["next", "keyframe_stage"].squeeze(-1).tolist()
        [1, 1, 2]
        >>> [round(r, 3) for r in crm["next", "reward"].flatten().tolist()]
        [4.298, -0.05, -0.05]
    """

    def __init__(
        self,
        target_source: TargetSource,
        horizon: int = 8,
        latent_keys: Sequence[NestedKey] = ("image_latent", "wrist_image_latent"),
        view_weights: Sequence[float] = (0.5, 0.5),
        threshold: float | Sequence[float] = 0.7,
        step_penalty: float = -0.05,
        total_bonus: float = 10.0,
        ratio: float = 1.3,
        terminate_on_success: bool = False,
        centre: TensorDictBase | dict | None = None,
        verified_key: NestedKey | None = None,
        cell_masks: TensorDictBase | dict | None = None,
        reward_key: NestedKey = "reward",
        targets_key: NestedKey = "keyframe_targets",
        stage_key: NestedKey = "keyframe_stage",
        similarity_key: NestedKey = "keyframe_similarity",
        success_key: NestedKey = "keyframe_success",
        similarities_key: NestedKey = "keyframe_similarities",
    ):
        latent_keys = list(latent_keys)
        if len(view_weights) != len(latent_keys) or not latent_keys:
            raise ValueError(f"one view weight per latent key: got {len(view_weights)} weights for keys {latent_keys}")
        if any(not math.isfinite(w) or w < 0 for w in view_weights) or sum(view_weights) <= 0:
            raise ValueError(f"view weights must be finite, >= 0 and not all zero, got {tuple(view_weights)}")
        per_stage = isinstance(threshold, Sequence)
        thetas = [float(theta) for theta in threshold] if per_stage else [float(threshold)]
        if not all(math.isfinite(theta) and -1 < theta <= 1 for theta in thetas):
            raise ValueError(f"threshold theta must be in (-1, 1], got {threshold!r}")
        if per_stage and len(thetas) != horizon:
            raise ValueError(f"one threshold per stage: got {len(thetas)} for horizon {horizon}")
        finite_float("step_penalty", step_penalty)
        if not callable(target_source):
            raise TypeError(f"target_source must be callable, got {type(target_source).__name__}")
        super().__init__(
            in_keys=latent_keys,
            out_keys=[reward_key, targets_key, stage_key, similarity_key, success_key, similarities_key],
        )
        self.target_source = target_source
        self.horizon, self.step_penalty = horizon, float(step_penalty)
        self.threshold = tuple(thetas) if per_stage else thetas[0]
        # Kept out of the state dict, as the centre is; None: one theta, compared as a float as it always was.
        self.stage_thresholds = torch.tensor(thetas) if per_stage else None
        self.terminate_on_success, self.verified_key = terminate_on_success, verified_key
        self.reward_key, self.targets_key, self.stage_key = reward_key, targets_key, stage_key
        self.similarity_key, self.success_key, self.similarities_key = similarity_key, success_key, similarities_key
        self.register_buffer("view_weights", torch.tensor(view_weights, dtype=torch.float32))
        self.register_buffer("bonuses", geometric_bonuses(horizon, total_bonus, ratio))
        if centre is not None:
            missing = [key for key in latent_keys if key not in centre.keys()]
            if missing:
                raise ValueError(f"centre has no entry for the latent keys {missing}")
        self.centre = None if centre is None else {key: torch.as_tensor(centre[key]).float() for key in latent_keys}
        if cell_masks is not None:
            missing = [key for key in latent_keys if key not in cell_masks.keys()]
            if missing:
                raise ValueError(f"cell_masks has no entry for the latent keys {missing}")
            if any(not torch.as_tensor(cell_masks[key]).any() for key in latent_keys):
                raise ValueError("every cell mask must keep at least one cell")
        self.cell_masks = (
            None if cell_masks is None else {key: torch.as_tensor(cell_masks[key]).bool() for key in latent_keys}
        )

    def _apply(self, fn, recurse=True):
        # The centre, the cell masks and the per-stage thresholds are tensors kept out of the state dict (checkpoints
        # of envs stay as they were), so nn.Module would not convert them: ``.to()`` applies to them as to buffers.
        super()._apply(fn, recurse)
        if self.centre is not None:
            self.centre = {key: fn(value) for key, value in self.centre.items()}
        if self.cell_masks is not None:
            self.cell_masks = {key: fn(value) for key, value in self.cell_masks.items()}
        if self.stage_thresholds is not None:
            self.stage_thresholds = fn(self.stage_thresholds)
        return self

    @classmethod
    def from_preset(cls, task: str, target_source: TargetSource, **kwargs) -> KeyframeProgressReward:
        """The paper's view weights and threshold for one of the four lab tasks; ``kwargs`` override anything."""
        if task not in TASK_PRESETS:
            raise ValueError(f"no preset for task {task!r}; presets exist for {sorted(TASK_PRESETS)}")
        return cls(target_source, **{**TASK_PRESETS[task], **kwargs})

    @classmethod
    def from_demos(
        cls, target_source: TargetSource, demo_latents, cells: int, centre=None, **kwargs
    ) -> KeyframeProgressReward:
        """kf_torchrl's default rule (``DEFAULT_RULE``): the per-cell cosine over the cells of each view that vary
        across the demos' frames (``varying_cells``), with one view weighting and threshold for every task.

        Args:
            target_source: the targets (see ``TargetSource``).
            demo_latents: every demo frame's latents, ``[N, C * cells]`` per latent key (the front key first).
            cells: grid cells per latent (the VQ encoder's ``grid_size ** 2``).
            centre: the reference latent per key (as for the constructor); the cells' spread is taken around it.
            kwargs: override anything, e.g. ``horizon`` or ``threshold``.

        Examples:
            >>> frames = {"z": torch.randn(50, 2 * 4)}  # 2 channels x 4 cells
            >>> reward = KeyframeProgressReward.from_demos(FixedTargets({"z": torch.randn(3, 8)}), frames, cells=4,
            ...                                            horizon=3, latent_keys=("z",), view_weights=(1.0,))
            >>> reward.threshold, int(reward.cell_masks["z"].sum())
            (0.5, 2)
        """
        rule = {**DEFAULT_RULE, **kwargs}
        quantile = rule.pop("cell_quantile")
        keys = list(rule.get("latent_keys", ("image_latent", "wrist_image_latent")))
        masks = {
            key: varying_cells(demo_latents[key], cells, None if centre is None else centre[key], quantile)
            for key in keys
        }
        return cls(target_source, centre=centre, cell_masks=masks, **rule)

    # --- the reward --------------------------------------------------------------------------------------------
    def similarity(self, latents: TensorDictBase, targets: TensorDictBase, stage: torch.Tensor) -> torch.Tensor:
        """``S(M) = sum_v w_v cos(z^v, target_M^v)`` for each batch element; ``stage`` is ``[*batch, 1]``."""
        index = stage.clamp(max=self.horizon - 1)
        current = {}
        for key in self.in_keys:
            target = targets.get(key)  # [*batch, H, D]
            current[key] = target.gather(-2, index.unsqueeze(-1).expand(*index.shape, target.shape[-1])).squeeze(-2)
        latents = {key: latents.get(key) for key in self.in_keys}
        return fused_similarity(
            latents, current, self.in_keys, self.view_weights, self.centre, self.cell_masks
        ).unsqueeze(-1)

    def similarities(self, latents: TensorDictBase, targets: TensorDictBase) -> torch.Tensor:
        """``S(h)`` for every target h = 1..H: ``[*batch, H]`` (H cosines per view, no more)."""
        latents = {key: latents.get(key).unsqueeze(-2) for key in self.in_keys}  # against [*batch, H, D]
        return fused_similarity(latents, targets, self.in_keys, self.view_weights, self.centre, self.cell_masks)

    def _check_step(self, next_tensordict: TensorDictBase) -> None:
        for key in self.in_keys:
            if key not in next_tensordict.keys(include_nested=True):
                raise KeyError(
                    f"KeyframeProgressReward needs the latent {key!r}: put the encoding transform before "
                    f"it, or relabel transitions that carry ('next', {key!r})"
                )
        if self.verified_key is not None and self.verified_key not in next_tensordict.keys(include_nested=True):
            raise KeyError(
                f"KeyframeProgressReward(verified_key={self.verified_key!r}) needs that entry in the step's "
                f"tensordict (for the lab tasks, read is_success from info)"
            )

    def _machine(self, stage: torch.Tensor, similarities: torch.Tensor, verified: torch.Tensor | None):
        """The machine's transition from ``stage`` (``[*batch, 1]``) given the next observation's similarities
        to every target: (reward, next stage, success, similarity to the stage's target). Elementwise, so the
        online step and the counterfactual relabelling (any broadcast of ``stage``) compute the same floats."""
        index = stage.clamp(max=self.horizon - 1)
        similarity = similarities.expand(*index.shape[:-1], self.horizon).gather(-1, index)
        threshold = self.threshold if self.stage_thresholds is None else self.stage_thresholds[index]
        advance = (similarity >= threshold) & (stage < self.horizon)
        new_stage = stage + advance.long()
        bonus = torch.where(advance, self.bonuses[(new_stage - 1).clamp(min=0)], torch.zeros_like(similarity))
        if verified is not None:
            verified = verified.reshape(*similarities.shape[:-1], 1).bool() & (new_stage < self.horizon)
            # remaining[n]: the bonuses still unpaid once n stages are done, n = 0..H
            remaining = torch.cat([self.bonuses.flip(0).cumsum(0).flip(0), self.bonuses.new_zeros(1)])
            bonus = torch.where(verified, bonus + remaining[new_stage], bonus)
            new_stage = torch.where(verified, torch.full_like(new_stage, self.horizon), new_stage)
        reward = (self.step_penalty + bonus).to(torch.float32)
        return reward, new_stage, new_stage >= self.horizon, similarity

    def _progress(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Computes step t -> t+1 from the state at t (``tensordict``) and the latents at t+1."""
        self._check_step(next_tensordict)
        targets, stage = tensordict.get(self.targets_key), tensordict.get(self.stage_key)
        similarities = self.similarities(next_tensordict, targets)
        verified = None if self.verified_key is None else next_tensordict.get(self.verified_key)
        reward, new_stage, success, similarity = self._machine(stage, similarities, verified)
        next_tensordict.set(self.reward_key, reward)
        next_tensordict.set(self.targets_key, targets)
        next_tensordict.set(self.stage_key, new_stage)
        next_tensordict.set(self.similarity_key, similarity)
        next_tensordict.set(self.similarities_key, similarities)
        next_tensordict.set(self.success_key, success)
        if self.terminate_on_success:
            for key in ("terminated", "done"):
                if key in next_tensordict.keys():
                    next_tensordict.set(key, next_tensordict.get(key) | success)
        return next_tensordict

    # --- counterfactual relabelling (CRM) ---------------------------------------------------------------------
    def counterfactual(self, tensordict: TensorDictBase) -> TensorDict:
        """The stored transition(s) relabelled under every machine state: a TensorDict of batch ``[H + 1, *batch]``
        whose row m holds ``stage_key`` = m and, under ``"next"``, the reward, stage, success and similarity the
        transition would have had from stage m (with ``terminate_on_success``, also ``terminated`` and ``done``).

        Reads only ``("next", similarities_key)`` (and ``("next", verified_key)``; with ``terminate_on_success``
        the stored ``terminated``, ``done`` and ``success_key``): no latents, no targets. For the visited state
        (m = the stored stage) it equals what the transform computed online, bit for bit.
        """
        batch = tensordict.batch_size
        stages = torch.arange(self.horizon + 1).reshape(-1, *(1,) * len(batch), 1).expand(-1, *batch, 1)
        expanded = tensordict.expand(self.horizon + 1, *batch)
        return self._relabelled(expanded, stages.clone(), batch=(self.horizon + 1, *batch))

    def relabel_machine_state(
        self, tensordict: TensorDictBase, stage: torch.Tensor | None = None, generator: torch.Generator | None = None
    ) -> TensorDictBase:
        """CRM on a replay batch, one machine state per row: sets ``stage_key`` to ``stage`` (``[*batch, 1]``;
        default drawn uniformly from 0..H, so a batch covers the machine states without bias at the cost of one
        transition per row) and the row's next stage, reward and success to the counterfactual ones. In place;
        returns ``tensordict``.

        Examples:
            >>> targets = TensorDict({"z": torch.eye(4)[:2]}, [])
            >>> reward = KeyframeProgressReward(FixedTargets(targets), horizon=2, latent_keys=("z",),
            ...                                 view_weights=(1.0,), threshold=0.9)
            >>> batch = TensorDict({"keyframe_stage": torch.zeros(2, 1, dtype=torch.long),
            ...                     "next": {"keyframe_similarities": torch.tensor([[1.0, 0.0], [0.0, 1.0]])}}, [2])
            >>> out = reward.relabel_machine_state(batch, stage=torch.tensor([[0], [1]]))
            >>> out["next", "keyframe_stage"].flatten().tolist(), out["next", "keyframe_success"].flatten().tolist()
            ([1, 2], [False, True])
        """
        if stage is None:
            shape = (*tensordict.batch_size, 1)
            stage = torch.randint(self.horizon + 1, shape, generator=generator, device=tensordict.device)
        relabelled = self._relabelled(tensordict, stage.long(), batch=tensordict.batch_size)
        tensordict.set(self.stage_key, relabelled.get(self.stage_key))
        for key, value in relabelled.get("next").items():
            tensordict.set(("next", key), value)
        return tensordict

    def _relabelled(self, tensordict: TensorDictBase, stage: torch.Tensor, batch) -> TensorDict:
        next_td = tensordict.get("next")
        if self.similarities_key not in next_td.keys(include_nested=True):
            raise KeyError(
                f"counterfactual relabelling reads ('next', {self.similarities_key!r}): store it in the replay"
            )
        verified = None if self.verified_key is None else next_td.get(self.verified_key)
        reward, new_stage, success, similarity = self._machine(stage, next_td.get(self.similarities_key), verified)
        out = {self.reward_key: reward, self.stage_key: new_stage, self.success_key: success}
        out[self.similarity_key] = similarity
        if self.terminate_on_success:
            # What the env itself ended is the stored end less the machine's own; an env termination on the very
            # step the visited machine state completed is attributed to the machine (exact for the visited state).
            terminated, done = next_td.get("terminated"), next_td.get("done")
            env_end = terminated & ~next_td.get(self.success_key)
            out["terminated"] = env_end | success
            out["done"] = out["terminated"] | (done & ~terminated)
        return TensorDict({self.stage_key: stage, "next": out}, batch)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._progress(tensordict, next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Relabels stored transitions (a replay-buffer batch with a ``"next"`` entry) with the online rule."""
        self._progress(tensordict, tensordict.get("next"))
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        keys = (self.targets_key, self.stage_key, self.similarity_key, self.similarities_key, self.success_key)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is None or self.stage_key not in tensordict.keys():
            tensordict_reset.update(self._new_episodes(tensordict_reset))
            return tensordict_reset
        # Partial reset of a batched env: only the envs being reset get new targets (the target source, e.g. the
        # generator, runs for them alone); the others keep their episode state.
        starting = reset.reshape(*tensordict_reset.batch_size, -1).any(-1)
        state = tensordict.select(*keys).clone()
        if starting.any():
            state[starting] = self._new_episodes(tensordict_reset[starting])
        tensordict_reset.update(state)
        return tensordict_reset

    def _new_episodes(self, tensordict_reset: TensorDictBase) -> TensorDictBase:
        """Fresh episode state (targets from the source, stage 0) for every element of ``tensordict_reset``."""
        batch = tensordict_reset.batch_size
        targets = self.target_source(tensordict_reset.copy()).get(self.targets_key, None)
        self._check_targets(targets, tensordict_reset)
        stage = torch.zeros(*batch, 1, dtype=torch.long)
        similarities = self.similarities(tensordict_reset, targets)
        return TensorDict(
            {
                self.targets_key: targets,
                self.stage_key: stage,
                self.similarity_key: similarities[..., :1],
                self.similarities_key: similarities,
                self.success_key: torch.zeros(*batch, 1, dtype=torch.bool),
            },
            batch,
        )

    def _check_targets(self, targets: TensorDictBase, tensordict_reset: TensorDictBase) -> None:
        batch = tuple(tensordict_reset.batch_size)
        for key in self.in_keys:
            if key not in tensordict_reset.keys(include_nested=True):
                raise KeyError(
                    f"KeyframeProgressReward needs the latent {key!r} at reset: put the encoding transform before it"
                )
            latent = tensordict_reset.get(key)
            expected = (*batch, self.horizon, latent.shape[-1])
            target = None if targets is None else targets.get(key, None)
            if target is None or tuple(target.shape) != expected:
                got = None if target is None else tuple(target.shape)
                raise ValueError(
                    f"the target source gave targets of shape {got} for {key!r}; expected {expected} "
                    f"(batch, H, latent size)"
                )

    # --- specs ------------------------------------------------------------------------------------------------
    def _state_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        targets = Composite(shape=batch)
        for key in self.in_keys:
            if key not in observation_spec.keys(include_nested=True):
                raise KeyError(
                    f"KeyframeProgressReward needs the latent {key!r} in the observation spec: put the "
                    f"encoding transform before it"
                )
            dim = observation_spec[key].shape[-1]
            targets[key] = Unbounded(shape=(*batch, self.horizon, dim), dtype=torch.float32)
        return Composite(
            {
                self.targets_key: targets,
                self.stage_key: Unbounded(shape=(*batch, 1), dtype=torch.long),
                self.similarity_key: Unbounded(shape=(*batch, 1), dtype=torch.float32),
                self.similarities_key: Unbounded(shape=(*batch, self.horizon), dtype=torch.float32),
                self.success_key: Categorical(2, shape=(*batch, 1), dtype=torch.bool),
            },
            shape=batch,
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec.update(self._state_spec(observation_spec))
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        # Declared as state too, so batched envs send it to their workers like any other state.
        state_spec = input_spec["full_state_spec"]
        if state_spec is None:
            state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
        state_spec.update(self._state_spec(self.parent.full_observation_spec))
        input_spec["full_state_spec"] = state_spec
        return input_spec


def demo_thresholds(reward: KeyframeProgressReward, episodes: Sequence[TensorDictBase]) -> tuple[float, ...]:
    """One theta per stage, set from held-out demos so that each of them completes every stage.

    Each demo's targets are drawn from ``reward``'s target source at its first frame, as at a reset, and matched in
    order: the frames ``t_1 < ... < t_H`` after the first that maximise the summed similarity to targets 1..H.
    Stage h's theta is the lowest, over the demos, of the similarity at their match to target h. The stage rule
    advances at the first frame that reaches theta, never later than that match, so each demo completes every
    stage.

    The similarity's scale moves with the scene, the encoder and the target source, so a fixed theta that suits
    one env can stall the reward at its first target in another (docs/reward.md). Held-out demos are successes:
    set from them, theta asks of a new episode what each of them did, with no label and no free parameter. Demos
    the generator was trained on would set it too high, since their targets fit them.

    Args:
        reward: the transform whose similarity (latent keys, view weights, centre, cell masks) and target source
            are used. Its target source is called once per demo, so the reward to be scored needs a source of its
            own (a seeded generator source would otherwise draw other targets).
        episodes: each held-out demo's latents, ``[T + 1]`` with ``T >= H``: the reward's latent keys and whatever
            its target source reads at a reset.

    Returns:
        H thetas for ``KeyframeProgressReward(threshold=...)``.

    Raises:
        ValueError: no demo, or a demo with fewer than H frames after its first.

    Examples:
        >>> reward = KeyframeProgressReward(FixedTargets({"z": torch.eye(3)[1:]}), horizon=2, latent_keys=("z",),
        ...                                 view_weights=(1.0,))
        >>> demo = TensorDict({"z": torch.tensor([[1.0, 0, 0], [0, 1, 0.5], [0, 0.5, 1]])}, [3])
        >>> [round(theta, 3) for theta in demo_thresholds(reward, [demo])]
        [0.894, 0.894]
    """
    if not episodes:
        raise ValueError("demo_thresholds needs at least one held-out demo")
    matched = []  # per demo, [H]: the similarity at its match to each target
    for index, latents in enumerate(episodes):
        if latents.batch_dims != 1 or latents.batch_size[0] < reward.horizon + 1:
            raise ValueError(
                f"demo {index} must be a [T + 1] sequence with T >= H = {reward.horizon} frames after its first, "
                f"got {tuple(latents.batch_size)}"
            )
        targets = reward._new_episodes(latents[:1])[reward.targets_key]
        curve = reward.similarities(latents[1:], targets)  # [T, H]: frames 1..T against the demo's targets
        matched.append(curve[_in_order_match(curve), torch.arange(reward.horizon)])
    return tuple(min(1.0, float(theta)) for theta in torch.stack(matched).min(0).values)


def _in_order_match(similarity: torch.Tensor) -> torch.Tensor:
    """The frames ``t_1 < ... < t_H`` that maximise ``sum_h similarity[t_h, h]`` (``[T, H]``, ``T >= H``), by
    dynamic programming over frames and stages.

    Examples:
        >>> _in_order_match(torch.tensor([[0.9, 0.1], [0.8, 0.9], [0.1, 0.2]])).tolist()
        [0, 1]
    """
    frames, horizon = similarity.shape
    score = torch.full((frames, horizon), -math.inf, dtype=torch.float64)
    previous = torch.zeros(frames, horizon, dtype=torch.long)  # the best t_{h-1} < t for stage h at frame t
    score[:, 0] = similarity[:, 0].double()
    for stage in range(1, horizon):
        best, where = torch.cummax(score[:, stage - 1], 0)
        score[1:, stage] = best[:-1] + similarity[1:, stage].double()
        previous[1:, stage] = where[:-1]
    frames_matched = [int(score[:, -1].argmax())]
    for stage in range(horizon - 1, 0, -1):
        frames_matched.append(int(previous[frames_matched[-1], stage]))
    return torch.tensor(frames_matched[::-1])
