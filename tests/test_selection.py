"""The functional core against brute-force loops."""

import math

import pytest
import torch

from autospeed_rl.errors import chunk_errors
from autospeed_rl.objectives import composite_cost, select_candidates

RATIOS = [0.8, 1.0, 1.5, 2.2]


def test_composite_cost_matches_formula():
    errors = torch.rand(3, 5, 4, dtype=torch.float64)
    cost = composite_cost(errors, RATIOS, horizon=16, w=0.3)
    for idx in torch.cartesian_prod(torch.arange(3), torch.arange(5), torch.arange(4)).tolist():
        b, t, m = idx
        expected = errors[b, t, m].item() / (0.3 + math.log(16 * RATIOS[m]))
        assert cost[b, t, m].item() == pytest.approx(expected, rel=1e-12)
    assert composite_cost(errors.float(), torch.tensor(RATIOS), 16, 0.3).dtype == torch.float32


def test_composite_cost_rejects_a_denominator_that_is_not_positive():
    with pytest.raises(ValueError, match="must be > 0"):
        composite_cost(torch.rand(2), [0.5, 1.0], horizon=1, w=0.0)  # log(0.5) < 0
    with pytest.raises(ValueError, match="must be > 0"):
        composite_cost(torch.rand(2), [1.0, 2.0], horizon=4, w=-math.log(4))  # exactly 0
    with pytest.raises(ValueError, match="4 candidates"):
        composite_cost(torch.rand(3), RATIOS, horizon=16, w=0.0)


def test_select_candidates_matches_brute_force():
    gen = torch.Generator().manual_seed(0)
    cost = torch.rand(200, 4, generator=gen)
    feasible = torch.rand(200, 4, generator=gen) > 0.6
    index = select_candidates(cost, feasible, ratios=RATIOS)
    assert index.dtype == torch.long
    nearest_one = min(range(4), key=lambda m: abs(RATIOS[m] - 1.0))
    rows_without = 0
    for row in range(200):
        options = [m for m in range(4) if feasible[row, m]]
        if not options:
            expected = nearest_one
            rows_without += 1
        else:
            expected = min(options, key=lambda m: cost[row, m].item())
        assert index[row].item() == expected
    assert rows_without > 0
    torch.testing.assert_close(select_candidates(cost), cost.argmin(-1))
    with pytest.raises(ValueError, match="closest to 1"):
        select_candidates(cost, torch.zeros(200, 4, dtype=torch.bool))


def naive_errors(prediction, candidates, pad, ratios, delta_dims, space):
    """E_m by loops over samples, candidates, steps and dims, on scalar tensors (so that
    autograd differentiates the loops). ``prediction`` is [B, H, D] or [B, M, H, D],
    ``ratios`` M values or [B, M]."""
    batch, num, horizon, dims = candidates.shape
    ratios = torch.as_tensor(ratios, dtype=torch.float64).expand(batch, num)
    rows = []
    for b in range(batch):
        row = []
        for m in range(num):
            predicted = prediction[b, m] if prediction.dim() == 4 else prediction[b]
            total, count = torch.zeros((), dtype=torch.float64), 0
            running = [0.0] * dims
            for i in range(horizon):
                for d in range(dims):
                    e = predicted[i, d] - candidates[b, m, i, d]
                    if d in delta_dims and space == "unit":
                        e = e / ratios[b, m]
                    if d in delta_dims and space == "path":
                        running[d] = running[d] + e
                        e = running[d]
                    if not pad[b, m, i]:
                        total = total + e * e
                if not pad[b, m, i]:
                    count += 1
            row.append(total / (max(count, 1) * dims))
        rows.append(torch.stack(row))
    return torch.stack(rows)


@pytest.mark.parametrize("space", ["action", "unit", "path"])
@pytest.mark.parametrize("per_candidate", [False, True])
@pytest.mark.parametrize("per_sample_ratios", [False, True])
def test_chunk_errors_and_their_gradients_match_naive_loop(space, per_candidate, per_sample_ratios):
    gen = torch.Generator().manual_seed(1)
    shape = (3, 4, 6, 3) if per_candidate else (3, 6, 3)
    prediction = torch.randn(*shape, generator=gen, dtype=torch.float64, requires_grad=True)
    candidates = torch.randn(3, 4, 6, 3, generator=gen, dtype=torch.float64)
    ratios = (
        torch.rand(3, 4, generator=gen, dtype=torch.float64) + 0.5 if per_sample_ratios else RATIOS
    )
    pad = torch.zeros(3, 4, 6, dtype=torch.bool)
    pad[0, 2, 4:] = True
    pad[1, 3, 1:] = True
    pad[2, 1, :] = True  # no valid step: E = 0 by convention
    errors = chunk_errors(
        prediction, candidates, pad, ratios=ratios, delta_dims=[0, 2], error_space=space
    )
    expected = naive_errors(prediction, candidates, pad, ratios, [0, 2], space)
    torch.testing.assert_close(errors, expected, rtol=1e-12, atol=1e-12)
    assert errors[2, 1] == 0
    weights = torch.randn(3, 4, generator=gen, dtype=torch.float64)
    (grad,) = torch.autograd.grad((errors * weights).sum(), prediction)
    (reference,) = torch.autograd.grad((expected * weights).sum(), prediction)
    torch.testing.assert_close(grad, reference, rtol=1e-10, atol=1e-12)
    # out of autograd (selection) the same values, and the inputs left as they were
    before = candidates.clone()
    with torch.no_grad():
        torch.testing.assert_close(
            chunk_errors(
                prediction, candidates, pad, ratios=ratios, delta_dims=[0, 2], error_space=space
            ),
            expected.detach(),
            rtol=1e-12,
            atol=1e-12,
        )
    assert torch.equal(candidates, before)


def test_chunk_errors_ignore_what_padded_steps_hold():
    prediction = torch.randn(2, 5, 2)
    candidates = torch.randn(2, 3, 5, 2)
    pad = torch.zeros(2, 3, 5, dtype=torch.bool)
    pad[:, :, 3:] = True
    loud = candidates.clone()
    loud[:, :, 3:] = 1e30  # its square overflows float32: masked all the same
    for space in ("action", "unit", "path"):
        kwargs = dict(ratios=[0.8, 1.0, 1.5], delta_dims=[1], error_space=space)
        torch.testing.assert_close(
            chunk_errors(prediction, loud, pad, **kwargs),
            chunk_errors(prediction, candidates, pad, **kwargs),
        )
        leaf = prediction.clone().requires_grad_()
        chunk_errors(leaf, loud, pad, **kwargs).sum().backward()
        assert torch.isfinite(leaf.grad).all()
