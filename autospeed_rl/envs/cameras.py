"""Offscreen camera images of a MuJoCo simulation, as torchrl observations."""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch
from torchrl.data import Bounded, Composite

__all__ = ["PIXELS_KEY", "CameraRenderer", "camera_names"]

#: The observation entry that holds one image per camera: ``("pixels", camera)``.
PIXELS_KEY = "pixels"


def camera_names(camera: str | Sequence[str]) -> tuple[str, ...]:
    """One camera name or several, as a tuple (a name is not split into letters)."""
    names = (camera,) if isinstance(camera, str) else tuple(camera)
    if not names or len(set(names)) != len(names):
        raise ValueError(f"camera must name one or more distinct cameras, got {camera!r}.")
    return names


class CameraRenderer:
    r"""Renders named cameras of a MuJoCo model straight at ``size``, uint8 ``[3, h, w]``.

    One ``mujoco.Renderer`` (an offscreen OpenGL context) serves every camera; each
    :meth:`render` reads the current state of ``data``. On a machine without a display, set
    ``MUJOCO_GL=egl`` (or ``osmesa``) before MuJoCo is imported; a context that cannot be
    made is an error that says so.

    Args:
        model: the ``mujoco.MjModel``.
        data: its ``mujoco.MjData`` (read at each render).
        cameras: the camera names (in the model's XML).
        size: ``(height, width)``; at most the model's offscreen buffer
            (``<visual><global offheight offwidth>``, 480 x 640 by default).

    Examples:
        >>> import mujoco
        >>> xml = '<mujoco><worldbody><camera name="eye" pos="0 0 1"/>'
        >>> xml += '<geom size=".1"/></worldbody></mujoco>'
        >>> model = mujoco.MjModel.from_xml_string(xml)
        >>> data = mujoco.MjData(model)
        >>> renderer = CameraRenderer(model, data, ["eye"], (24, 32))
        >>> renderer.render()["eye"].shape
        torch.Size([3, 24, 32])
    """

    def __init__(self, model, data, cameras: Sequence[str], size: tuple[int, int]) -> None:
        import mujoco

        height, width = (int(s) for s in size)
        limit = (model.vis.global_.offheight, model.vis.global_.offwidth)
        if not (0 < height <= limit[0] and 0 < width <= limit[1]):
            raise ValueError(
                f"size must be (height, width) within the model's offscreen buffer {limit}, "
                f"got {tuple(size)}."
            )
        known = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        unknown = [name for name in cameras if name not in known]
        if unknown:
            raise ValueError(f"no camera {unknown} in the model; its cameras: {known}.")
        try:
            self._renderer = mujoco.Renderer(model, height, width)
        except Exception as error:  # each GL backend fails its own way
            raise RuntimeError(
                f"MuJoCo could not make an offscreen OpenGL context (MUJOCO_GL="
                f"{os.environ.get('MUJOCO_GL')!r}): {type(error).__name__}: {error}. On a "
                "machine without a display set MUJOCO_GL=egl (or osmesa) before importing "
                "MuJoCo."
            ) from error
        self.data, self.cameras, self.size = data, tuple(cameras), (height, width)

    def spec(self) -> Composite:
        """``Composite`` of one uint8 ``[3, h, w]`` image per camera."""
        shape = (3, *self.size)
        return Composite(
            {name: Bounded(0, 255, shape=shape, dtype=torch.uint8) for name in self.cameras}
        )

    def render(self) -> dict[str, torch.Tensor]:
        """``{camera: uint8 [3, h, w]}`` of the current state."""
        images = {}
        for name in self.cameras:
            self._renderer.update_scene(self.data, camera=name)
            image = self._renderer.render()  # [h, w, 3], a buffer reused by the next render
            images[name] = torch.from_numpy(image.copy()).permute(2, 0, 1).contiguous()
        return images

    def close(self) -> None:
        self._renderer.close()
