"""``LatentEncoding``: runs a frozen encoder on the observation, once per step, and declares its latents."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import ModuleTransform


class LatentEncoding(ModuleTransform):
    """Writes the latents of a frozen encoder module into the tensordict at every reset and step.

    Later transforms (the keyframe reward) and the policy read these latents instead of encoding the images again.
    TorchRL's ``ModuleTransform`` does the work; this subclass adds what it lacks in TorchRL 0.15: it also encodes
    the reset observation, and it declares the latent keys in the observation spec.

    Args:
        module: a ``TensorDictModule`` from image keys to latent keys (e.g. ``kf_torchrl.encoders``' encoder).
        latent_dims: the size of each of ``module.out_keys``' latents, in the same order.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> module = TensorDictModule(lambda x: x.float().flatten(-3)[..., :4], ["image"], ["image_latent"])
        >>> encoding = LatentEncoding(module, latent_dims=(4,))
        >>> encoding(TensorDict({"image": torch.ones(2, 8, 8, 3, dtype=torch.uint8)}, [2]))["image_latent"].shape
        torch.Size([2, 4])
    """

    def __init__(self, module: TensorDictModuleBase, latent_dims: Sequence[int]):
        if len(latent_dims) != len(module.out_keys):
            raise ValueError(f"one latent size per output key: got {len(latent_dims)} sizes for {module.out_keys}")
        self.latent_dims = tuple(int(d) for d in latent_dims)
        super().__init__(module=module, no_grad=True, observation_spec_transform=self._add_latent_specs)

    def _add_latent_specs(self, observation_spec: Composite) -> Composite:
        for key, dim in zip(self.module.out_keys, self.latent_dims):
            observation_spec[key] = Unbounded(shape=(*observation_spec.shape, dim), dtype=torch.float32)
        return observation_spec

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)
