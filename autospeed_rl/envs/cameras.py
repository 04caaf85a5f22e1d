"""Offscreen camera images of a MuJoCo simulation, as torchrl observations."""

from __future__ import annotations

import numbers
import os
from collections.abc import Sequence

import torch
from torchrl.data import Bounded, Composite

from autospeed_rl.keys import PIXELS_KEY

__all__ = [
    "RENDER_QUALITIES",
    "CameraObservations",
    "CameraRenderer",
    "check_cameras",
    "render_options",
]

#: ``"full"``: the model's own rendering (shadows, reflections, skybox, multisampling);
#: ``"fast"``: without them. On a software OpenGL (a CPU-only machine's EGL) the shadow
#: maps and multisampling cost most of a frame; docs/cameras.md has the frame rates of each.
RENDER_QUALITIES = ("full", "fast")


def render_options(cameras: Sequence[str], size: Sequence[int], quality: str) -> dict:
    """The keyword arguments of ``MetaWorldEnv`` and ``AlohaEnv`` that render ``cameras`` at
    ``size`` and ``quality`` (none without cameras: nothing is rendered)."""
    if not cameras:
        return {}
    return {"pixels": True, "camera": list(cameras), "size": tuple(size), "render_quality": quality}


def check_cameras(cameras: Sequence[str], image_size: Sequence[int], quality: str) -> None:
    """Refuses camera names that are not distinct strings, a size that is not two positive
    ints ``(height, width)`` and an unknown render quality; which cameras exist is the
    simulator's to say."""
    if quality not in RENDER_QUALITIES:
        raise ValueError(f"render_quality must be one of {RENDER_QUALITIES}, got {quality!r}.")
    names = list(cameras)
    if not all(isinstance(name, str) and name for name in names) or len(set(names)) != len(names):
        raise ValueError(f"cameras must be distinct camera names, got {names}.")
    size = list(image_size)
    if len(size) != 2 or not all(
        isinstance(s, numbers.Integral) and not isinstance(s, bool) for s in size
    ):
        raise ValueError(f"image_size must be (height, width) ints, got {size}.")
    if min(size) < 1:
        raise ValueError(f"image_size must be positive, got {size}.")


class CameraRenderer:
    r"""Renders named cameras of a MuJoCo model straight at ``size``, uint8 ``[3, h, w]``.

    One ``mujoco.Renderer`` (an offscreen OpenGL context) serves every camera; each
    :meth:`render` reads the current state of ``data``. On a machine without a display, set
    ``MUJOCO_GL=egl`` (or ``osmesa``) before MuJoCo is imported; a context that cannot be
    made is an error that says so.

    ``quality="fast"`` leaves out the shadows, reflections, skybox and multisampling. The
    multisampling is the model's: ``model.vis.quality.offsamples`` is set to 0, which only
    rendering reads, so a renderer made later on the same model renders without it too. A
    policy sees the images it was trained on only when it is evaluated at the same quality.

    Args:
        model: the ``mujoco.MjModel``.
        data: its ``mujoco.MjData`` (read at each render).
        cameras: a camera name or several (in the model's XML).
        size: ``(height, width)``; at most the model's offscreen buffer
            (``<visual><global offheight offwidth>``, 480 x 640 by default).
        quality: ``"full"`` or ``"fast"`` (:data:`RENDER_QUALITIES`). Defaults to
            ``"full"``.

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

    def __init__(
        self,
        model,
        data,
        cameras: str | Sequence[str],
        size: tuple[int, int],
        *,
        quality: str = "full",
    ) -> None:
        import mujoco

        names = (cameras,) if isinstance(cameras, str) else tuple(cameras)
        if not names:
            raise ValueError("cameras must name at least one camera, got none.")
        check_cameras(names, size, quality)
        height, width = (int(s) for s in size)
        limit = (model.vis.global_.offheight, model.vis.global_.offwidth)
        if not (0 < height <= limit[0] and 0 < width <= limit[1]):
            raise ValueError(
                f"size must be (height, width) within the model's offscreen buffer {limit}, "
                f"got {tuple(size)}."
            )
        known = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        unknown = [name for name in names if name not in known]
        if unknown:
            raise ValueError(f"no camera {unknown} in the model; its cameras: {known}.")
        if quality == "fast":  # read when the context is made
            model.vis.quality.offsamples = 0
        try:
            self._renderer = mujoco.Renderer(model, height, width)
        except Exception as error:  # each GL backend fails its own way
            raise RuntimeError(
                f"MuJoCo could not make an offscreen OpenGL context (MUJOCO_GL="
                f"{os.environ.get('MUJOCO_GL')!r}): {type(error).__name__}: {error}. On a "
                "machine without a display set MUJOCO_GL=egl (or osmesa) before importing "
                "MuJoCo."
            ) from error
        self.data, self.cameras, self.size, self.quality = data, names, (height, width), quality
        if quality == "fast":  # the scene keeps its flags: update_scene leaves them be
            for flag in (
                mujoco.mjtRndFlag.mjRND_SHADOW,
                mujoco.mjtRndFlag.mjRND_REFLECTION,
                mujoco.mjtRndFlag.mjRND_SKYBOX,
            ):
                self._renderer.scene.flags[flag] = False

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


class CameraObservations:
    """A MuJoCo :class:`~torchrl.envs.EnvBase`'s optional camera images, as a mixin.

    :meth:`_add_cameras` (after the observation spec is set) adds ``("pixels", camera)`` to
    it, :meth:`_images` is the entry of each reset and step (empty without cameras), and
    :meth:`close` frees the GL context.
    """

    _cameras: CameraRenderer | None = None

    def _add_cameras(
        self, model, data, camera: str | Sequence[str], size: tuple[int, int], quality: str
    ):
        self._cameras = CameraRenderer(model, data, camera, size, quality=quality)
        self.observation_spec[PIXELS_KEY] = self._cameras.spec()

    def _images(self) -> dict:
        """``{"pixels": {camera: [3, h, w]}}`` of the current state, or nothing."""
        return {} if self._cameras is None else {PIXELS_KEY: self._cameras.render()}

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Also frees the cameras' OpenGL context."""
        if self._cameras is not None:
            self._cameras.close()
            self._cameras = None
        super().close(raise_if_closed=raise_if_closed)
