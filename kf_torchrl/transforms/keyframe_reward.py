"""``KeyframeProgressReward``: stage-wise progress reward from latent similarity to H stage targets (section III-B).

At reset a target source gives H targets per camera view. At every step the multi-view fusion similarity
``S_t(h) = sum_v w_v cos(z_t^v, target_h^v)`` of the new observation to the current target ``M_t`` is compared
with ``theta``; the stage advances by one when it is reached, and the reward is the step penalty plus the bonus
``G(n) = r_1 q^(n-1)`` of the stage just completed (the bonuses sum to ``total_bonus``). Completing all H stages is
success; optionally (``verified_key``, not the paper's rule) a success verified outside the reward completes them too.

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

from .._validation import positive_int

# The paper's appendix table: per-task view weights (front, wrist) and similarity threshold.
TASK_PRESETS: dict[str, dict] = {
    "petri_dish_delidding": {"view_weights": (0.5, 0.5), "threshold": 0.7},
    "centrifuge_tube_loading": {"view_weights": (0.4, 0.6), "threshold": 0.6},
    "liquid_transfer": {"view_weights": (0.3, 0.7), "threshold": 0.6},
    "tip_attachment": {"view_weights": (0.3, 0.7), "threshold": 0.8},
}


def geometric_bonuses(horizon: int, total: float = 10.0, ratio: float = 1.3) -> torch.Tensor:
    """The H stage bonuses ``r_1 q^(n-1)``, n = 1..H, scaled so they sum to ``total``.

    Examples:
        >>> bonuses = geometric_bonuses(8)
        >>> round(bonuses.sum().item(), 6), round((bonuses[1] / bonuses[0]).item(), 6)
        (10.0, 1.3)
    """
    positive_int("horizon", horizon)
    if not (math.isfinite(total) and total > 0):
        raise ValueError(f"the bonus budget must be finite and > 0, got {total!r}")
    if not (math.isfinite(ratio) and ratio > 0):
        raise ValueError(f"the geometric ratio q must be finite and > 0, got {ratio!r}")
    powers = torch.tensor([ratio**n for n in range(horizon)], dtype=torch.float64)
    if not torch.isfinite(powers.sum()):
        raise ValueError(f"q = {ratio} over H = {horizon} stages overflows")
    return (total * powers / powers.sum()).float()


def fused_similarity(latents, targets, keys: Sequence[NestedKey], weights, centre=None) -> torch.Tensor:
    """``sum_v w_v cos(z^v - c^v, t^v - c^v)`` over the last dim, for matching ``latents`` and ``targets`` per key.

    The similarity of the reward; recipes use it to score predicted targets the same way.

    Examples:
        >>> z = {"a": torch.tensor([1.0, 0.0]), "b": torch.tensor([0.0, 1.0])}
        >>> fused_similarity(z, z, ("a", "b"), (0.3, 0.7)).item()
        1.0
    """
    total = 0.0
    for weight, key in zip(weights, keys):
        latent, target = latents[key].float(), targets[key].float()
        if centre is not None:
            latent, target = latent - centre[key], target - centre[key]
        total = total + float(weight) * torch.nn.functional.cosine_similarity(latent, target, dim=-1)
    return total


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
        threshold: theta in (-1, 1]; the stage advances when ``S_t(M_t) >= threshold``.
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
        reward_key: where the reward is written (it replaces the env's reward).
        targets_key, stage_key, similarity_key, success_key: where the episode state is kept.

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
    """

    def __init__(
        self,
        target_source: TargetSource,
        horizon: int = 8,
        latent_keys: Sequence[NestedKey] = ("image_latent", "wrist_image_latent"),
        view_weights: Sequence[float] = (0.5, 0.5),
        threshold: float = 0.7,
        step_penalty: float = -0.05,
        total_bonus: float = 10.0,
        ratio: float = 1.3,
        terminate_on_success: bool = False,
        centre: TensorDictBase | dict | None = None,
        verified_key: NestedKey | None = None,
        reward_key: NestedKey = "reward",
        targets_key: NestedKey = "keyframe_targets",
        stage_key: NestedKey = "keyframe_stage",
        similarity_key: NestedKey = "keyframe_similarity",
        success_key: NestedKey = "keyframe_success",
    ):
        latent_keys = list(latent_keys)
        if len(view_weights) != len(latent_keys) or not latent_keys:
            raise ValueError(f"one view weight per latent key: got {len(view_weights)} weights for keys {latent_keys}")
        if any(not math.isfinite(w) or w < 0 for w in view_weights) or sum(view_weights) <= 0:
            raise ValueError(f"view weights must be finite, >= 0 and not all zero, got {tuple(view_weights)}")
        if not (math.isfinite(threshold) and -1 < threshold <= 1):
            raise ValueError(f"threshold theta must be in (-1, 1], got {threshold!r}")
        if not math.isfinite(step_penalty):
            raise ValueError(f"step_penalty must be finite, got {step_penalty!r}")
        if not callable(target_source):
            raise TypeError(f"target_source must be callable, got {type(target_source).__name__}")
        super().__init__(
            in_keys=latent_keys, out_keys=[reward_key, targets_key, stage_key, similarity_key, success_key]
        )
        self.target_source = target_source
        self.horizon, self.threshold, self.step_penalty = horizon, float(threshold), float(step_penalty)
        self.terminate_on_success, self.verified_key = terminate_on_success, verified_key
        self.reward_key, self.targets_key, self.stage_key = reward_key, targets_key, stage_key
        self.similarity_key, self.success_key = similarity_key, success_key
        self.register_buffer("view_weights", torch.tensor(view_weights, dtype=torch.float32))
        self.register_buffer("bonuses", geometric_bonuses(horizon, total_bonus, ratio))
        if centre is not None:
            missing = [key for key in latent_keys if key not in centre.keys()]
            if missing:
                raise ValueError(f"centre has no entry for the latent keys {missing}")
        self.centre = None if centre is None else {key: torch.as_tensor(centre[key]).float() for key in latent_keys}

    def _apply(self, fn, recurse=True):
        # The centre is a dict of tensors kept out of the state dict (checkpoints of envs stay as they were), so
        # nn.Module would not convert it: ``.to()`` applies to it as to a buffer.
        super()._apply(fn, recurse)
        if self.centre is not None:
            self.centre = {key: fn(value) for key, value in self.centre.items()}
        return self

    @classmethod
    def from_preset(cls, task: str, target_source: TargetSource, **kwargs) -> KeyframeProgressReward:
        """The paper's view weights and threshold for one of the four lab tasks; ``kwargs`` override anything."""
        if task not in TASK_PRESETS:
            raise ValueError(f"no preset for task {task!r}; presets exist for {sorted(TASK_PRESETS)}")
        return cls(target_source, **{**TASK_PRESETS[task], **kwargs})

    # --- the reward --------------------------------------------------------------------------------------------
    def similarity(self, latents: TensorDictBase, targets: TensorDictBase, stage: torch.Tensor) -> torch.Tensor:
        """``S(M) = sum_v w_v cos(z^v, target_M^v)`` for each batch element; ``stage`` is ``[*batch, 1]``."""
        index = stage.clamp(max=self.horizon - 1)
        current = {}
        for key in self.in_keys:
            target = targets.get(key)  # [*batch, H, D]
            current[key] = target.gather(-2, index.unsqueeze(-1).expand(*index.shape, target.shape[-1])).squeeze(-2)
        latents = {key: latents.get(key) for key in self.in_keys}
        return fused_similarity(latents, current, self.in_keys, self.view_weights, self.centre).unsqueeze(-1)

    def _progress(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Computes step t -> t+1 from the state at t (``tensordict``) and the latents at t+1."""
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
        targets, stage = tensordict.get(self.targets_key), tensordict.get(self.stage_key)
        similarity = self.similarity(next_tensordict, targets, stage)
        advance = (similarity >= self.threshold) & (stage < self.horizon)
        new_stage = stage + advance.long()
        bonus = torch.where(advance, self.bonuses[(new_stage - 1).clamp(min=0)], torch.zeros_like(similarity))
        if self.verified_key is not None:
            verified = next_tensordict.get(self.verified_key).reshape(stage.shape).bool() & (new_stage < self.horizon)
            # remaining[n]: the bonuses still unpaid once n stages are done, n = 0..H
            remaining = torch.cat([self.bonuses.flip(0).cumsum(0).flip(0), self.bonuses.new_zeros(1)])
            bonus = torch.where(verified, bonus + remaining[new_stage], bonus)
            new_stage = torch.where(verified, torch.full_like(new_stage, self.horizon), new_stage)
        success = new_stage >= self.horizon
        next_tensordict.set(self.reward_key, (self.step_penalty + bonus).to(torch.float32))
        next_tensordict.set(self.targets_key, targets)
        next_tensordict.set(self.stage_key, new_stage)
        next_tensordict.set(self.similarity_key, similarity)
        next_tensordict.set(self.success_key, success)
        if self.terminate_on_success:
            for key in ("terminated", "done"):
                if key in next_tensordict.keys():
                    next_tensordict.set(key, next_tensordict.get(key) | success)
        return next_tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._progress(tensordict, next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Relabels stored transitions (a replay-buffer batch with a ``"next"`` entry) with the online rule."""
        self._progress(tensordict, tensordict.get("next"))
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        keys = (self.targets_key, self.stage_key, self.similarity_key, self.success_key)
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
        return TensorDict(
            {
                self.targets_key: targets,
                self.stage_key: stage,
                self.similarity_key: self.similarity(tensordict_reset, targets, stage),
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
