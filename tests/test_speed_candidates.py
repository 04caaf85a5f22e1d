"""SpeedCandidates against brute-force references, and on a real on-disk replay buffer."""

import numpy as np
import pytest
import torch
from reference import paper_retime, paper_retime_delta
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs.transforms import ActionChunkTransform, Compose

from autospeed_rl.transforms import SpeedCandidates

RATIOS = [0.8, 1.0, 1.4, 2.0]
HORIZON = 5


def reference(window: np.ndarray, valid: int, delta_dims, low=None, high=None, step=None):
    """Candidates, pad mask and feasibility of one [H0, D] window with `valid` valid steps."""
    length, dims = window.shape
    filled = window.copy()
    for d in range(dims):
        filled[valid:, d] = 0.0 if d in delta_dims else window[valid - 1, d]
    cand = paper_retime(filled, RATIOS, HORIZON)
    if delta_dims:
        cand[..., delta_dims] = paper_retime_delta(filled[:, delta_dims], RATIOS, HORIZON)
    pad = np.zeros((len(RATIOS), HORIZON), dtype=bool)
    feasible = np.ones(len(RATIOS), dtype=bool)
    for m, r in enumerate(RATIOS):
        for i in range(HORIZON):
            absolute_ok = i * r <= valid - 1 + 1e-9
            delta_ok = (i + 1) * r <= valid + 1e-9
            if (len(delta_dims) < dims and not absolute_ok) or (delta_dims and not delta_ok):
                pad[m, i] = True
                continue
            for d in range(dims):
                value = cand[m, i, d]
                if low is not None and value < low[d] - 1e-6:
                    feasible[m] = False
                if high is not None and value > high[d] + 1e-6:
                    feasible[m] = False
                if step is not None:
                    change = value if d in delta_dims else (value - cand[m, i - 1, d] if i else 0)
                    if abs(change) > step + 1e-6:
                        feasible[m] = False
    feasible[1] = True  # r = 1.0
    return cand, pad, feasible


