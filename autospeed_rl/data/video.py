"""Camera streams as video files: uint8 frames in, frames at given timestamps out (PyAV).

PyAV (``av``) is the video library here because its wheels on the package registry carry
their own FFmpeg (with the SVT-AV1 encoder and dav1d decoder that LeRobot's AV1 videos
need, and x264): ``pip install av`` is all a user needs. torchcodec would need an FFmpeg
installed beside it by other means.

Frames are ``[T, 3, h, w]`` uint8 (channels first, as the simulators and the datasets
here hold them); a frame's time is its presentation timestamp in seconds.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator, Sequence
from fractions import Fraction
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["FrameMismatchError", "read_video_frames", "resize_frames", "write_video"]


class FrameMismatchError(ValueError):
    """No video frame lies within the tolerance of a requested timestamp; ``position`` is
    that timestamp's index in the request."""

    def __init__(self, message: str, *, position: int) -> None:
        super().__init__(message)
        self.position = position


def resize_frames(frames: np.ndarray | torch.Tensor, size: Sequence[int]) -> np.ndarray:
    """``[N, 3, H, W]`` uint8 frames resized to ``size = (h, w)``: ``[N, 3, h, w]`` uint8.

    Bilinear with antialiasing (a smaller size averages the pixels it covers rather than
    skipping them), rounded to the nearest integer; frames already of that size are
    returned as they are.
    """
    frames = torch.as_tensor(frames)
    size = list(size)
    if len(size) != 2 or not all(isinstance(s, int) and s >= 1 for s in size):
        raise ValueError(f"image_size must be (height, width), two ints >= 1, got {size}.")
    height, width = size
    if frames.dtype != torch.uint8 or frames.dim() != 4 or frames.shape[1] != 3:
        raise ValueError(
            f"frames must be uint8 [N, 3, H, W], got {frames.dtype} {tuple(frames.shape)}."
        )
    if tuple(frames.shape[2:]) == (height, width):
        return frames.numpy()
    resized = F.interpolate(
        frames.float(), size=(height, width), mode="bilinear", antialias=True, align_corners=False
    )
    return resized.round_().clamp_(0, 255).to(torch.uint8).numpy()


def write_video(
    path: str | Path,
    frames: np.ndarray | torch.Tensor | Iterable[np.ndarray | torch.Tensor],
    fps: float,
    *,
    codec: str = "libsvtav1",
    pix_fmt: str = "yuv420p",
    options: dict[str, str] | None = None,
) -> None:
    """Encodes ``frames`` ``[T, 3, h, w]`` uint8 into ``path``, frame ``t`` at ``t / fps``.

    Args:
        path: the file (``.mp4``); its folder must exist.
        frames: uint8 ``[T, 3, h, w]``, ``h`` and ``w`` even (4:2:0 chroma subsampling), or
            an iterable of such blocks (one episode after another, say), encoded in turn so
            that only one block is in memory at a time.
        fps: the frame rate.

    Keyword Args:
        codec: an FFmpeg encoder: ``"libsvtav1"`` (LeRobot's default), ``"libx264"``, ...
        pix_fmt: the stored pixel format. Defaults to ``"yuv420p"`` (LeRobot's).
        options: the encoder's options, e.g. ``{"crf": "30", "g": "2"}`` (LeRobot's: a
            key frame every 2 frames, for fast random access).
    """
    import av

    blocks = [frames] if isinstance(frames, (np.ndarray, torch.Tensor)) else frames
    rate = Fraction(fps).limit_denominator(1001)
    with _thread_scheduling_kept(), av.open(str(path), mode="w") as container:
        stream = None
        for block in blocks:
            block = np.asarray(block)
            if block.dtype != np.uint8 or block.ndim != 4 or block.shape[1] != 3:
                raise ValueError(
                    f"{path}: frames must be uint8 [T, 3, h, w], got {block.dtype} {block.shape}."
                )
            if stream is None:
                if block.shape[2] % 2 or block.shape[3] % 2:
                    raise ValueError(
                        f"{path}: {pix_fmt} needs an even height and width, got {block.shape[2:]}."
                    )
                stream = container.add_stream(codec, rate=rate, options=dict(options or {}))
                stream.height, stream.width, stream.pix_fmt = *block.shape[2:], pix_fmt
            elif block.shape[2:] != (stream.height, stream.width):
                raise ValueError(
                    f"{path}: a block of frames {block.shape[2:]} in a video of "
                    f"{(stream.height, stream.width)}."
                )
            for image in block:
                frame = av.VideoFrame.from_ndarray(
                    np.ascontiguousarray(image.transpose(1, 2, 0)), format="rgb24"
                )
                container.mux(stream.encode(frame))
        if stream is None:
            raise ValueError(f"{path}: no frame to write.")
        container.mux(stream.encode())  # flush


