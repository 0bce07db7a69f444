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


@dataclass
class _ActorPass:
    """What one pass of the actor computed (``None``: not asked for)."""

    features: torch.Tensor | None = None
    loss_bc: torch.Tensor | None = None
    policy_action: torch.Tensor | None = None
    next_action: torch.Tensor | None = None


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
      fine-tuning moves the sampled action off the demos (measured in docs/online_training.md).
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

    As TorchRL's ``TD3BCLoss``, the two losses are methods: ``actor_loss(batch, q_weight=...)`` and
    ``qvalue_loss(batch, calql_weight=...)`` each return a differentiable loss and a dict of detached diagnostics,
    their weight arguments overriding the ``q_weight`` and ``calql_weight`` attributes for that call (the offline
    stage: ``q_weight=0``, Cal-QL on; a Q-weight ramp online). ``forward`` computes both with the attributes'
    weights from one shared pass of the actor and returns a TensorDict of ``loss_actor``, ``loss_qvalue`` and the
    diagnostics; optimise ``loss_actor + loss_qvalue`` (the Q term cannot move the critic). Keys are configurable
    with ``set_keys`` (``action``, ``state_action_value``, ``reward``, ``done``, ``terminated``, ``priority``,
    ``mc_return``).

    Args:
        actor_network: the ``ConsistencyActor``.
        qvalue_network: the ``EnsembleCritic`` (its own backbone), or ``None`` for BC only.
        bc_weight, q_weight: lambda_BC and lambda_Q (the paper's 0.5 and 1.0); ``actor_loss`` can override q_weight.
        bc_loss: ``"reconstruction"`` or ``"consistency"``.
        normalize_q: scale the Q term by ``1 / mean |Q|``.
        bc_mask_key: optional bool key restricting the BC term to some rows.
        calql_weight: weight of the Cal-QL term in the critic loss (0: none); ``qvalue_loss`` can override it.
        calql_actions: random and policy actions sampled per state for it.
        gamma: discount (the paper's tasks use 0.97-0.98).
        sample_bc: add the one-step sample's imitation error to the BC term.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from kf_torchrl.modules import ConsistencyActor, EnsembleCritic, LatentBackbone
        >>> def backbone():
        ...     return LatentBackbone(("z",), (8,), None, projection_dim=4)
        >>> actor, critic = ConsistencyActor(backbone(), 2, hidden=(16,)), EnsembleCritic(backbone(), 2, hidden=(16,))
        >>> loss = ConRFTLoss(actor, critic)
        >>> batch = TensorDict({"z": torch.randn(6, 8), "action": torch.rand(6, 2) * 2 - 1, "next": {
        ...     "z": torch.randn(6, 8), "reward": torch.randn(6, 1), "done": torch.zeros(6, 1, dtype=torch.bool),
        ...     "terminated": torch.zeros(6, 1, dtype=torch.bool)}}, [6])
        >>> out = loss(batch)
        >>> (out["loss_actor"] + out["loss_qvalue"]).backward()
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_qvalue']

        An offline stage on demos: the BC term alone for the actor, Cal-QL for the critic (it reads ``mc_return``);
        the attributes keep their values.

        >>> batch["mc_return"] = torch.randn(6, 1)
        >>> loss_actor, actor_info = loss.actor_loss(batch, q_weight=0.0)
        >>> loss_qvalue, qvalue_info = loss.qvalue_loss(batch, calql_weight=1.0)
        >>> (loss_actor + loss_qvalue).backward()
        >>> sorted(actor_info), sorted(qvalue_info), loss.q_weight, loss.calql_weight
        (['bc_loss'], ['calql_loss', 'pred_value', 'target_value'], 1.0, 0.0)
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

    def __init__(
        self,
        actor_network: ConsistencyActor,
        qvalue_network: EnsembleCritic | None,
        *,
        bc_weight: float = 0.5,
        q_weight: float = 1.0,
        bc_loss: str = "reconstruction",
        normalize_q: bool = True,
        bc_mask_key: NestedKey | None = None,
        gamma: float = 0.97,
        sample_bc: bool = True,
        calql_weight: float = 0.0,
        calql_actions: int = 4,
    ):
        if bc_loss not in BC_LOSSES:
            raise ValueError(f"bc_loss must be one of {BC_LOSSES}, got {bc_loss!r}")
        if bc_weight < 0 or q_weight < 0 or bc_weight + q_weight == 0:
            raise ValueError(f"bc_weight and q_weight must be >= 0 and not both 0, got {bc_weight}, {q_weight}")
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if not calql_weight >= 0 or int(calql_actions) != calql_actions or calql_actions < 1:
            raise ValueError(
                f"calql_weight must be >= 0 and calql_actions a positive int, got {calql_weight}, {calql_actions}"
            )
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
            self._value_estimator.set_keys(
                value=self.tensor_keys.state_action_value,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )
        self._in_keys = None

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        # The next-state value is computed here (min over target critics) and read from the tensordict: the
        # estimator needs no value network, as in TorchRL's TD3+BC loss.
        hyperparams.setdefault("gamma", self.gamma)
        dispatch_value_estimator(
            self,
            value_type or self.default_value_estimator,
            supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys={
                "value": self.tensor_keys.state_action_value,
                "reward": self.tensor_keys.reward,
                "done": self.tensor_keys.done,
                "terminated": self.tensor_keys.terminated,
            },
            value_network=None,
            **hyperparams,
        )

    @property
    def in_keys(self):
        if self._in_keys is None:  # BC alone reads the observation and the action only
            self._in_keys = self._keys_for(actor=True, critic=self.has_critic, bellman=self.has_critic)
        return self._in_keys

    def _keys_for(self, *, actor: bool, critic: bool, bellman: bool) -> list[NestedKey]:
        """The batch keys read by the actor at ``s``, the critic at ``s``, and the Bellman target (at ``s'``)."""
        keys = {self.tensor_keys.action}
        if actor:
            keys.update(self.actor_network.in_keys)
        if critic:
            keys.update(self.qvalue_network.backbone.in_keys)
        if bellman:
            keys.update(
                ("next", k)
                for k in (
                    *self.actor_network.in_keys,
                    *self.qvalue_network.backbone.in_keys,
                    self.tensor_keys.reward,
                    self.tensor_keys.done,
                    self.tensor_keys.terminated,
                )
            )
        return sorted({unravel_key(key) for key in keys}, key=str)

    @staticmethod
    def _check_keys(tensordict: TensorDictBase, keys) -> None:
        missing = [key for key in keys if key not in tensordict.keys(True)]
        if missing:
            raise KeyError(f"ConRFTLoss needs {missing} in the batch (rename keys with set_keys)")

    def _weight(self, name: str, value: float | None) -> float:
        """An override of the ``q_weight`` or ``calql_weight`` attribute for one call (``None``: the attribute)."""
        value = getattr(self, name) if value is None else value
        if not value >= 0:
            raise ValueError(f"{name} must be >= 0, got {value}")
        if value and not self.has_critic:
            raise ValueError(f"the loss has no critic (qvalue_network=None): {name} must be 0, got {value}")
        return float(value)

    def _bc_term(self, features: torch.Tensor, target_features: torch.Tensor | None, action: torch.Tensor):
        """Per-row BC loss ``[B]``."""
        actor, noise = self.actor_network, torch.randn_like(action)
        if self.bc_loss == "reconstruction":
            sigma = self.sigmas[torch.randint(len(self.sigmas), (len(action), 1))]
            prediction = actor.denoise(features, action + sigma * noise, sigma)
            weight = 1 / sigma**2 + 1 / self.edm.sigma_data**2
            return (weight * (prediction - action) ** 2).mean(-1)
        level = torch.randint(len(self.sigmas) - 1, (len(action), 1))
        low, high = self.sigmas[level], self.sigmas[level + 1]
        prediction = actor.denoise(features, action + high * noise, high)
        with torch.no_grad(), self.target_actor_network_params.to_module(actor):
            target = actor.denoise(target_features, action + low * noise, low)
        return ((prediction - target) ** 2).mean(-1) / (high - low).squeeze(-1)

    def _actor_pass(
        self, tensordict: TensorDictBase, *, next_action: bool, bc: bool, policy_action: bool, features: bool = False
    ) -> _ActorPass:
        """What the actor computes for a batch, under one swap of its parameters (swaps cost as much as a layer).

        The random draws come in a fixed order: the next action's noise, the BC term's noise and level, the policy
        sample's noise; ``forward`` makes them once for both losses.
        """
        actor, action = self.actor_network, tensordict.get(self.tensor_keys.action)
        result = _ActorPass()
        with self.actor_network_params.to_module(actor):
            if next_action:  # the Bellman target's a' = pi(s'), without gradient
                with torch.no_grad():
                    result.next_action = actor.sample(actor.features(tensordict.get("next")), torch.randn_like(action))
            if not (features or bc or policy_action):
                return result
            result.features = actor.features(tensordict)
            if bc:
                target_features = None
                if self.bc_loss == "consistency":
                    with torch.no_grad(), self.target_actor_network_params.to_module(actor):
                        target_features = actor.features(tensordict)
                per_row = self._bc_term(result.features, target_features, action)
            if policy_action or (bc and self.sample_bc):
                result.policy_action = actor.sample(result.features, torch.randn_like(action))
            if bc and self.sample_bc:
                per_row = per_row + ((result.policy_action - action) ** 2).mean(-1) * (
                    1 / self.edm.sigma_max**2 + 1 / self.edm.sigma_data**2
                )
        if bc and self.bc_mask_key is not None:
            mask = tensordict.get(self.bc_mask_key).reshape(per_row.shape).float()
            result.loss_bc = (per_row * mask).sum() / mask.sum().clamp_min(1)
        elif bc:
            result.loss_bc = per_row.mean()
        return result

    def actor_loss(
        self, tensordict: TensorDictBase, *, q_weight: float | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The actor loss ``bc_weight * L_BC - q_weight * q_scale * mean Q(s, pi(s))``.

        The critic's parameters are detached in the Q term: this loss moves the actor only.

        Args:
            tensordict: the batch: the action and the actor's observation keys, and, when the Q term is on, the
                critic's observation keys (no ``"next"`` entries).
            q_weight: the Q term's weight for this call; ``None`` uses the ``q_weight`` attribute. With 0 the loss
                is the BC term alone and the critic is not evaluated (behaviour cloning, the offline stage).

        Returns:
            The differentiable actor loss and a dict of detached diagnostics: ``bc_loss``, and with the Q term
            ``q_policy`` (mean ``Q(s, pi(s))``) and ``q_scale`` (``1 / mean |Q|`` or 1).

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from kf_torchrl.modules import ConsistencyActor, LatentBackbone
            >>> actor = ConsistencyActor(LatentBackbone(("z",), (8,), None, projection_dim=4), 2, hidden=(16,))
            >>> loss = ConRFTLoss(actor, None, q_weight=0.0)  # BC only
            >>> demos = TensorDict({"z": torch.randn(6, 8), "action": torch.rand(6, 2) * 2 - 1}, [6])
            >>> loss_actor, info = loss.actor_loss(demos)
            >>> loss_actor.backward()
            >>> sorted(info)
            ['bc_loss']
        """
        q_weight = self._weight("q_weight", q_weight)
        self._check_keys(tensordict, self._keys_for(actor=True, critic=bool(q_weight), bellman=False))
        shared = self._actor_pass(tensordict, next_action=False, bc=True, policy_action=bool(q_weight))
        if not q_weight:
            return self.bc_weight * shared.loss_bc, {"bc_loss": shared.loss_bc.detach()}
        critic = self.qvalue_network
        with torch.no_grad(), self.qvalue_network_params.to_module(critic):
            critic_features = critic.features(tensordict)
        return self._actor_terms(shared, critic_features, q_weight)

    def _actor_terms(self, shared: _ActorPass, critic_features: torch.Tensor, q_weight: float):
        """The actor loss from the actor's pass and the critic's (detached) features at ``s``."""
        critic = self.qvalue_network
        with self.qvalue_network_params.detach().to_module(critic):  # the Q term cannot move the critic
            q_policy = critic.values(critic_features, shared.policy_action).mean(-1)
        q_scale = 1 / q_policy.abs().mean().detach().clamp_min(1e-3) if self.normalize_q else torch.ones(())
        loss_actor = self.bc_weight * shared.loss_bc - q_weight * q_scale * q_policy.mean()
        return loss_actor, {
            "bc_loss": shared.loss_bc.detach(),
            "q_policy": q_policy.mean().detach(),
            "q_scale": q_scale,
        }

    def qvalue_loss(
        self, tensordict: TensorDictBase, *, calql_weight: float | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The critic loss: every member's Bellman regression, plus ``calql_weight`` times the Cal-QL term.

        It writes each row's TD error (max over the members) to the ``priority`` key of ``tensordict``. The actor
        gets no gradient from it.

        Args:
            tensordict: the batch, with every key of ``in_keys`` (and ``mc_return`` with Cal-QL on).
            calql_weight: the Cal-QL term's weight for this call; ``None`` uses the ``calql_weight`` attribute.

        Returns:
            The differentiable critic loss and a dict of detached diagnostics: ``pred_value`` and
            ``target_value`` (batch means), and ``calql_loss`` with Cal-QL on.

        Raises:
            RuntimeError: the loss was built without a critic.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from kf_torchrl.modules import ConsistencyActor, EnsembleCritic, LatentBackbone
            >>> def backbone():
            ...     return LatentBackbone(("z",), (8,), None, projection_dim=4)
            >>> loss = ConRFTLoss(ConsistencyActor(backbone(), 2, hidden=(16,)), EnsembleCritic(backbone(), 2))
            >>> batch = TensorDict({"z": torch.randn(6, 8), "action": torch.rand(6, 2) * 2 - 1, "next": {
            ...     "z": torch.randn(6, 8), "reward": torch.randn(6, 1), "done": torch.zeros(6, 1, dtype=torch.bool),
            ...     "terminated": torch.zeros(6, 1, dtype=torch.bool)}, "mc_return": torch.randn(6, 1)}, [6])
            >>> loss_qvalue, info = loss.qvalue_loss(batch, calql_weight=1.0)
            >>> loss_qvalue.backward()
            >>> sorted(info), batch["td_error"].shape
            (['calql_loss', 'pred_value', 'target_value'], torch.Size([6]))
        """
        if not self.has_critic:
            raise RuntimeError(
                "this ConRFTLoss has no critic (qvalue_network=None): it has no qvalue_loss; actor_loss is its BC loss"
            )
        calql_weight = self._weight("calql_weight", calql_weight)
        self._check_keys(tensordict, self._keys_for(actor=bool(calql_weight), critic=True, bellman=True))
        shared = self._actor_pass(
            tensordict, next_action=True, bc=False, policy_action=False, features=bool(calql_weight)
        )
        loss_qvalue, diagnostics, _ = self._qvalue_terms(tensordict, shared, calql_weight)
        return loss_qvalue, diagnostics

    def _qvalue_terms(self, tensordict: TensorDictBase, shared: _ActorPass, calql_weight: float):
        """The critic loss, its diagnostics and the critic's features at ``s`` (for the actor's Q term)."""
        keys, critic = self.tensor_keys, self.qvalue_network
        action, next_td = tensordict.get(keys.action), tensordict.get("next")
        # Bellman target from the current actor's next action and the min over two target critics.
        with torch.no_grad():
            with self.target_qvalue_network_params.to_module(critic):
                next_values = critic.values(critic.features(next_td), shared.next_action)
            pair = torch.randperm(self.num_critics)[:2]
            target_td = TensorDict(
                {
                    "next": next_td.select(keys.reward, keys.done, keys.terminated).set(
                        keys.state_action_value, next_values[..., pair].min(-1, keepdim=True).values
                    )
                },
                tensordict.batch_size,
            )
            target_value = self.value_estimator.value_estimate(target_td).squeeze(-1)
        with self.qvalue_network_params.to_module(critic):
            critic_features = critic.features(tensordict)
            values = critic.values(critic_features, action)
        loss_qvalue = ((values - target_value.unsqueeze(-1)) ** 2).sum(-1).mean()
        diagnostics = {"pred_value": values.mean().detach(), "target_value": target_value.mean().detach()}
        if calql_weight:
            loss_calql = self._calql_term(shared.features.detach(), critic_features, values, tensordict)
            loss_qvalue = loss_qvalue + calql_weight * loss_calql
            diagnostics["calql_loss"] = loss_calql.detach()
        tensordict.set(keys.priority, (values.detach() - target_value.unsqueeze(-1)).abs().max(-1).values)
        return loss_qvalue, diagnostics, critic_features

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes the actor and the critic losses with the default weights (``q_weight``, ``calql_weight``).

        The values are those of :meth:`actor_loss` and :meth:`qvalue_loss`, computed from one pass of the actor
        (the next action, the BC term and the policy action) and of the critic at ``s`` shared by both.

        Args:
            tensordict: the batch, with every key of ``in_keys``.

        Returns:
            A TensorDict of ``loss_actor``, ``loss_qvalue`` and the detached diagnostics of both methods; without a
            critic, ``loss_actor`` and ``bc_loss``.
        """
        self._check_keys(tensordict, self.in_keys)
        shared = self._actor_pass(tensordict, next_action=self.has_critic, bc=True, policy_action=self.has_critic)
        if not self.has_critic:
            return TensorDict({"loss_actor": self.bc_weight * shared.loss_bc, "bc_loss": shared.loss_bc.detach()}, [])
        loss_qvalue, value_diagnostics, critic_features = self._qvalue_terms(tensordict, shared, self.calql_weight)
        loss_actor, actor_diagnostics = self._actor_terms(shared, critic_features.detach(), self.q_weight)
        return TensorDict(
            {"loss_actor": loss_actor, "loss_qvalue": loss_qvalue, **actor_diagnostics, **value_diagnostics}, []
        )

    def _calql_term(self, actor_features, critic_features, values, tensordict) -> torch.Tensor:
        """``mean_members(log mean_{a~} exp Q(s, a~) - Q(s, a))`` with policy actions' Q floored at ``mc_return``."""
        actor, critic, n = self.actor_network, self.qvalue_network, self.calql_actions
        if self.tensor_keys.mc_return not in tensordict.keys(True):
            raise KeyError(
                f"Cal-QL needs the Monte Carlo return {self.tensor_keys.mc_return!r} in the batch "
                "(kf_torchrl.data.monte_carlo_returns)"
            )
        shape = (n, *values.shape[:-1], actor.action_dim)
        with torch.no_grad(), self.actor_network_params.to_module(actor):  # sampled actions carry no gradient
            policy_actions = actor.sample(
                actor_features.expand(n, *actor_features.shape), torch.randn(shape, device=values.device)
            )
            random_actions = actor.low + (actor.high - actor.low) * torch.rand(shape, device=values.device)
        with self.qvalue_network_params.to_module(critic):
            features = critic_features.expand(n, *critic_features.shape)
            q_random, q_policy = critic.values(features, random_actions), critic.values(features, policy_actions)
        floor = tensordict.get(self.tensor_keys.mc_return).reshape(1, *values.shape[:-1], 1)
        sampled = torch.cat([q_random, torch.maximum(q_policy, floor)])  # [2n, *batch, members]
        pushed_down = torch.logsumexp(sampled, dim=0) - math.log(2 * n)
        return (pushed_down - values).sum(-1).mean()
