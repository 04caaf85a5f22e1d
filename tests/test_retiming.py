"""retiming.py against independent references: scipy.fft and the paper's formula in numpy."""

import numpy as np
import pytest
import scipy.fft
import torch
from reference import paper_retime, paper_retime_delta

from autospeed_rl.retiming import (
    cosine_basis,
    dct_matrix,
    interpolation_matrix,
    path_interpolation_matrix,
    resample,
    retime,
    retiming_operator,
    window_length,
)

RATIOS = [0.8, 1.0, 1.3, 1.7, 2.2]


def test_dct_matrix_matches_scipy():
    x = np.random.default_rng(0).normal(size=(11, 3))
    ours = dct_matrix(11).numpy() @ x
    np.testing.assert_allclose(ours, scipy.fft.dct(x, type=2, norm="ortho", axis=0), atol=1e-12)


def test_cosine_basis_at_integers_is_scipy_idct():
    coeffs = np.random.default_rng(1).normal(size=(9, 2))
    basis = cosine_basis(torch.arange(9, dtype=torch.float64), 9).numpy()
    np.testing.assert_allclose(
        basis @ coeffs, scipy.fft.idct(coeffs, type=2, norm="ortho", axis=0), atol=1e-12
    )


def test_resample_integer_times_and_fractional_reference():
    rng = np.random.default_rng(2)
    signal = torch.from_numpy(rng.normal(size=(4, 10, 3)))
    np.testing.assert_allclose(
        resample(signal, torch.tensor([0.0, 3.0, 9.0])).numpy(),
        signal[:, [0, 3, 9]].numpy(),
        atol=1e-12,
    )
    # per-row times broadcast against the signal's leading dim
    times = torch.tensor([[0.5], [2.25], [7.75], [8.9]], dtype=torch.float64)
    out = resample(signal, times)
    for row in range(4):
        t = times[row, 0].item()
        expected = paper_retime(signal[row].numpy(), [t], 2)[0, 1]  # sample i=1 at time t
        np.testing.assert_allclose(out[row, 0].numpy(), expected, atol=1e-10)


def test_interpolation_matrix_reproduces_samples():
    np.testing.assert_allclose(
        interpolation_matrix(torch.arange(7, dtype=torch.float64), 7).numpy(), np.eye(7), atol=1e-12
    )


def test_path_interpolation_matrix_is_the_interpolant_of_the_cumulative_path():
    deltas = np.random.default_rng(4).normal(size=(8, 3))
    path = np.concatenate([np.zeros((1, 3)), np.cumsum(deltas, axis=0)])
    times = [0.0, 2.5, 7.3, 8.0]
    ours = path_interpolation_matrix(torch.tensor(times, dtype=torch.float64), 8).numpy() @ deltas
    expected = [paper_retime(path, [t], 2)[0, 1] for t in times]  # the path's sample at t
    np.testing.assert_allclose(ours, expected, atol=1e-10)


@pytest.mark.parametrize("horizon", [1, 5, 16])
def test_retime_matches_paper_formula(horizon):
    length = window_length(horizon, RATIOS)
    window = np.random.default_rng(horizon).normal(size=(length, 4))
    ours = retime(torch.from_numpy(window), RATIOS, horizon)
    np.testing.assert_allclose(ours.numpy(), paper_retime(window, RATIOS, horizon), atol=1e-10)


def test_retime_uses_the_whole_window():
    # the interpolant depends on H0: a longer window with the same prefix gives other values
    rng = np.random.default_rng(3)
    long = rng.normal(size=(30, 2))
    short = long[:20]
    for window in (short, long):
        np.testing.assert_allclose(
            retime(torch.from_numpy(window), [1.3], 10).numpy(),
            paper_retime(window, [1.3], 10),
            atol=1e-10,
        )


def test_retime_exact_identities():
    window = torch.randn(40, 3, dtype=torch.float64)
    out = retime(window, [1.0, 2.0], 16)
    torch.testing.assert_close(out[0], window[:16], atol=1e-10, rtol=0)
    torch.testing.assert_close(out[1], window[0:32:2], atol=1e-10, rtol=0)


def test_retime_delta_integer_ratios_sum_consecutive_deltas():
    deltas = torch.randn(48, 2, dtype=torch.float64)
    out = retime(deltas, [1.0, 2.0, 3.0], 16, delta_dims=[0, 1])
    for m, r in enumerate([1, 2, 3]):
        expected = deltas[: 16 * r].reshape(16, r, 2).sum(1)
        torch.testing.assert_close(out[m], expected, atol=1e-10, rtol=0)


