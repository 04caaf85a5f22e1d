"""RatioHead, StateNormalizer and ChunkPolicy: shapes, normalisation, tasks, bad input."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from autospeed_rl.modules import ChunkPolicy, RatioHead, StateNormalizer, observation_stats


def test_ratio_head_writes_the_ratio_of_the_argmax_class():
    ratios = [0.8, 1.0, 1.6]
    head = RatioHead(5, ratios)
    td = head(TensorDict({"features": torch.randn(2, 7, 5)}, [2, 7]))
    logits = td["autospeed", "ratio_logits"]
    assert logits.shape == (2, 7, 3) and td["autospeed", "ratio"].shape == (2, 7, 1)
    for b in range(2):
        for t in range(7):
            best = max(range(3), key=lambda m: logits[b, t, m].item())
            assert td["autospeed", "ratio"][b, t, 0].item() == pytest.approx(ratios[best])


def test_observation_stats_match_numpy_and_guard_constant_dims():
    obs = torch.randn(500, 4) * torch.tensor([1.0, 3.0, 0.0, 0.5]) + 2.0
    loc, scale = observation_stats(obs)
    np.testing.assert_allclose(loc.numpy(), obs.numpy().mean(0), rtol=1e-5, atol=1e-5)
    expected = obs.numpy().astype(np.float64).std(0)
    expected[2] = 1.0  # a constant dim is not divided by zero
    np.testing.assert_allclose(scale.numpy(), expected, rtol=1e-5)


def test_policy_normalises_with_the_given_statistics():
    loc, scale = torch.tensor([1.0, -2.0, 0.5]), torch.tensor([2.0, 0.5, 4.0])
    policy = ChunkPolicy(3, 2, 4, obs_loc=loc, obs_scale=scale)
    plain = ChunkPolicy(3, 2, 4)
    plain.load_state_dict(
        {k: v for k, v in policy.state_dict().items() if "obs_" not in k}, strict=False
    )
    obs = torch.randn(6, 3)
    ours = policy(TensorDict({"observation": obs}, [6]))["vla_action", "chunk"]
    ref = plain(TensorDict({"observation": (obs - loc) / scale}, [6]))["vla_action", "chunk"]
    torch.testing.assert_close(ours, ref)


@pytest.mark.parametrize("encoding", ["learned", "onehot"])
def test_task_conditioning(encoding):
    policy = ChunkPolicy(5, 2, 4, task_count=3, task_encoding=encoding)
    assert policy.in_keys == ["observation", "task"]
    obs = torch.randn(1, 5).expand(3, 5)
    td = policy(TensorDict({"observation": obs, "task": torch.arange(3).view(3, 1)}, [3]))
    chunks = td["vla_action", "chunk"]
    assert chunks.shape == (3, 4, 2)
    assert not torch.allclose(chunks[0], chunks[1])  # the same state, another task
    with pytest.raises(KeyError, match="task"):
        policy(TensorDict({"observation": obs}, [3]))
    with pytest.raises(ValueError, match=r"\[0, 3\)"):
        policy(TensorDict({"observation": obs, "task": torch.tensor([0, 1, 3])}, [3]))


def test_policy_bad_observation():
    policy = ChunkPolicy(5, 2, 4)
    with pytest.raises(KeyError, match="observation"):
        policy(TensorDict({"state": torch.randn(2, 5)}, [2]))
    with pytest.raises(ValueError, match=r"\[\*B, 5\], got \(2, 4\)"):
        policy(TensorDict({"observation": torch.randn(2, 4)}, [2]))
    with pytest.raises(ValueError, match="obs_scale"):
        ChunkPolicy(3, 2, 4, obs_scale=torch.tensor([1.0, 0.0, 1.0]))


def test_normalizer_reads_only_the_chosen_dims():
    loc, scale = torch.randn(6), torch.rand(6) + 0.5
    dims = [4, 0, 1]  # in the order given
    normalizer = StateNormalizer(
        6, task_count=2, task_encoding="onehot", obs_loc=loc, obs_scale=scale, obs_dims=dims
    )
    assert normalizer.out_features == 3 + 2
    obs, task = torch.randn(5, 6), torch.tensor([0, 1, 1, 0, 1])
    out = normalizer(obs, task)
    for b in range(5):
        expected = [(obs[b, i] - loc[i]) / scale[i] for i in dims] + [
            float(task[b] == t) for t in range(2)
        ]
        torch.testing.assert_close(out[b], torch.stack([torch.as_tensor(e) for e in expected]))
    # the unread dims do not reach the policy; a read one does
    policy = ChunkPolicy(6, 2, 4, obs_dims=dims).eval()
    moved = obs.clone()
    moved[:, [2, 3, 5]] += 10.0
    chunk = policy(TensorDict({"observation": obs}, [5]))["vla_action", "chunk"]
    same = policy(TensorDict({"observation": moved}, [5]))["vla_action", "chunk"]
    torch.testing.assert_close(chunk, same)
    moved[:, 4] += 1.0
    assert not torch.allclose(
        chunk, policy(TensorDict({"observation": moved}, [5]))["vla_action", "chunk"]
    )


def test_normalizer_bad_obs_dims():
    with pytest.raises(ValueError, match=r"obs_dims must lie in \[0, 4\).*\[4\]"):
        StateNormalizer(4, obs_dims=[0, 4])
    with pytest.raises(ValueError, match="distinct"):
        StateNormalizer(4, obs_dims=[1, 1])
    with pytest.raises(ValueError, match="distinct"):
        StateNormalizer(4, obs_dims=[])


@pytest.mark.parametrize("rule", ["argmax", "expected", "quantile"])
@pytest.mark.parametrize("quantile", [0.1, 0.5, 0.9])
def test_ratio_rules_match_a_loop_over_the_distribution(rule, quantile):
    ratios = [1.4, 0.8, 2.0, 1.0]  # not sorted: the quantile walks them in increasing order
    head = RatioHead(5, ratios, rule=rule, quantile=quantile)
    with torch.no_grad():
        td = head(TensorDict({"features": torch.randn(64, 5)}, [64]))
    probabilities = td["autospeed", "ratio_logits"].double().softmax(-1).numpy()
    for p, ratio in zip(probabilities, td["autospeed", "ratio"][:, 0].tolist(), strict=True):
        if rule == "argmax":
            expected = ratios[int(np.argmax(p))]
        elif rule == "expected":
            expected = sum(pm * r for pm, r in zip(p, ratios, strict=True))
        else:
            total, expected = 0.0, None
            for r, pm in sorted(zip(ratios, p, strict=True)):
                total += pm
                if total >= quantile - 1e-6:
                    expected = r
                    break
        assert ratio == pytest.approx(expected, abs=1e-5)
    head.set_rule("argmax")
    expected = [ratios[i] for i in td["autospeed", "ratio_logits"].argmax(-1).tolist()]
    assert head(td)["autospeed", "ratio"][:, 0].tolist() == pytest.approx(expected)
    with pytest.raises(ValueError, match="rule must be one of"):
        head.set_rule("median")
    with pytest.raises(ValueError, match="quantile"):
        RatioHead(5, ratios, rule="quantile", quantile=0.0)
