"""Offscreen rendering of the front and wrist cameras."""

from __future__ import annotations

import mujoco
import numpy as np

MAX_IMAGE_SIDE = 1024


def check_image_size(name: str, size) -> tuple[int, int]:
    """Validates an (height, width) camera size and returns it as a tuple of ints."""
    try:
        height, width = (int(size), int(size)) if np.isscalar(size) else (int(size[0]), int(size[1]))
    except (TypeError, ValueError, IndexError):
        raise ValueError(f"{name} must be an int or a (height, width) pair, got {size!r}") from None
    if not (1 <= height <= MAX_IMAGE_SIDE and 1 <= width <= MAX_IMAGE_SIDE):
        raise ValueError(
            f"{name} {(height, width)} is outside what the renderer gives: 1 to {MAX_IMAGE_SIDE} pixels per side"
        )
    return height, width


class Cameras:
    """One ``mujoco.Renderer`` per image size; renders the named cameras to ``uint8`` arrays.

    Renderers hold an OpenGL context: create them in the process that renders (after forking) and ``close()``
    them explicitly, since EGL and OSMesa raise errors when the garbage collector tears them down at exit.
    """

    def __init__(self, model: mujoco.MjModel, sizes: dict[str, tuple[int, int]]):
        self.sizes = sizes
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        for size in set(sizes.values()):
            self._renderers[size] = mujoco.Renderer(model, height=size[0], width=size[1])

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        renderer = self._renderers[self.sizes[camera]]
        renderer.update_scene(data, camera=camera)
        return renderer.render()

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