def test_retime_delta_matches_path_reference_and_mixed_dims():
    horizon = 12
    length = max(window_length(horizon, RATIOS, delta=d) for d in (False, True))
    window = np.random.default_rng(4).normal(size=(length, 3))
    ours = retime(torch.from_numpy(window), RATIOS, horizon, delta_dims=[0, -1]).numpy()
    np.testing.assert_allclose(
        ours[..., [0, 2]], paper_retime_delta(window[:, [0, 2]], RATIOS, horizon), atol=1e-10
    )
    np.testing.assert_allclose(
        ours[..., 1], paper_retime(window, RATIOS, horizon)[..., 1], atol=1e-10
    )


def test_window_length_is_shortest_without_extrapolation():
    for horizon in (1, 4, 16, 17):
        for ratios in ([1.0], [0.5, 0.9], RATIOS, [1.35, 2.5], [3.0]):
            # brute force: the first H0 whose last sample time stays inside the signal
            absolute = next(
                n for n in range(1, 200) if all((horizon - 1) * r <= n - 1 + 1e-9 for r in ratios)
            )
            delta = next(n for n in range(1, 200) if all(horizon * r <= n + 1e-9 for r in ratios))
            assert window_length(horizon, ratios) == absolute
            assert window_length(horizon, ratios, delta=True) == delta


@pytest.mark.parametrize("delta", [False, True])
def test_retime_rejects_short_window(delta):
    needed = window_length(16, RATIOS, delta=delta)
    dims = [0] if delta else None
    retime(torch.randn(needed, 1), RATIOS, 16, delta_dims=dims)
    with pytest.raises(ValueError, match=f"has {needed - 1} steps .* at least {needed}"):
        retime(torch.randn(needed - 1, 1), RATIOS, 16, delta_dims=dims)


@pytest.mark.parametrize(
    ("ratios", "message"),
    [
        ([[1.0, 2.0]], "1-D"),
        ([], "1-D"),
        ([1.0, float("nan")], "finite"),
        ([1.0, float("inf")], "finite"),
        ([0.0, 1.0], "> 0"),
        ([-1.0, 1.0], "> 0"),
        ([1.0, 1.5, 1.0], "distinct"),
    ],
)
def test_retime_rejects_bad_ratios(ratios, message):
    with pytest.raises(ValueError, match=message):
        retime(torch.randn(40, 2), ratios, 8)


def test_retime_rejects_bad_horizon_and_window():
    with pytest.raises(ValueError, match="horizon"):
        retime(torch.randn(40, 2), [1.0], 0)
    window = torch.randn(2, 40, 3)
    window[1, 7, 2] = float("nan")
    with pytest.raises(ValueError, match=r"nan at index \(1, 7, 2\)"):
        retime(window, [1.0], 8)
    window[1, 7, 2] = float("inf")
    with pytest.raises(ValueError, match="inf at index"):
        retime(window, [1.0], 8)
    with pytest.raises(ValueError, match=r"\[\.\.\., H0, D\]"):
        retime(torch.randn(40), [1.0], 8)
    with pytest.raises(ValueError, match=r"\[\.\.\., H0, D\]"):
        retime(torch.arange(40).view(20, 2), [1.0], 8)
    with pytest.raises(ValueError, match="out of range"):
        retime(torch.randn(40, 2), [1.0], 8, delta_dims=[2])


def test_retime_batch_dims_dtypes_and_gradients():
    window64 = torch.randn(2, 3, 38, 4, dtype=torch.float64, requires_grad=True)
    out64 = retime(window64, RATIOS, 16)
    assert out64.shape == (2, 3, len(RATIOS), 16, 4) and out64.dtype == torch.float64
    for b in range(2):
        for t in range(3):
            np.testing.assert_allclose(
                out64[b, t].detach().numpy(),
                paper_retime(window64[b, t].detach().numpy(), RATIOS, 16),
                atol=1e-10,
            )
    out32 = retime(window64.detach().float(), RATIOS, 16)
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), out64.detach(), atol=1e-5, rtol=0)
    small = torch.randn(8, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda w: retime(w, [1.0, 1.4], 4, delta_dims=[1]), (small,))
    out64.sum().backward()
    assert window64.grad is not None and window64.grad.abs().sum() > 0


def test_operator_is_built_once_and_works_under_inference_mode():
    with torch.inference_mode():
        first = retiming_operator(23, [1.0, 1.5], 9, dtype=torch.float64)
    assert retiming_operator(23, (1.0, 1.5), 9, dtype=torch.float64) is first
    assert first.shape == (2, 9, 23)
    window = torch.randn(23, 2, dtype=torch.float64, requires_grad=True)
    retime(window, [1.0, 1.5], 9).sum().backward()  # the cached operator enters autograd
    assert window.grad is not None


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_retime_on_cuda_matches_cpu():
    window = torch.randn(4, 38, 3)
    out = retime(window.cuda(), RATIOS, 16, delta_dims=[0])
    assert out.device.type == "cuda"
    torch.testing.assert_close(out.cpu(), retime(window, RATIOS, 16, delta_dims=[0]))