@contextlib.contextmanager
def _thread_scheduling_kept() -> Iterator[None]:
    """Puts the calling thread's scheduling policy and priority back as they were.

    SVT-AV1 (``libsvtav1``), opened by a process running as root, switches the thread that
    opens it to real-time scheduling (``SCHED_FIFO`` at priority 99) and leaves it so.
    Whatever that thread computes afterwards then holds its core against every process
    that is not real-time, and a process it waits on there (a spawned worker of a
    ``ParallelEnv``, say) may never run again.
    """
    if not hasattr(os, "sched_getscheduler"):  # not Linux: no such policies
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if (os.sched_getscheduler(0), os.sched_getparam(0)) != (policy, param):
            os.sched_setscheduler(0, policy, param)


def read_video_frames(
    path: str | Path,
    timestamps: np.ndarray | Sequence[float],
    *,
    size: Sequence[int] | None = None,
    tolerance_s: float = 1e-4,
) -> np.ndarray:
    """The frames of ``path`` at ``timestamps`` (seconds): ``[N, 3, h, w]`` uint8.

    The file is decoded once, in order; each timestamp takes the decoded frame nearest to
    it, which must lie within ``tolerance_s`` (LeRobot's default, 1e-4 s): a timestamp
    that no frame matches (a data file and a video out of step, a video cut short) is an
    error naming the file, the timestamp's position and the nearest frame's time.

    Args:
        path: the video file.
        timestamps: ``[N]`` seconds from the file's start, in any order.

    Keyword Args:
        size: ``(h, w)`` to resize each frame to (:func:`resize_frames`); None: as stored.
        tolerance_s: the largest distance from a timestamp to its frame.

    Raises:
        FrameMismatchError: a timestamp without a frame (its ``position`` says which).
    """
    import av

    path = Path(path)
    if not (np.isfinite(tolerance_s) and tolerance_s >= 0):
        raise ValueError(f"tolerance_s must be finite and >= 0, got {tolerance_s}.")
    wanted = np.asarray(timestamps, dtype=np.float64)
    if wanted.ndim != 1 or not len(wanted) or not np.isfinite(wanted).all():
        raise ValueError(
            f"{path}: timestamps must be finite seconds [N >= 1], got shape {wanted.shape}."
        )
    if not path.is_file():
        raise FileNotFoundError(f"no video file {path}.")
    order = np.argsort(wanted, kind="stable")
    out: np.ndarray | None = None
    best = np.full(len(wanted), np.inf)  # distance from each timestamp to its frame so far
    times = []
    position = 0  # the first timestamp (in order) whose frame may still come
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            for frame in container.decode(stream):
                if frame.pts is None:
                    raise ValueError(f"{path}: frame {len(times)} has no timestamp.")
                time = float(frame.pts * stream.time_base)
                times.append(time)
                # the timestamps this frame is nearer to than any earlier one; later frames
                # are further from timestamps behind this one, so those are settled
                while position < len(order) and wanted[order[position]] < time - tolerance_s:
                    position += 1
                if position == len(order):
                    break  # every timestamp is behind this frame: settled
                chosen = []
                for k in order[position:]:
                    if wanted[k] > time + tolerance_s:
                        break
                    distance = abs(wanted[k] - time)
                    if distance < best[k]:
                        best[k] = distance
                        chosen.append(k)
                if not chosen:
                    continue
                image = frame.to_ndarray(format="rgb24").transpose(2, 0, 1)[None]
                if size is not None:
                    image = resize_frames(image, size)
                if out is None:
                    out = np.zeros((len(wanted), *image.shape[1:]), dtype=np.uint8)
                out[chosen] = image
    except av.error.FFmpegError as error:
        raise ValueError(f"{path}: not a readable video ({error}).") from None
    unmatched = np.flatnonzero(~np.isfinite(best))
    if len(unmatched):
        k = int(unmatched[0])
        nearest = min(times, key=lambda t: abs(t - wanted[k])) if times else None
        raise FrameMismatchError(
            f"{path}: no frame within {tolerance_s} s of timestamp {wanted[k]:.6f} s (position "
            f"{k} of {len(wanted)}; nearest frame at {nearest} s, {len(times)} frames decoded): "
            "the video and the data's timestamps disagree.",
            position=k,
        )
    return out
