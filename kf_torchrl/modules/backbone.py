"""``LatentBackbone``: the default observation backbone of the actor and the critic.

A backbone is any ``TensorDictModule`` that reads observation keys and writes one feature vector (``features_key``,
``[*batch, feature_dim]``) and has a ``feature_dim`` attribute. ``ConsistencyActor`` and ``EnsembleCritic`` only
see that vector, so a larger model (a vision-language-action backbone reading TorchRL's VLA keys
``("observation", "image")``, ``("observation", "wrist_image")``, ``("observation", "state")`` and
``"language_instruction"``) takes this one's place without any other change; see ``ConsistencyActor``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn


class LatentBackbone(TensorDictModuleBase):
    """Frozen-encoder latents of each view, projected small, with proprioception and a task vector.

    Each view's latent goes through its own ``Linear -> LayerNorm -> tanh`` bottleneck (as SERL/DrQ do after a
    frozen image encoder). Feed it compact latents (``GridPooling`` of the VQ grid, through ``LatentEncoding``):
    the projection of 512-d latents is most of the learner's arithmetic.

    Args:
        latent_keys: per-view latent keys written by ``LatentEncoding``.
        latent_dims: their sizes, in the same order.
        proprio_key: the proprioception key (``None``: none).
        proprio_dim: its size.
        projection_dim: output size of each view's bottleneck.
        task_vector: a fixed instruction embedding (e.g. ``TaskEmbedding`` or ``SentenceEmbedding`` of the task's
            instruction), appended to every feature vector; ``None`` for none.
        features_key: where the features are written.
        stage_key: optional key of a reward machine's state (``KeyframeProgressReward``'s ``keyframe_stage``,
            ``[*batch, 1]`` integers), appended as a one-hot of ``num_stages`` entries: the reward depends on the
            stage, so a critic that does not see it is asked to fit a function of what it cannot observe.
        num_stages: the one-hot's size (H + 1 for H targets); indices beyond it are clamped to the last.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> backbone = LatentBackbone(("front", "wrist"), (16, 16), "proprio", 7, projection_dim=8,
        ...                           task_vector=torch.zeros(4))
        >>> td = TensorDict({"front": torch.randn(3, 16), "wrist": torch.randn(3, 16), "proprio": torch.randn(3, 7)},
        ...                 [3])
        >>> backbone(td)["observation_features"].shape, backbone.feature_dim
        (torch.Size([3, 27]), 27)
        >>> staged = LatentBackbone(("front",), (16,), None, projection_dim=8, stage_key="keyframe_stage", num_stages=3)
        >>> td["keyframe_stage"] = torch.tensor([[0], [2], [5]])
        >>> staged(td)["observation_features"][:, -3:].tolist(), staged.in_keys
        ([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], ['front', 'keyframe_stage'])
    """

    def __init__(
        self,
        latent_keys: Sequence[NestedKey] = ("image_latent", "wrist_image_latent"),
        latent_dims: Sequence[int] = (512, 512),
        proprio_key: NestedKey | None = "proprio",
        proprio_dim: int = 7,
        projection_dim: int = 64,
        task_vector: torch.Tensor | None = None,
        features_key: NestedKey = "observation_features",
        stage_key: NestedKey | None = None,
        num_stages: int = 0,
    ):
        super().__init__()
        if len(latent_keys) != len(latent_dims):
            raise ValueError(f"one size per latent key: got {len(latent_dims)} sizes for {list(latent_keys)}")
        if projection_dim < 1 or any(d < 1 for d in latent_dims) or (proprio_key is not None and proprio_dim < 1):
            raise ValueError("latent_dims, proprio_dim and projection_dim must be >= 1")
        if (stage_key is None) != (num_stages == 0) or num_stages < 0:
            raise ValueError(
                f"a stage key needs num_stages >= 1 and num_stages a stage key; got {stage_key!r}, {num_stages}"
            )
        self.latent_keys = list(latent_keys)
        self.proprio_key = proprio_key
        self.stage_key, self.num_stages = stage_key, num_stages
        self.in_keys = self.latent_keys + ([proprio_key] if proprio_key is not None else [])
        self.in_keys += [stage_key] if stage_key is not None else []
        self.out_keys = [features_key]
        self.projections = nn.ModuleList(
            nn.Sequential(nn.Linear(dim, projection_dim), nn.LayerNorm(projection_dim), nn.Tanh())
            for dim in latent_dims
        )
        task_vector = torch.zeros(0) if task_vector is None else torch.as_tensor(task_vector).float().flatten()
        self.register_buffer("task_vector", task_vector)
        self.feature_dim = (
            projection_dim * len(latent_dims)
            + (proprio_dim if proprio_key is not None else 0)
            + task_vector.numel()
            + num_stages
        )

    def features(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The feature vector ``[*batch, feature_dim]`` of an observation, without writing it."""
        parts = [project(tensordict.get(key)) for key, project in zip(self.latent_keys, self.projections)]
        if self.proprio_key is not None:
            parts.append(tensordict.get(self.proprio_key).float())
        if self.task_vector.numel():
            parts.append(self.task_vector.expand(*parts[0].shape[:-1], -1))
        if self.stage_key is not None:
            stage = tensordict.get(self.stage_key).squeeze(-1).long().clamp(0, self.num_stages - 1)
            parts.append(nn.functional.one_hot(stage, self.num_stages).to(parts[0].dtype))
        return torch.cat(parts, dim=-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self.out_keys[0], self.features(tensordict))


class GridPooling(nn.Module):
    """Average-pools flattened ``[C, g, g]`` code-grid latents over ``pool x pool`` cells, keeping the layout.

    Run once per env step (wrapped in ``LatentEncoding``) so the replay stores the compact latents and the learner
    never pools: 2 x 2 pooling takes the VQ encoder's 512-d latents to 128-d.

    Examples:
        >>> import torch
        >>> pooling = GridPooling(channels=8, side=8, pool=2)
        >>> pooling(torch.randn(3, 512)).shape, pooling.out_dim
        (torch.Size([3, 128]), 128)
    """

    def __init__(self, channels: int, side: int, pool: int = 2):
        super().__init__()
        if min(channels, side, pool) < 1 or side % pool:
            raise ValueError(
                f"need channels, side, pool >= 1 and side divisible by pool; got {channels}, {side}, {pool}"
            )
        self.channels, self.side, self.pool = channels, side, pool
        self.out_dim = channels * (side // pool) ** 2

    def forward(self, *latents: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, ...]:
        pooled = tuple(
            nn.functional.avg_pool2d(z.reshape(-1, self.channels, self.side, self.side), self.pool).reshape(
                *z.shape[:-1], self.out_dim
            )
            for z in latents
        )
        return pooled[0] if len(pooled) == 1 else pooled


def backbone_features(backbone: TensorDictModuleBase, tensordict: TensorDictBase) -> torch.Tensor:
    """Runs any backbone on ``tensordict`` and returns its features, leaving ``tensordict`` untouched.

    The actor and the critic each have a backbone writing the same key; running them on a shallow selection keeps
    one's features from overwriting the other's.
    """
    if isinstance(backbone, LatentBackbone):
        return backbone.features(tensordict)
    return backbone(tensordict.select(*backbone.in_keys, strict=False)).get(backbone.out_keys[0])
