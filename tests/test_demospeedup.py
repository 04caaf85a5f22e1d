"""DemoSpeedup's pieces against closed forms and known stretches."""

import math

import pytest
import torch

from autospeed_rl.demospeedup import (
    CASUAL_FACTOR,
    PRECISE_FACTOR,
    kde_entropy,
    precise_stretches,
    step_entropy,
    step_samples,
    stretch_factors,
)


# bandwidths at which 4000 samples keep the estimator's finite-sample bias small
@pytest.mark.parametrize(
    ("dims", "sigma", "bandwidth"), [(1, 1.0, 0.2), (2, 0.5, 0.15), (3, 2.0, 1.0)]
)
def test_kde_entropy_of_a_gaussian_is_its_differential_entropy(dims, sigma, bandwidth):
    gen = torch.Generator().manual_seed(dims)
    samples = sigma * torch.randn(4000, dims, generator=gen, dtype=torch.float64)
    # E_p[-log (p * kernel)] for p = N(0, sigma^2 I): the smoothed density has variance s^2
    smoothed = sigma**2 + bandwidth**2
    expected = dims / 2 * (math.log(2 * math.pi * smoothed) + sigma**2 / smoothed)
    assert kde_entropy(samples, bandwidth).item() == pytest.approx(expected, abs=0.02 * dims)


def test_kde_entropy_per_distribution_scales_as_a_differential_entropy_and_bad_input():
    gen = torch.Generator().manual_seed(0)
    narrow, wide = 0.1 * torch.randn(300, 2, generator=gen), torch.randn(300, 2, generator=gen)
    both = kde_entropy(torch.stack([narrow, wide]), 0.05)
    assert both.shape == (2,)
    torch.testing.assert_close(both[0], kde_entropy(narrow, 0.05))
    torch.testing.assert_close(both[1], kde_entropy(wide, 0.05))
    # H(c X) = H(X) + D log c, the kernel scaled alike: exact for the estimator too
    torch.testing.assert_close(
        kde_entropy(3 * wide, 0.15), kde_entropy(wide, 0.05) + 2 * math.log(3)
    )
    for bad in (torch.randn(1, 2), torch.randn(5)):
        with pytest.raises(ValueError, match=r"\[\*B, N >= 2, D\]"):
            kde_entropy(bad, 0.1)
    with pytest.raises(ValueError, match="bandwidth must be finite and > 0"):
        kde_entropy(narrow, 0.0)


def test_precise_stretches_are_found_in_a_signal_with_known_stretches():
    gen = torch.Generator().manual_seed(0)
    length, known = 300, torch.zeros(300, dtype=torch.bool)
    known[100:160] = known[230:260] = True  # low entropy: precise
    for seed in range(5):
        noise = 0.2 * torch.randn(length, generator=gen.manual_seed(seed))
        entropy = torch.where(known, 0.0, 3.0) + noise
        found = precise_stretches(entropy, min_cluster_size=5)
        assert (found == known).float().mean() >= 0.97, seed
    # the factors of each step: 2 on the precise stretches, 4 elsewhere
    factors = stretch_factors(known)
    assert factors[100:160].eq(PRECISE_FACTOR).all() and factors[:100].eq(CASUAL_FACTOR).all()
    assert (PRECISE_FACTOR, CASUAL_FACTOR) == (2, 4)
    with pytest.raises(ValueError, match=r"\[T >= 2\] and finite"):
        precise_stretches(torch.tensor([1.0, float("nan"), 2.0]))


class SourceChunks(torch.nn.Module):
    """A sampling 'policy' whose chunk step o at observation s holds 100 s + o plus noise,
    counting the observations it encodes."""

    in_keys = ["observation"]

    def __init__(self):
        super().__init__()
        self.encoded = 0

    def features(self, tensordict):
        self.encoded += tensordict.shape[0]
        return tensordict["observation"][..., :1]

    def head(self, features):
        offsets = torch.arange(4.0)
        chunk = 100 * features[..., None] + offsets[None, :, None]
        return chunk.expand(*features.shape[:-1], 4, 2) + 0.01 * torch.randn(
            *features.shape[:-1], 4, 2
        )


def test_step_samples_pool_every_chunk_covering_a_step_within_its_episode():
    from tensordict import TensorDict

    from autospeed_rl.data.storage import episode_ends

    lengths = (6, 3)
    steps = sum(lengths)
    rows = TensorDict(
        {"observation": torch.arange(steps, dtype=torch.float32)[:, None].expand(steps, 3),
         ("next", "done"): episode_ends(lengths)},
        [steps],
    )  # fmt: skip
    policy = SourceChunks()
    actions, valid = step_samples(policy, rows, samples=5, horizon=4, batch_size=4)
    assert actions.shape == (steps, 4, 5, 2) and valid.shape == (steps, 4)
    assert policy.encoded == steps  # each step's observation encoded once, sampled 5 times
    starts = [0, 0, 0, 0, 0, 0, 6, 6, 6]
    for t in range(steps):
        for o in range(4):
            assert bool(valid[t, o]) == (t - o >= starts[t])
            if valid[t, o]:  # the chunk of step t - o, at offset o
                expected = 100 * (t - o) + o
                torch.testing.assert_close(
                    actions[t, o], torch.full((5, 2), float(expected)), atol=0.05, rtol=0
                )
    entropy = step_entropy(actions, valid, 0.5, batch_size=2)
    assert entropy.shape == (steps,) and torch.isfinite(entropy).all()
    # each step's entropy: a leave-one-out loop over its pooled valid samples
    h = 0.5
    for t in range(steps):
        points = [actions[t, o, n].double() for o in range(4) if valid[t, o] for n in range(5)]
        log_densities = []
        for j, x in enumerate(points):
            kernels = [
                math.exp(-float((x - y).square().sum()) / (2 * h * h)) / (2 * math.pi * h * h)
                for i, y in enumerate(points)
                if i != j
            ]
            log_densities.append(math.log(sum(kernels) / len(kernels)))
        assert entropy[t].item() == pytest.approx(-sum(log_densities) / len(points), rel=1e-4)