def trajectory(steps: int, dims: int, seed: int) -> torch.Tensor:
    t = torch.linspace(0, 1, steps, dtype=torch.float64)[:, None]
    freq = torch.arange(1, dims + 1, dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    return torch.sin(3 * t * freq) + 0.05 * torch.randn(
        steps, dims, generator=gen, dtype=torch.float64
    )


@pytest.mark.parametrize("out_of_bounds", ["infeasible", "allow"])
@pytest.mark.parametrize("delta_dims", [[], [0, 2], [0, 1, 2]])
def test_candidates_pad_and_feasibility_match_reference(delta_dims, out_of_bounds):
    low, high, step = [-0.9, -2.0, -0.95], [0.9, 2.0, 0.95], 0.4
    transform = SpeedCandidates(
        RATIOS,
        HORIZON,
        delta_dims=delta_dims,
        action_low=low,
        action_high=high,
        max_step_change=step,
        out_of_bounds=out_of_bounds,
    )
    chunker = ActionChunkTransform(transform.window_length)
    actions = trajectory(30, 3, seed=len(delta_dims)).view(1, 30, 3)
    td = Compose(chunker, transform)(TensorDict({"action": actions}, batch_size=[1, 30]))
    windows = td["vla_action", "chunk"][0].numpy()
    valid = (~td["action_is_pad"][0]).sum(-1).numpy()
    assert (valid < transform.window_length).any()  # the episode end is exercised
    infeasible = 0
    for t in range(30):
        bounds = (low, high) if out_of_bounds == "infeasible" else (None, None)  # allow
        cand, pad, feasible = reference(windows[t], valid[t], delta_dims, *bounds, step)
        np.testing.assert_allclose(td["autospeed", "candidates"][0, t].numpy(), cand, atol=1e-9)
        np.testing.assert_array_equal(td["autospeed", "candidates_is_pad"][0, t].numpy(), pad)
        np.testing.assert_array_equal(td["autospeed", "feasible"][0, t].numpy(), feasible)
        infeasible += (~feasible).sum()
    assert infeasible > 0  # the bounds (allowed: the step limit) bite somewhere


def test_allowed_candidates_outside_the_bounds_are_kept_as_retimed():
    """A demonstration played 3x faster than the bound allows: refused, or kept as it is."""
    window = torch.full((1, 16, 1), 0.5, dtype=torch.float64)  # 0.5 a step, bound 1.0
    td = TensorDict({("vla_action", "chunk"): window}, [1])
    bounds = {"delta_dims": [0], "action_low": -1.0, "action_high": 1.0}
    out = {
        mode: SpeedCandidates([1.0, 3.0], 4, out_of_bounds=mode, **bounds)(td.clone())
        for mode in ("infeasible", "allow")
    }
    assert out["infeasible"]["autospeed", "feasible"].tolist() == [[True, False]]
    assert out["allow"]["autospeed", "feasible"].tolist() == [[True, True]]
    for mode in out:  # 3 x 0.5 a step
        torch.testing.assert_close(
            out[mode]["autospeed", "candidates"][0, 1, :, 0], torch.full((4,), 1.5).double()
        )
    with pytest.raises(ValueError, match="out_of_bounds must be one of"):
        SpeedCandidates([1.0], 4, out_of_bounds="clip")


def test_padded_window_content_does_not_leak():
    transform = SpeedCandidates(RATIOS, HORIZON, delta_dims=[1])
    window = trajectory(transform.window_length, 2, seed=3).unsqueeze(0).repeat(2, 1, 1)
    pad = torch.zeros(2, transform.window_length, dtype=torch.bool)
    pad[:, 6:] = True
    window[1, 6:] = 1e6  # what padding holds must not matter
    td = transform(TensorDict({("vla_action", "chunk"): window, "action_is_pad": pad}, [2]))
    for key in ("candidates", "candidates_is_pad", "feasible"):
        torch.testing.assert_close(td["autospeed", key][0], td["autospeed", key][1])


def test_ratio_closest_to_one_is_always_feasible():
    transform = SpeedCandidates([0.7, 1.2, 1.9], 4, action_low=10.0, action_high=11.0)
    td = transform(TensorDict({("vla_action", "chunk"): torch.zeros(3, 8, 2)}, [3]))
    assert td["autospeed", "feasible"].tolist() == [[False, True, False]] * 3


def test_absent_pad_key_means_all_valid():
    transform = SpeedCandidates(RATIOS, HORIZON)
    window = trajectory(transform.window_length, 2, seed=4).float()
    td = transform(TensorDict({("vla_action", "chunk"): window}, []))
    assert not td["autospeed", "candidates_is_pad"].any()
    assert td["autospeed", "candidates"].dtype == torch.float32
    assert td["autospeed", "candidates"].shape == (4, HORIZON, 2)


def test_bad_inputs_name_the_key():
    transform = SpeedCandidates(RATIOS, HORIZON)
    length = transform.window_length
    with pytest.raises(KeyError, match="vla_action"):
        transform(TensorDict({"action": torch.zeros(3, 2)}, [3]))
    with pytest.raises(ValueError, match="action_is_pad.*shaped"):
        transform(
            TensorDict(
                {("vla_action", "chunk"): torch.zeros(length, 2), "action_is_pad": torch.zeros(3)},
                [],
            )
        )
    with pytest.raises(ValueError, match="suffix"):
        pad = torch.zeros(length, dtype=torch.bool)
        pad[2] = True
        transform(
            TensorDict({("vla_action", "chunk"): torch.zeros(length, 2), "action_is_pad": pad}, [])
        )
    with pytest.raises(ValueError, match="at least"):
        transform(TensorDict({("vla_action", "chunk"): torch.zeros(length - 1, 2)}, []))
    window = torch.zeros(length, 2)
    window[3, 1] = float("nan")
    with pytest.raises(ValueError, match="vla_action.*nan at index \\(3, 1\\)"):
        transform(TensorDict({("vla_action", "chunk"): window}, []))
    with pytest.raises(ValueError, match="distinct"):
        SpeedCandidates([1.0, 1.0], 4)
    with pytest.raises(ValueError, match="max_step_change"):
        SpeedCandidates([1.0], 4, max_step_change=0.0)


def test_replay_buffer_round_trip_on_disk(tmp_path):
    """extend stores raw per-step actions on a memmap, sample yields the candidates."""
    transform = SpeedCandidates(RATIOS, HORIZON, delta_dims=[0])
    steps = 12
    actions = torch.stack([trajectory(steps, 2, seed=s).float() for s in range(6)])
    rb = TensorDictReplayBuffer(
        storage=LazyMemmapStorage(6, scratch_dir=tmp_path),
        sampler=SamplerWithoutReplacement(),
        transform=Compose(ActionChunkTransform(transform.window_length), transform),
        batch_size=6,
    )
    rb.extend(TensorDict({"action": actions, "observation": torch.randn(6, steps, 3)}, [6]))
    assert any(tmp_path.rglob("*.memmap"))
    assert not {"autospeed", "vla_action"} & set(rb.storage._storage.keys())  # stored raw
    sample = rb.sample()
    assert sample["autospeed", "candidates"].shape == (6, steps, len(RATIOS), HORIZON, 2)
    for row, index in enumerate(sample["index"].tolist()):
        windows = ActionChunkTransform(transform.window_length)(
            TensorDict({"action": actions[index : index + 1].double()}, [1, steps])
        )
        for t in range(steps):
            valid = int((~windows["action_is_pad"][0, t]).sum())
            cand, pad, _ = reference(windows["vla_action", "chunk"][0, t].numpy(), valid, [0])
            np.testing.assert_allclose(
                sample["autospeed", "candidates"][row, t].numpy(), cand, atol=1e-5
            )
            np.testing.assert_array_equal(sample["autospeed", "candidates_is_pad"][row, t], pad)


def test_slice_sampled_steps_after_reshape(tmp_path):
    """The per-step layout: rows with an episode id, slices reshaped to [num_slices, T]."""
    transform = SpeedCandidates(RATIOS, HORIZON)
    episodes = torch.arange(60) // 20
    rb = TensorDictReplayBuffer(
        storage=LazyMemmapStorage(60, scratch_dir=tmp_path),
        sampler=SliceSampler(slice_len=10, traj_key="episode"),
        batch_size=30,
    )
    rb.extend(TensorDict({"action": torch.randn(60, 2), "episode": episodes}, [60]))
    batch = rb.sample().reshape(3, 10)
    batch = Compose(ActionChunkTransform(transform.window_length), transform)(batch)
    assert batch["autospeed", "candidates"].shape == (3, 10, len(RATIOS), HORIZON, 2)
    assert (batch["episode"] == batch["episode"][:, :1]).all()  # slices stay inside an episode


def test_env_hooks_are_no_ops_and_ratios_follow_the_module():
    transform = SpeedCandidates(RATIOS, HORIZON)
    td = TensorDict({"action": torch.zeros(2)}, [])
    assert transform._inv_call(td) is td
    assert transform._call(td) is td
    assert "ratios" in dict(transform.named_buffers())
    torch.testing.assert_close(transform.ratios, torch.tensor(RATIOS))
    assert transform.window_length == 9


def test_from_spec_reads_the_declared_kinds_and_bounds():
    from autospeed_rl.spec import SpeedSpec
    from autospeed_rl.transforms import NonlinearTemporalAggregation

    meta = {
        "action_kinds": ["delta", "absolute"],
        "delta_dims": [0],
        "action_dim": 2,
        "action_low": [-1.0, -0.1],
        "action_high": [1.0, 0.1],
    }
    spec = SpeedSpec.from_meta(meta, ratios=[1.0, 2.0], horizon=4)
    transform = SpeedCandidates.from_spec(spec)
    assert transform.delta_dims == [0] and transform.ratios.tolist() == [1.0, 2.0]
    assert transform.horizon == 4
    nta = NonlinearTemporalAggregation.from_spec(spec)
    assert nta.delta_dims == [0] and nta.horizon == 4
    # 0.6 per step is within the delta bound at r = 1 and twice that (1.2) past it at r = 2;
    # the absolute dim's 5.0 lies far outside its recorded range but is not bounded
    length = transform.window_length
    chunk = torch.tensor([[0.6, 5.0]]).expand(length, 2)[None]
    td = TensorDict(
        {("vla_action", "chunk"): chunk, "action_is_pad": torch.zeros(1, length, dtype=torch.bool)},
        [1],
    )
    assert transform(td)["autospeed", "feasible"].tolist() == [[True, False]]
    bad = {**meta, "action_kinds": ["delta", "velocity"]}
    with pytest.raises(ValueError, match="action kinds must be among"):
        SpeedSpec.from_meta(bad, ratios=[1.0], horizon=4)
