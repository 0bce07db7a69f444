"""``ConRFTLoss``: the HIL-ConRFT actor-critic objective for a consistency-policy actor (paper, section III-C)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives import LossModule, ValueEstimators
from torchrl.objectives.utils import dispatch_value_estimator

from kf_torchrl.modules import ConsistencyActor, EnsembleCritic

BC_LOSSES = ("reconstruction", "consistency")


class ConRFTLoss(LossModule):
    """Critic: Bellman regression; actor: ``bc_weight * L_BC - q_weight * mean_ensemble Q(s, pi(s))``.

    - **Critic.** Every ensemble member regresses ``r + gamma (1 - terminated) min_{2 target critics} Q'(s', a')``
      with ``a' = pi(s')`` sampled in one step from the current actor (no exploration noise). With more than two
      members the two are drawn at random per update (as REDQ and HIL-SERL do). Targets are soft-updated copies:
      use ``torchrl.objectives.SoftUpdate(loss, tau=...)``.
    - **Actor, BC term.** ``"reconstruction"``, the released ConRFT code's loss:
      ``(1/s^2 + 1/sigma_data^2) ||f(a + s z, s) - a||^2`` at a random level ``s``; it regresses to the mean of the
      demonstrated actions. ``"consistency"``, true consistency training (Song et al. 2023, with the improved
      ``1 / (s_{n+1} - s_n)`` weighting): ``||f(a + s_{n+1} z, s_{n+1}) - f^-(a + s_n z, s_n)||^2`` against the
      target (EMA) actor, which keeps the modes of multi-modal demos. The BC term is taken over every row, or,
      with ``bc_mask_key``, over the rows where that flag is set (e.g. the replay's ``from_demo``).
      ``sample_bc`` adds the one-step sample's own error ``||pi(s) - a||^2`` (with the reconstruction weight at
      ``sigma_max``), as TD3+BC's BC term does. The policy samples at ``sigma_max`` only, a level the uniform draw
      of either loss visits once in 40 updates, while the Q term acts on exactly that sample: without this term
      fine-tuning moved the sampled action off the demos (petri dish de-lidding: 0.7 success after offline BC,
      0.0 after 2000 online steps).
    - **Actor, Q term.** ``L_Q = -mean over the ensemble of Q(s, pi(s))`` with the critic's parameters detached.
      ``normalize_q`` divides it by the batch's mean ``|Q|`` (detached), as TD3+BC does, so the balance of the two
      terms does not drift as returns grow: without it the Q term swamps imitation and fine-tuning from a BC start
      collapses.

    - **Cal-QL** (``calql_weight > 0``, Cal-ConRFT's offline stage): the critic loss also gets
      ``calql_weight * (log mean exp Q(s, a~) - Q(s, a))`` per member, over ``calql_actions`` uniform random and as
      many one-step policy actions ``a~`` at ``s``, pushing down values of actions the demos did not take (CQL); the
      policy actions' values are first lower-bounded by the batch's Monte Carlo return (``mc_return`` key, see
      ``kf_torchrl.data.monte_carlo_returns``), Cal-QL's calibration, so the critic does not fall below the demos'
      own returns and the online stage does not start by unlearning. A consistency policy has no log-probability,
      so the proposal is not importance-weighted (a plain mean over the sampled actions). Off by default: the
      batch then needs no ``mc_return``.
    - **Without a critic** (``qvalue_network=None``, ``q_weight=0``) the loss is the BC term alone: behaviour
      cloning of the consistency policy on whatever the batch holds, HG-DAgger's learner when the batches come from
      the demo buffer (demos plus human corrections). It returns ``loss_actor`` and ``bc_loss`` only.

    Keys are configurable with ``set_keys`` (``action``, ``state_action_value``, ``reward``, ``done``,
    ``terminated``, ``priority``). ``forward`` returns ``loss_actor``, ``loss_qvalue`` and detached diagnostics;
    optimise ``loss_actor + loss_qvalue`` (the Q term cannot move the critic).

    Args:
        actor_network: the ``ConsistencyActor``.
        qvalue_network: the ``EnsembleCritic`` (its own backbone), or ``None`` for BC only.
        bc_weight, q_weight: lambda_BC and lambda_Q (the paper's 0.5 and 1.0).
        bc_loss: ``"reconstruction"`` or ``"consistency"``.
        normalize_q: scale the Q term by ``1 / mean |Q|``.
        bc_mask_key: optional bool key restricting the BC term to some rows.
        calql_weight: weight of the Cal-QL term in the critic loss (0: none); it can be changed between updates.
        calql_actions: random and policy actions sampled per state for it.
        gamma: discount (the paper's tasks use 0.97-0.98).
        sample_bc: add the one-step sample's imitation error to the BC term.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from kf_torchrl.modules import ConsistencyActor, EnsembleCritic, LatentBackbone
        >>> def backbone():
        ...     return LatentBackbone(("z",), (8,), None, projection_dim=4)
        >>> loss = ConRFTLoss(ConsistencyActor(backbone(), 2, hidden=(16,)), EnsembleCritic(backbone(), 2, hidden=(16,)))
        >>> batch = TensorDict({"z": torch.randn(6, 8), "action": torch.rand(6, 2) * 2 - 1, "next": {
        ...     "z": torch.randn(6, 8), "reward": torch.randn(6, 1), "done": torch.zeros(6, 1, dtype=torch.bool),
        ...     "terminated": torch.zeros(6, 1, dtype=torch.bool)}}, [6])
        >>> out = loss(batch)
        >>> (out["loss_actor"] + out["loss_qvalue"]).backward()
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_qvalue']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``set_keys``).

        Attributes:
            action: the action taken (demo, intervention or policy). Defaults to ``"action"``.
            state_action_value: what the critic writes. Defaults to ``"state_action_value"``.
            reward, done, terminated: read under ``"next"``.
            priority: where per-row TD errors are written. Defaults to ``"td_error"``.
            mc_return: the Monte Carlo return-to-go Cal-QL reads. Defaults to ``"mc_return"``.
        """

        action: NestedKey = "action"
        state_action_value: NestedKey = "state_action_value"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority: NestedKey = "td_error"
        mc_return: NestedKey = "mc_return"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    actor_network: ConsistencyActor
    qvalue_network: EnsembleCritic
    actor_network_params: TensorDictParams
    qvalue_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)
    out_keys = ["loss_actor", "loss_qvalue", "bc_loss", "q_policy", "q_scale", "pred_value", "target_value"]

    def __init__(self, actor_network: ConsistencyActor, qvalue_network: EnsembleCritic | None, *, bc_weight: float = 0.5,
                 q_weight: float = 1.0, bc_loss: str = "reconstruction", normalize_q: bool = True,
                 bc_mask_key: NestedKey | None = None, gamma: float = 0.97, sample_bc: bool = True,
                 calql_weight: float = 0.0, calql_actions: int = 4):
        if bc_loss not in BC_LOSSES:
            raise ValueError(f"bc_loss must be one of {BC_LOSSES}, got {bc_loss!r}")
        if bc_weight < 0 or q_weight < 0 or bc_weight + q_weight == 0:
            raise ValueError(f"bc_weight and q_weight must be >= 0 and not both 0, got {bc_weight}, {q_weight}")
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if not calql_weight >= 0 or int(calql_actions) != calql_actions or calql_actions < 1:
            raise ValueError(f"calql_weight must be >= 0 and calql_actions a positive int, got {calql_weight}, "
                             f"{calql_actions}")
        if qvalue_network is None and calql_weight:
            raise ValueError("Cal-QL regularises a critic: without one, calql_weight must be 0")
        if not isinstance(actor_network, ConsistencyActor) or not isinstance(qvalue_network, EnsembleCritic | None):
            raise TypeError("ConRFTLoss needs a ConsistencyActor and an EnsembleCritic (or None for BC only)")
        if qvalue_network is None and q_weight != 0:
            raise ValueError(f"without a critic the loss is BC only: pass q_weight=0 (got {q_weight})")
        super().__init__()
        self.bc_weight, self.q_weight, self.bc_loss = float(bc_weight), float(q_weight), bc_loss
        self.normalize_q, self.bc_mask_key, self.gamma, self.sample_bc = normalize_q, bc_mask_key, gamma, sample_bc
        self.edm, self.has_critic = actor_network.edm, qvalue_network is not None
        self.calql_weight, self.calql_actions = float(calql_weight), int(calql_actions)
        self.convert_to_functional(actor_network, "actor_network", create_target_params=True)
        if self.has_critic:
            self.num_critics = qvalue_network.num_critics
            self.convert_to_functional(qvalue_network, "qvalue_network", create_target_params=True)
        else:
            self.out_keys = ["loss_actor", "bc_loss"]
        self.register_buffer("sigmas", self.edm.sigmas())
        self._in_keys = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(value=self.tensor_keys.state_action_value, reward=self.tensor_keys.reward,
                                           done=self.tensor_keys.done, terminated=self.tensor_keys.terminated)
        self._in_keys = None

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        # The next-state value is computed here (min over target critics) and read from the tensordict: the
        # estimator needs no value network, as in TorchRL's TD3+BC loss.
        hyperparams.setdefault("gamma", self.gamma)
        dispatch_value_estimator(
            self, value_type or self.default_value_estimator, supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys={"value": self.tensor_keys.state_action_value, "reward": self.tensor_keys.reward,
                         "done": self.tensor_keys.done, "terminated": self.tensor_keys.terminated},
            value_network=None, **hyperparams)

    @property
    def in_keys(self):
        if self._in_keys is None:
            if not self.has_critic:  # BC reads the observation and the action only
                keys = {self.tensor_keys.action, *self.actor_network.in_keys}
            else:
                observation = [*self.actor_network.in_keys, *self.qvalue_network.backbone.in_keys]
                keys = {self.tensor_keys.action, *observation, *(("next", k) for k in observation),
                        *(("next", k) for k in (self.tensor_keys.reward, self.tensor_keys.done,
                                                self.tensor_keys.terminated))}
            self._in_keys = sorted({unravel_key(key) for key in keys}, key=str)
        return self._in_keys

    def _bc_term(self, features: torch.Tensor, target_features: torch.Tensor | None, action: torch.Tensor):
        """Per-row BC loss ``[B]``."""
        actor, noise = self.actor_network, torch.randn_like(action)
        if self.bc_loss == "reconstruction":
            sigma = self.sigmas[torch.randint(len(self.sigmas), (len(action), 1))]
            prediction = actor.denoise(features, action + sigma * noise, sigma)
            weight = 1 / sigma ** 2 + 1 / self.edm.sigma_data ** 2
            return (weight * (prediction - action) ** 2).mean(-1)
        level = torch.randint(len(self.sigmas) - 1, (len(action), 1))
        low, high = self.sigmas[level], self.sigmas[level + 1]
        prediction = actor.denoise(features, action + high * noise, high)
        with torch.no_grad(), self.target_actor_network_params.to_module(actor):
            target = actor.denoise(target_features, action + low * noise, low)
        return ((prediction - target) ** 2).mean(-1) / (high - low).squeeze(-1)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys, actor = self.tensor_keys, self.actor_network
        missing = [key for key in self.in_keys if key not in tensordict.keys(True)]
        if missing:
            raise KeyError(f"ConRFTLoss needs {missing} in the batch (rename keys with set_keys)")
        action, batch = tensordict.get(keys.action), tensordict.batch_size

        # One swap of the actor's parameters for everything the actor does (swaps cost as much as a small layer).
        with self.actor_network_params.to_module(actor):
            if self.has_critic:
                with torch.no_grad():
                    next_action = actor.sample(actor.features(tensordict.get("next")), torch.randn_like(action))
            features = actor.features(tensordict)
            target_features = None
            if self.bc_loss == "consistency":
                with torch.no_grad(), self.target_actor_network_params.to_module(actor):
                    target_features = actor.features(tensordict)
            bc = self._bc_term(features, target_features, action)
            if self.sample_bc or self.has_critic:
                policy_action = actor.sample(features, torch.randn_like(action))
            if self.sample_bc:
                bc = bc + ((policy_action - action) ** 2).mean(-1) * (1 / self.edm.sigma_max ** 2
                                                                       + 1 / self.edm.sigma_data ** 2)
        if self.bc_mask_key is not None:
            mask = tensordict.get(self.bc_mask_key).reshape(bc.shape).float()
            loss_bc = (bc * mask).sum() / mask.sum().clamp_min(1)
        else:
            loss_bc = bc.mean()
        if not self.has_critic:
            return TensorDict({"loss_actor": self.bc_weight * loss_bc, "bc_loss": loss_bc.detach()}, [])
        critic, next_td = self.qvalue_network, tensordict.get("next")

        # Critic: Bellman target from the current actor's next action and the min over two target critics.
        with torch.no_grad():
            with self.target_qvalue_network_params.to_module(critic):
                next_values = critic.values(critic.features(next_td), next_action)
            pair = torch.randperm(self.num_critics)[:2]
            target_td = TensorDict({"next": next_td.select(keys.reward, keys.done, keys.terminated).set(
                keys.state_action_value, next_values[..., pair].min(-1, keepdim=True).values)}, batch)
            target_value = self.value_estimator.value_estimate(target_td).squeeze(-1)
        with self.qvalue_network_params.to_module(critic):
            critic_features = critic.features(tensordict)
            values = critic.values(critic_features, action)
        loss_qvalue = ((values - target_value.unsqueeze(-1)) ** 2).sum(-1).mean()
        diagnostics = {}
        if self.calql_weight:
            loss_calql = self._calql_term(features.detach(), critic_features, values, tensordict)
            loss_qvalue = loss_qvalue + self.calql_weight * loss_calql
            diagnostics["calql_loss"] = loss_calql.detach()

        # Actor's Q term through the critic with detached parameters: it cannot move the critic.
        with self.qvalue_network_params.detach().to_module(critic):
            q_policy = critic.values(critic_features.detach(), policy_action).mean(-1)
        q_scale = 1 / q_policy.abs().mean().detach().clamp_min(1e-3) if self.normalize_q else torch.ones(())
        loss_actor = self.bc_weight * loss_bc - self.q_weight * q_scale * q_policy.mean()

        tensordict.set(keys.priority, (values.detach() - target_value.unsqueeze(-1)).abs().max(-1).values)
        return TensorDict({
            "loss_actor": loss_actor, "loss_qvalue": loss_qvalue, "bc_loss": loss_bc.detach(),
            "q_policy": q_policy.mean().detach(), "q_scale": q_scale, "pred_value": values.mean().detach(),
            "target_value": target_value.mean().detach(), **diagnostics}, [])

    def _calql_term(self, actor_features, critic_features, values, tensordict) -> torch.Tensor:
        """``mean_members(log mean_{a~} exp Q(s, a~) - Q(s, a))`` with policy actions' Q floored at ``mc_return``."""
        actor, critic, n = self.actor_network, self.qvalue_network, self.calql_actions
        if self.tensor_keys.mc_return not in tensordict.keys(True):
            raise KeyError(f"Cal-QL needs the Monte Carlo return {self.tensor_keys.mc_return!r} in the batch "
                           "(kf_torchrl.data.monte_carlo_returns)")
        shape = (n, *values.shape[:-1], actor.action_dim)
        with torch.no_grad(), self.actor_network_params.to_module(actor):  # sampled actions carry no gradient
            policy_actions = actor.sample(actor_features.expand(n, *actor_features.shape),
                                          torch.randn(shape, device=values.device))
            random_actions = actor.low + (actor.high - actor.low) * torch.rand(shape, device=values.device)
        with self.qvalue_network_params.to_module(critic):
            features = critic_features.expand(n, *critic_features.shape)
            q_random, q_policy = critic.values(features, random_actions), critic.values(features, policy_actions)
        floor = tensordict.get(self.tensor_keys.mc_return).reshape(1, *values.shape[:-1], 1)
        sampled = torch.cat([q_random, torch.maximum(q_policy, floor)])  # [2n, *batch, members]
        pushed_down = torch.logsumexp(sampled, dim=0) - math.log(2 * n)
        return (pushed_down - values).sum(-1).mean()
