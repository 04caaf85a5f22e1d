r"""DCT retiming: the paper's Motion Speed Transform as pure torch functions.

A window of actions ``A`` of shape ``[..., H0, D]`` (time on axis ``-2``) is
mapped to the frequency domain by the orthonormal DCT-II along time,
``C = DCT(A)``, and read back at fractional times by evaluating the inverse-DCT
basis there:

.. math::

    \tilde A = B(t)\, C, \qquad
    B(t)_{i,k} = \sqrt{2 / H_0}\; \alpha_k \cos\Big(\frac{\pi k (t_i + 0.5)}{H_0}\Big),
    \qquad \alpha_0 = 1/\sqrt{2},\ \alpha_k = 1.

Retiming at speed ratio ``r`` reads ``t_i = i r`` for ``i = 0..H-1``: ``r = 1``
gives back ``A[:H]``, ``r = 2`` gives ``A[0:2H:2]`` and non-integer ratios
interpolate. Past index ``H0 - 1`` the cosine series mirrors the signal, so a
window must be long enough that no sample time runs past its end
(:func:`window_length`).

Delta dimensions (actions that command a displacement, not a position) are
retimed as a path: ``X = [0, cumsum(A)]`` (``H0 + 1`` points) is resampled at
``t_i = i r`` for ``i = 0..H`` and differenced back into ``H`` deltas, so a
faster candidate covers more distance per step instead of merely sampling the
same small deltas more sparsely.

Every map here is linear in the window: for one ``(H0, ratios, H)`` the
operator ``[M, H, H0]`` is built once (cached) and candidate generation is a
single batched matmul.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch

__all__ = [
    "ACTION_KINDS",
    "check_finite",
    "check_ratios",
    "cosine_basis",
    "dct_matrix",
    "delta_dims_of",
    "dims_mask",
    "interpolation_matrix",
    "path_interpolation_matrix",
    "resample",
    "retime",
    "retiming_operator",
    "unit_ratio_index",
    "window_length",
]

# Products such as (H - 1) * r carry float rounding (15 * 1.4 = 21.000000000000004):
# lengths are rounded with this slack so an exact product is not bumped by one.
_LENGTH_SLACK = 1e-9


def check_ratios(ratios: Sequence[float] | torch.Tensor) -> tuple[float, ...]:
    """Validates a set of speed ratios and returns them as a tuple of floats.

    Args:
        ratios: a 1-D sequence or tensor of ``M >= 1`` distinct, finite,
            positive speed ratios.

    Raises:
        ValueError: if ``ratios`` is not 1-D, is empty, or holds a value that
            is not finite, is ``<= 0`` or appears twice.
    """
    # Plain Python on purpose: this runs on every call and M is small.
    if isinstance(ratios, (str, bytes)):  # "12" would otherwise read as [1, 2]
        raise ValueError(f"ratios must be a sequence of numbers, got the string {ratios!r}.")
    if hasattr(ratios, "tolist"):
        ratios = ratios.tolist()
    try:
        values = tuple(float(r) for r in ratios)
    except TypeError:
        values = ()
    if not values:
        raise ValueError(f"ratios must be a non-empty 1-D sequence of numbers, got {ratios}.")
    if not all(math.isfinite(r) for r in values):
        raise ValueError(f"ratios must be finite, got {list(values)}.")
    if any(r <= 0 for r in values):
        raise ValueError(f"ratios must be > 0, got {list(values)}.")
    if len(set(values)) != len(values):
        raise ValueError(f"ratios must be distinct, got {list(values)}.")
    return values


def unit_ratio_index(ratios: Sequence[float]) -> int:
    """The index of the ratio closest to 1: the demonstration's own speed (first on ties)."""
    values = check_ratios(ratios)
    return min(range(len(values)), key=lambda m: abs(values[m] - 1.0))


def window_length(
    horizon: int, ratios: Sequence[float] | torch.Tensor, *, delta: bool = False
) -> int:
    r"""The shortest window ``H0`` from which ``retime`` needs no extrapolation.

    Absolute dimensions sample the window at ``t_i = i r`` for ``i < H``, so the
    last sample time ``(H - 1) r_max`` must not pass the last index ``H0 - 1``:
    ``H0 = ceil((H - 1) r_max) + 1``. Delta dimensions sample the path, which
    has ``H0 + 1`` points, at ``t_i = i r`` for ``i <= H``: ``H0 = ceil(H r_max)``.

    Args:
        horizon: the candidate chunk length ``H``.
        ratios: the speed ratios.

    Keyword Args:
        delta: the length for delta dimensions instead of absolute ones.

    Examples:
        >>> window_length(16, [0.8, 1.0, 1.5, 2.2])
        34
        >>> window_length(16, [0.8, 1.0, 1.5, 2.2], delta=True)
        36
    """
    _check_horizon(horizon)
    return _window_length(horizon, check_ratios(ratios), delta)


