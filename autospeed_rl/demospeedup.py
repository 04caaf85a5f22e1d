r"""DemoSpeedup (Guo et al., 2025): demonstrations sped up where a proxy's action entropy is high.

An independent implementation of the peer method that AutoSpeed is compared with. A proxy
policy that can be sampled is trained on the demonstrations; the entropy of its action
distribution at each demonstration step tells precise stretches (low entropy: the
demonstrator was consistent) from casual ones (high entropy); the demonstrations are then
downsampled, casual stretches by a larger integer factor than precise ones, and a policy
is retrained on them (:func:`~autospeed_rl.data.downsample.downsample`).

This module holds the sampling of the proxy, the estimator and the segmentation;
``recipes/demospeedup.py`` runs the whole method.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

__all__ = [
    "CASUAL_FACTOR",
    "PRECISE_FACTOR",
    "kde_entropy",
    "precise_stretches",
    "step_entropy",
    "step_samples",
    "stretch_factors",
]

#: DemoSpeedup's downsampling factors: casual stretches by 4, precise ones by 2.
CASUAL_FACTOR, PRECISE_FACTOR = 4, 2


def kde_entropy(samples: torch.Tensor, bandwidth: float) -> torch.Tensor:
    r"""The differential entropy of the distribution of ``samples``, by a Gaussian KDE.

    With the ``N`` samples :math:`x_i \in \mathbb{R}^D` of one distribution and an isotropic
    Gaussian kernel of standard deviation ``h``, the leave-one-out density at each sample
    and the resubstitution estimate of the entropy (nats) are

    .. math::

        \hat p_{-j}(x_j) = \frac{1}{N - 1} \sum_{i \ne j} \mathcal{N}(x_j; x_i, h^2 I),
        \qquad \hat H = -\frac{1}{N} \sum_j \log \hat p_{-j}(x_j).

    Leaving the sample out of its own density avoids the self-term's bias (it would add
    :math:`\mathcal{N}(0; 0, h^2 I) / N`, large for a small ``h``); what remains estimates
    :math:`E_p[-\log (p * K_h)]`, the distribution's cross-entropy against its
    kernel-smoothed density: :math:`D/2\,[\log(2 \pi s^2) + \sigma^2 / s^2]` with
    :math:`s^2 = \sigma^2 + h^2` for a Gaussian of variance :math:`\sigma^2 I`, which tends
    to its entropy :math:`D/2 \log(2 \pi e \sigma^2)` as ``h`` shrinks (and ``N`` grows to
    keep the estimate's variance down). Samples should be in a normalised space (each dim
    scaled to unit spread), so that one ``h`` suits every dim.

    Args:
        samples: ``[*B, N, D]``, ``N >= 2``: one distribution per leading index.
        bandwidth: ``h > 0``.

    Returns:
        ``[*B]`` entropies in nats.

    Examples:
        >>> x = torch.randn(4000, 2, generator=torch.Generator().manual_seed(0))
        >>> smoothed = 1 + 0.3**2  # D = 2, sigma = 1, h = 0.3
        >>> expected = math.log(2 * math.pi * smoothed) + 1 / smoothed
        >>> abs(kde_entropy(x, 0.3).item() - expected) < 0.03
        True
    """
    if samples.dim() < 2 or samples.shape[-2] < 2 or not samples.is_floating_point():
        raise ValueError(
            f"samples must be a float tensor shaped [*B, N >= 2, D], got {tuple(samples.shape)}."
        )
    if not (math.isfinite(bandwidth) and bandwidth > 0):
        raise ValueError(f"bandwidth must be finite and > 0, got {bandwidth}.")
    if not torch.isfinite(samples).all():
        raise ValueError("samples must be finite.")
    count, dims = samples.shape[-2:]
    squared = torch.cdist(samples, samples).square()
    log_kernel = -squared / (2 * bandwidth**2) - dims / 2 * math.log(2 * math.pi * bandwidth**2)
    log_kernel = log_kernel.masked_fill(torch.eye(count, dtype=torch.bool), -math.inf)
    log_density = torch.logsumexp(log_kernel, dim=-1) - math.log(count - 1)
    return -log_density.mean(dim=-1)


def precise_stretches(
    entropy: torch.Tensor, *, min_cluster_size: int = 5, threshold: float = 0.0
) -> torch.Tensor:
    r"""Which steps of one demonstration are precise, by density clustering of its entropy.

    The steps' (time, entropy), each z-scored over the demonstration, are clustered by
    HDBSCAN (scikit-learn's, ``min_cluster_size``, other parameters at their defaults); a
    cluster is precise when its mean z-scored entropy is below ``threshold`` (the
    demonstrator was more consistent there than on average); the other clusters and the
    points HDBSCAN leaves as noise are casual.

    Where this reading departs from DemoSpeedup's public code (``hdbscan_with_custom_merge``
    in its ALOHA scripts): there a cluster is precise when *any* of its points has a
    z-scored entropy below 0 (``np.mean(points < 0)`` is truthy for a single one), which
    the paper's "segment according to the entropy" does not say; here the cluster's mean
    decides. Their first 50 frames are forced casual; here no frame is.

    Args:
        entropy: ``[T]``, one demonstration's per-step entropy.

    Keyword Args:
        min_cluster_size: HDBSCAN's smallest cluster. Defaults to 5 (DemoSpeedup's).
        threshold: the mean z-scored entropy below which a cluster is precise.

    Returns:
        ``[T]`` bool, True on precise steps.
    """
    from sklearn.cluster import HDBSCAN

    if entropy.dim() != 1 or entropy.numel() < 2 or not torch.isfinite(entropy).all():
        raise ValueError(f"entropy must be [T >= 2] and finite, got {tuple(entropy.shape)}.")
    if int(min_cluster_size) != min_cluster_size or min_cluster_size < 2:
        raise ValueError(f"min_cluster_size must be an integer >= 2, got {min_cluster_size}.")
    values = entropy.double()
    time = torch.arange(len(values), dtype=torch.float64)
    features = torch.stack([_zscore(time), _zscore(values)], dim=-1)
    labels = torch.as_tensor(HDBSCAN(min_cluster_size=int(min_cluster_size)).fit_predict(
        features.numpy()
    ))  # fmt: skip
    precise = torch.zeros(len(values), dtype=torch.bool)
    for label in labels.unique():
        members = labels == label
        if label >= 0 and features[members, 1].mean() < threshold:
            precise |= members
    return precise


def stretch_factors(
    precise: torch.Tensor,
    *,
    casual_factor: int = CASUAL_FACTOR,
    precise_factor: int = PRECISE_FACTOR,
) -> torch.Tensor:
    """``[T]`` long: each step's downsampling factor, ``precise_factor`` on precise steps and
    ``casual_factor`` elsewhere (for :func:`~autospeed_rl.data.downsample.segment_frames`)."""
    if precise.dtype != torch.bool or precise.dim() != 1:
        raise ValueError(f"precise must be a [T] bool mask, got {precise.dtype} {precise.shape}.")
    return torch.where(precise, int(precise_factor), int(casual_factor))


def _zscore(values: torch.Tensor) -> torch.Tensor:
    spread = values.std()
    return (values - values.mean()) / (spread if spread > 0 else 1.0)


@torch.no_grad()
def step_samples(
    policy: TensorDictModuleBase,
    rows: TensorDict,
    *,
    samples: int,
    horizon: int,
    batch_size: int = 4096,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The proxy's samples of the action at every demonstration step, from every chunk
    that covers it.

    The policy samples ``samples`` chunks ``[H, D]`` at each step ``j``'s observation (its
    ``in_keys`` read from ``rows``); step ``t`` collects the action at offset ``t - j`` of
    the chunks of steps ``j = t - H + 1 .. t`` of its episode, as DemoSpeedup pools
    ACT's ``all_time_actions``: up to ``H samples`` actions. The observations (camera
    frames included) are encoded once a step, and the head samples from those features
    ``samples`` times.

    Args:
        policy: a :class:`~autospeed_rl.modules.ChunkPolicy` with a sampling head:
            ``features(tensordict)`` ``[*B, F]`` and ``head(features)`` ``[*B, H, D]``.
        rows: the flat demonstrations ``[T]`` (``("next", "done")`` ends each episode).

    Returns:
        ``(actions [T, H, samples, D], valid [T, H])``: ``actions[t, o]`` from the chunks of
        step ``t - o``, valid where that step is in ``t``'s episode.
    """
    if samples < 2:
        raise ValueError(f"samples must be >= 2, got {samples}.")
    inputs = rows.select(*[k for k in policy.in_keys if k in rows.keys(True)])
    chunks = []
    for start in range(0, len(rows), batch_size):
        features = policy.features(inputs[start : start + batch_size])  # [B, F]
        count = features.shape[0]
        repeated = features.unsqueeze(1).expand(count, samples, -1).reshape(count * samples, -1)
        chunk = policy.head(repeated)
        if chunk.shape[-2] != horizon:
            raise ValueError(f"the proxy writes chunks of {chunk.shape[-2]} steps, not {horizon}.")
        chunks.append(chunk.reshape(count, samples, horizon, -1))
    chunks = torch.cat(chunks)  # [T, N, H, D]
    done = rows["next", "done"].reshape(-1)
    episode = torch.cat([torch.zeros(1, dtype=torch.long), done[:-1].long().cumsum(0)])
    steps = torch.arange(len(rows))
    actions = chunks.new_zeros(len(rows), horizon, samples, chunks.shape[-1])
    valid = torch.zeros(len(rows), horizon, dtype=torch.bool)
    for offset in range(horizon):
        source = steps - offset
        ok = (source >= 0) & (episode[source.clamp(min=0)] == episode)
        actions[ok, offset] = chunks[source[ok], :, offset]
        valid[:, offset] = ok
    return actions, valid


def step_entropy(
    actions: torch.Tensor, valid: torch.Tensor, bandwidth: float, *, batch_size: int = 512
) -> torch.Tensor:
    """``[T]``: the :func:`kde_entropy` of each step's valid samples (:func:`step_samples`,
    already normalised), up to ``batch_size`` steps with as many valid offsets at a time (a
    batch holds ``batch_size (H N)^2`` kernel values)."""
    steps, horizon, samples, dims = actions.shape
    if valid.shape != (steps, horizon) or not valid[:, 0].all():
        raise ValueError("valid must be [T, H] with every step's own chunk (offset 0) valid.")
    entropy = actions.new_empty(steps)
    count = valid.sum(-1)
    for offsets in count.unique().tolist():
        same = (count == offsets).nonzero().squeeze(-1)
        for rows in same.split(batch_size):
            # the valid offsets of a step are 0 .. offsets - 1 (its episode's earlier steps)
            pooled = actions[rows, :offsets].reshape(len(rows), offsets * samples, dims)
            entropy[rows] = kde_entropy(pooled, bandwidth)
    return entropy
