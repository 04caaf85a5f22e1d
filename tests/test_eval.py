"""The evaluation harness: intervals against scipy, episodes against a closed form."""

import math

import numpy as np
import pytest
import scipy.stats
import torch
from torchrl.envs import TransformedEnv

from autospeed_rl.envs import PointMassEnv
from autospeed_rl.eval import (
    EpisodeResult,
    bootstrap_interval,
    compare,
    evaluate,
    summarize,
    wilson_interval,
)
from autospeed_rl.transforms import NonlinearTemporalAggregation

H, D, SPEED, TOLERANCE = 8, 2, 0.02, 0.05


@pytest.mark.parametrize(("k", "n"), [(0, 10), (3, 10), (8, 10), (10, 10), (57, 100), (1, 3)])
@pytest.mark.parametrize("level", [0.9, 0.95])
def test_wilson_interval_matches_scipy(k, n, level):
    ci = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=level, method="wilson")
    ours = wilson_interval(k, n, level=level)
    assert ours == pytest.approx((ci.low, ci.high), abs=1e-9)
    with pytest.raises(ValueError):
        wilson_interval(4, 3)


def test_bootstrap_interval_of_a_mean_is_about_the_normal_one():
    values = np.random.default_rng(0).normal(100.0, 10.0, size=400)
    low, high = bootstrap_interval(values, resamples=4000)
    se = values.std() / math.sqrt(len(values))
    assert low == pytest.approx(values.mean() - 1.96 * se, abs=0.25 * se)
    assert high == pytest.approx(values.mean() + 1.96 * se, abs=0.25 * se)
    assert bootstrap_interval([5.0, 5.0, 5.0]) == (5.0, 5.0)
    assert all(math.isnan(x) for x in bootstrap_interval([]))


def straight_line_policy(ratio):
    """Moves along the straight line to the target at SPEED per demonstration step."""

    def policy(td):
        position, target = td["observation"][:D], td["observation"][D:]
        offset = target - position
        distance = offset.norm()
        k = torch.arange(1, H + 1, dtype=torch.float32)
        along = torch.minimum(SPEED * ratio * k, distance)
        td["vla_action", "chunk"] = position + along[:, None] * offset / distance
        td["autospeed", "ratio"] = torch.tensor([float(ratio)])
        return td

    return policy


def make_env():
    base = PointMassEnv(D, tolerance=TOLERANCE, max_steps=300)
    return TransformedEnv(base, NonlinearTemporalAggregation(H))


def initial_distance(seed):
    env = make_env()
    env.set_seed(seed)
    obs = env.reset()["observation"]
    return (obs[D:] - obs[:D]).norm().item()


@pytest.mark.parametrize("ratio", [1.0, 2.0])
def test_episodes_match_the_closed_form(ratio):
    seeds = [0, 1, 2, 3]

    def far_half(rollout):  # a stage: 1 while the point is more than 0.1 from the target
        observation = rollout["observation"]
        return ((observation[:, D:] - observation[:, :D]).norm(dim=-1) > 0.1).long().tolist()

    results = evaluate(
        make_env(),
        straight_line_policy(ratio),
        seeds,
        max_steps=300,
        stage_fn=far_half,
        hand_fn=lambda td: td["observation"][..., :D],
        # read off each step's result: the distance left after it
        tracking_fn=lambda td: (td["observation"][..., D:] - td["observation"][..., :D]).norm(
            dim=-1
        ),
    )
    for result in results:
        # step n leaves the point at distance - SPEED r n from the target
        distance = initial_distance(result.seed)
        steps = math.floor((distance - TOLERANCE) / (SPEED * ratio)) + 1
        assert result.success and result.steps_to_success == steps == result.steps
        assert result.ratio_trace == pytest.approx([ratio] * steps, abs=1e-5)
        assert result.head_ratio_trace == [ratio] * steps  # what the policy wrote
        # the hand covers SPEED r per step; the last step stops within the tolerance
        assert result.speed_trace[:-1] == pytest.approx([SPEED * ratio] * (steps - 1), abs=1e-5)
        assert 0 < result.speed_trace[-1] <= SPEED * ratio + 1e-6
        expected = [int(distance - SPEED * ratio * n > 0.1) for n in range(steps)]
        assert result.stage_trace == expected
        left = [distance - SPEED * ratio * n for n in range(1, steps)]
        assert result.tracking_trace[:-1] == pytest.approx(left, abs=1e-5)
        assert 0 <= result.tracking_trace[-1] <= TOLERANCE
        # PointMassEnv's reward: minus the distance left after the step
        assert result.reward_trace[:-1] == pytest.approx([-x for x in left], abs=1e-5)
        assert -TOLERANCE <= result.reward_trace[-1] <= 0
    summary = summarize(results)
    assert summary["sr"] == 1.0 and summary["episodes"] == 4
    assert summary["len"] == pytest.approx(np.mean([r.steps_to_success for r in results]))
    assert summary["len_ci"][0] <= summary["len"] <= summary["len_ci"][1]


def test_compare_pairs_by_seed():
    seeds = [0, 1, 2, 3, 4]
    slow = evaluate(make_env(), straight_line_policy(1.0), seeds, max_steps=300)
    fast = evaluate(make_env(), straight_line_policy(2.0), seeds, max_steps=300)
    result = compare(slow, fast)
    assert result["both"] == 5 and result["only_method"] == result["only_baseline"] == 0
    ratio = np.mean([r.steps_to_success for r in fast]) / np.mean(
        [r.steps_to_success for r in slow]
    )
    assert result["len_ratio"] == pytest.approx(ratio)
    assert result["len_ratio_ci"][0] <= ratio <= result["len_ratio_ci"][1]
    assert 0.45 < ratio < 0.55  # twice the speed, about half the steps
    with pytest.raises(ValueError, match=r"unmatched: \[4\]"):
        compare(slow, fast[:4])


def test_summary_and_comparison_counts_without_successes():
    failures = [EpisodeResult(s, False, None, 300) for s in range(3)]
    wins = [EpisodeResult(0, True, 10, 10), EpisodeResult(1, False, None, 300)]
    wins.append(EpisodeResult(2, True, 20, 20))
    summary = summarize(failures)
    assert summary["sr"] == 0.0 and math.isnan(summary["len"])
    result = compare(failures, wins)
    assert (result["only_method"], result["neither"], result["both"]) == (2, 1, 0)
    assert result["sr_diff"] == pytest.approx(2 / 3)
    assert math.isnan(result["len_ratio"])


def test_episode_needs_a_success_entry_and_an_unbatched_env():
    env = make_env()
    with pytest.raises(KeyError, match="is_success"):
        evaluate(env, straight_line_policy(1.0), [0], max_steps=5, success_key="is_success")
    batched = TransformedEnv(PointMassEnv(D, batch_size=[2]), NonlinearTemporalAggregation(H))
    with pytest.raises(ValueError, match="unbatched"):
        evaluate(batched, straight_line_policy(1.0), [0], max_steps=5)