def _window_length(horizon: int, ratios: tuple[float, ...], delta: bool) -> int:
    r_max = max(ratios)
    if delta:
        return max(1, math.ceil(horizon * r_max - _LENGTH_SLACK))
    return math.ceil((horizon - 1) * r_max - _LENGTH_SLACK) + 1


def dct_matrix(
    n: int, *, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
) -> torch.Tensor:
    r"""The orthonormal DCT-II matrix ``[n, n]`` (cached: treat it as read-only).

    ``D[k, j] = sqrt(2 / n) a_k cos(pi k (j + 0.5) / n)``, so ``D @ x`` equals
    ``scipy.fft.dct(x, type=2, norm="ortho", axis=0)`` and ``D.T`` is its inverse.
    """
    if n < 1:
        raise ValueError(f"the DCT length must be >= 1, got {n}.")
    return _cached_dct_matrix(int(n), dtype, torch.device(device or "cpu"))


@functools.lru_cache(maxsize=64)
def _cached_dct_matrix(n: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    with torch.inference_mode(False), torch.no_grad():
        samples = torch.arange(n, dtype=torch.float64)
        return cosine_basis(samples, n).T.contiguous().to(dtype=dtype, device=device)


def cosine_basis(times: torch.Tensor, n: int) -> torch.Tensor:
    r"""The inverse-DCT basis of length ``n`` evaluated at fractional times.

    Args:
        times: sample times ``[..., T]`` in units of the signal's steps
            (floating point).
        n: the signal length ``H0``.

    Returns:
        ``B`` of shape ``[..., T, n]`` with
        ``B[..., i, k] = sqrt(2 / n) a_k cos(pi k (t_i + 0.5) / n)``; at integer
        times ``0..n-1`` it is the inverse DCT-II matrix.
    """
    _check_times(times)
    frequency, phase, scale = _basis_constants(int(n), times.dtype, times.device)
    return scale * _cosines(times, frequency, phase)


def _check_times(times: torch.Tensor) -> None:
    if not times.is_floating_point():
        raise TypeError(f"times must be floating point, got dtype {times.dtype}.")


def _cosines(times: torch.Tensor, frequency: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
    """``cos(pi k (t + 0.5) / n)`` ``[..., T, n]``, the basis without its scale."""
    return torch.cos(torch.addcmul(phase, times.unsqueeze(-1), frequency))


@functools.lru_cache(maxsize=64)
def _basis_constants(
    n: int, dtype: torch.dtype, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``pi k / n``, ``0.5 pi k / n`` and ``sqrt(2 / n) a_k`` for ``k < n`` (cached)."""
    with torch.inference_mode(False), torch.no_grad():
        k = torch.arange(n, dtype=torch.float64)
        scale = torch.full((n,), math.sqrt(2.0 / n), dtype=torch.float64)
        scale[0] = math.sqrt(1.0 / n)
        frequency = math.pi * k / n
        constants = (frequency, 0.5 * frequency, scale)
        return tuple(x.to(dtype=dtype, device=device) for x in constants)


def interpolation_matrix(times: torch.Tensor, n: int) -> torch.Tensor:
    """The linear map ``[..., T, n]`` from ``n`` samples to their DCT interpolant at ``times``.

    ``interpolation_matrix(t, n) @ x`` evaluates at ``t`` the cosine series
    that passes through the samples ``x[0..n-1]``: ``B(t) D``.
    """
    return _interpolate(times, n, path=False)


def path_interpolation_matrix(times: torch.Tensor, n: int) -> torch.Tensor:
    """The linear map ``[..., T, n]`` from ``n`` deltas to their path's interpolant at ``times``.

    ``path_interpolation_matrix(t, n) @ x`` evaluates at ``t`` the cosine series through
    the ``n + 1`` points of the path ``X = [0, cumsum(x)]``: ``B(t) D L`` with ``L`` the
    ``[n + 1, n]`` cumulative sum.
    """
    return _interpolate(times, n, path=True)


def _interpolate(times: torch.Tensor, n: int, *, path: bool) -> torch.Tensor:
    _check_times(times)
    frequency, phase, operator = _interpolation_constants(int(n), path, times.dtype, times.device)
    # B(t) D as cos(pi k (t + 0.5) / n) @ (diag(sqrt(2 / n) a_k) D): three ops, because NTA
    # evaluates it at every control step, where each op's dispatch costs more than its maths
    return _cosines(times, frequency, phase) @ operator


@functools.lru_cache(maxsize=64)
def _interpolation_constants(
    n: int, path: bool, dtype: torch.dtype, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The basis' ``pi k / m`` and ``0.5 pi k / m`` and the operator ``diag(scale) D`` (times
    ``L`` for a path) over the ``m`` points interpolated (``n``, or ``n + 1`` for a path)."""
    points = n + 1 if path else n
    with torch.inference_mode(False), torch.no_grad():
        frequency, phase, scale = _basis_constants(points, torch.float64, torch.device("cpu"))
        operator = scale.unsqueeze(-1) * dct_matrix(points)
        if path:
            operator = operator @ torch.tril(torch.ones(n + 1, n, dtype=torch.float64), -1)
        return tuple(x.to(dtype=dtype, device=device) for x in (frequency, phase, operator))


def resample(signal: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
    """Evaluates ``signal`` at fractional indices by DCT interpolation.

    Args:
        signal: ``[..., n, D]``, time on axis ``-2``.
        times: ``[T]`` (the same times for every leading index) or ``[..., T]``
            broadcastable against ``signal``'s leading dims.

    Returns:
        ``[..., T, D]`` in ``signal``'s dtype: exactly ``signal[..., t, :]`` at
        integer ``t``.
    """
    if signal.dim() < 2:
        raise ValueError(
            f"signal must be shaped [..., n, D] (time on axis -2), got {tuple(signal.shape)}."
        )
    operator = interpolation_matrix(times.to(torch.float64), signal.shape[-2])
    return operator.to(signal.dtype) @ signal


def retiming_operator(
    window: int,
    ratios: Sequence[float] | torch.Tensor,
    horizon: int,
    *,
    delta: bool = False,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    r"""The linear operator ``[M, H, H0]`` that maps a window to its M retimed chunks.

    Absolute: ``O[m] = B(i r_m) D`` for ``i < H``. Delta: ``O[m] = Diff B'(i r_m) D' S``
    for ``i <= H``, where ``S`` integrates ``H0`` deltas into the ``H0 + 1``-point path
    ``[0, cumsum]``, ``B' D'`` interpolates that path and ``Diff`` takes consecutive
    differences. Built in float64 once per ``(H0, ratios, H, delta, dtype, device)``
    and cached: treat the result as read-only.
    """
    _check_horizon(horizon)
    return _cached_operator(
        int(window),
        check_ratios(ratios),
        int(horizon),
        bool(delta),
        dtype,
        torch.device(device or "cpu"),
    )


@functools.lru_cache(maxsize=128)
def _cached_operator(
    window: int,
    ratios: tuple[float, ...],
    horizon: int,
    delta: bool,
    dtype: torch.dtype,
    device: torch.device,
) -> torch.Tensor:
    # A cached tensor made under inference_mode could never enter autograd later.
    with torch.inference_mode(False), torch.no_grad():
        r = torch.tensor(ratios, dtype=torch.float64).unsqueeze(-1)
        if not delta:
            times = r * torch.arange(horizon, dtype=torch.float64)
            operator = interpolation_matrix(times, window)
        else:
            times = r * torch.arange(horizon + 1, dtype=torch.float64)
            path = path_interpolation_matrix(times, window)
            operator = path[:, 1:] - path[:, :-1]
        # Stored as [H0, M * H] in memory (a transposed view is returned) because that is
        # the layout _apply_operator multiplies by: no copy on the hot path.
        flat = operator.reshape(len(ratios) * horizon, window).T.contiguous()
        return flat.to(dtype=dtype, device=device).T.unflatten(0, (len(ratios), horizon))


def retime(
    window: torch.Tensor,
    ratios: Sequence[float] | torch.Tensor,
    horizon: int,
    *,
    delta_dims: Sequence[int] | None = None,
) -> torch.Tensor:
    r"""Retimes a window of actions at each speed ratio.

    Args:
        window: ``[..., H0, D]`` actions, time on axis ``-2``, float32 or
            float64. Its whole length is used: the interpolant depends on ``H0``.
        ratios: ``M`` distinct positive speed ratios (``r > 1`` is faster).
        horizon: the candidate length ``H``.

    Keyword Args:
        delta_dims: indices into ``D`` of the dimensions that command
            displacements; they are retimed as a path (see the module
            docstring). The others are absolute.

    Returns:
        ``[..., M, H, D]`` candidates, in ``window``'s dtype and device,
        differentiable with respect to ``window``.

    Raises:
        ValueError: bad ratios, ``horizon < 1``, a window holding NaN or inf, or
            a window shorter than :func:`window_length` for its dimension kinds.

    Examples:
        >>> import torch
        >>> window = torch.arange(8.0).view(8, 1)  # a ramp
        >>> retime(window, [1.0, 2.0, 1.5], horizon=4)[..., 0].round(decimals=3)
        tensor([[0.0000, 1.0000, 2.0000, 3.0000],
                [0.0000, 2.0000, 4.0000, 6.0000],
                [0.0000, 1.5140, 3.0000, 4.5050]])
        >>> deltas = torch.ones(8, 1)  # unit steps: the path is the ramp above
        >>> retime(deltas, [1.0, 2.0], horizon=3, delta_dims=[0])[..., 0].round(decimals=3)
        tensor([[1., 1., 1.],
                [2., 2., 2.]])
    """
    bad = not torch.is_tensor(window) or not window.is_floating_point() or window.dim() < 2
    if bad or window.shape[-1] == 0:
        raise ValueError(
            "window must be a floating point tensor shaped [..., H0, D] with D >= 1, got "
            f"{type(window).__name__} {tuple(getattr(window, 'shape', ()))} "
            f"of dtype {getattr(window, 'dtype', None)}."
        )
    ratios = check_ratios(ratios)
    _check_horizon(horizon)
    check_finite(window, "window")
    length, dims = window.shape[-2], window.shape[-1]
    is_delta = dims_mask(delta_dims, dims, device=window.device)
    kinds = [k for k, present in ((False, (~is_delta).any()), (True, is_delta.any())) if present]
    for delta in kinds:
        needed = _window_length(horizon, ratios, delta)
        if length < needed:
            raise ValueError(
                f"the window has {length} steps but {'delta' if delta else 'absolute'} dims "
                f"at horizon {horizon} and max ratio {max(ratios)} need at least {needed} "
                "(see window_length): a shorter window would be extrapolated."
            )
    chunks = {
        delta: _apply_operator(
            _cached_operator(length, ratios, horizon, delta, window.dtype, window.device), window
        )
        for delta in kinds
    }
    if len(chunks) == 1:
        return next(iter(chunks.values()))
    return torch.where(is_delta, chunks[True], chunks[False])


def _apply_operator(operator: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
    """``[M, H, H0]`` x ``[..., H0, D]`` -> ``[..., M, H, D]`` as one batched GEMM.

    ``window^T @ operator^T`` with the operator contiguous in that layout keeps M x H as
    the wide output dimension: on CPU it is faster than the einsum layout and ten times a
    broadcast ``operator @ window`` (B x M tiny matmuls).
    """
    num, horizon, length = operator.shape
    flat = window.transpose(-2, -1) @ operator.reshape(num * horizon, length).T
    return flat.unflatten(-1, (num, horizon)).movedim(-3, -1)


#: How an action dim commands the robot: a position target, or a displacement per step.
ACTION_KINDS = ("absolute", "delta")


def delta_dims_of(action_kinds: Sequence[str]) -> list[int]:
    """The indices of the ``"delta"`` dims of a per-dimension list of action kinds.

    Examples:
        >>> delta_dims_of(["delta", "delta", "delta", "absolute"])
        [0, 1, 2]
    """
    bad = [kind for kind in action_kinds if kind not in ACTION_KINDS]
    if bad:
        raise ValueError(f"action kinds must be among {ACTION_KINDS}, got {bad}.")
    return [d for d, kind in enumerate(action_kinds) if kind == "delta"]


def dims_mask(
    dims: Sequence[int] | None, num_dims: int, *, device: torch.device | str | None = None
) -> torch.Tensor:
    """A boolean mask ``[num_dims]`` that is True at the given indices (negative ones allowed).

    Raises:
        ValueError: an index out of range or given twice.
    """
    mask = torch.zeros(num_dims, dtype=torch.bool, device=device)
    for dim in dims or ():
        if not -num_dims <= int(dim) < num_dims:
            raise ValueError(f"delta_dims index {dim} is out of range for {num_dims} action dims.")
        if mask[dim]:
            raise ValueError(f"delta_dims names action dim {dim} twice: {list(dims)}.")
        mask[dim] = True
    return mask


def _check_horizon(horizon: int) -> None:
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1, got {horizon}.")


def check_finite(tensor: torch.Tensor, name: str, *, ignore: torch.Tensor | None = None) -> None:
    """Raises ValueError naming ``name``, the count and the first index of any NaN or inf.

    ``ignore``: a bool mask broadcastable to ``tensor`` of entries that may hold anything
    (padding).
    """
    # A finite sum proves every element finite and costs a twentieth of isfinite() on CPU;
    # only a non-finite sum (a bad value, or an overflow of huge ones) pays for the full scan.
    if math.isfinite(float(tensor.detach().sum())):
        return
    bad = ~torch.isfinite(tensor)
    if ignore is not None:
        bad &= ~ignore
    if bad.any():
        where = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(
            f"{name} holds {int(bad.sum())} non-finite value(s); the first is "
            f"{tensor[where].item()} at index {where} of shape {tuple(tensor.shape)}."
        )
