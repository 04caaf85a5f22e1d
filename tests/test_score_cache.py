"""ScoreCache: stored candidate errors reused until stale, against per-step scoring."""

import math

import pytest
import torch
from launch import run_script
from tensordict import TensorDict

from autospeed_rl.modules import ChunkPolicy, make_chunk_policy
from autospeed_rl.objectives import AutoSpeedLoss, ScoreCache

RATIOS, H, D, OBS, ROWS = [0.8, 1.0, 1.5, 2.0], 4, 2, 3, 20


def dataset(seed=0):
    gen = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(ROWS, OBS, generator=gen),
            ("autospeed", "candidates"): torch.randn(ROWS, len(RATIOS), H, D, generator=gen),
            "index": torch.arange(ROWS),
        },
        [ROWS],
    )


def losses(policy, every=None, **kwargs):
    cache = None if every is None else ScoreCache(ROWS, len(RATIOS), every=every)
    return AutoSpeedLoss(policy, ratios=RATIOS, horizon=H, score_cache=cache, **kwargs)


def naive_selection(errors):
    """argmin_m E_m / log(H r_m) per row, every candidate feasible (w = 0)."""
    picks = []
    for row in errors.tolist():
        costs = [e / math.log(H * r) for e, r in zip(row, RATIOS, strict=True)]
        picks.append(min(range(len(costs)), key=costs.__getitem__))
    return torch.tensor(picks)


def test_a_cache_that_is_always_stale_is_per_step_scoring():
    data = dataset()[torch.tensor([3, 7, 7, 12, 0])]
    for head in ("mlp", "flow"):
        torch.manual_seed(0)
        policy = make_chunk_policy(OBS, D, H, head=head, num_steps=2, hidden=16, trunk_cells=(16,))
        plain, cached = losses(policy), losses(policy, every=1)
        torch.manual_seed(1)
        expected = plain(data)
        torch.manual_seed(1)
        got = cached(data)
        for key in ("loss_policy", "candidate_errors", "selected_index"):
            torch.testing.assert_close(got[key], expected[key], rtol=0, atol=0)
        assert float(got["scored_fraction"]) == 1.0


def test_stored_errors_select_until_stale_then_rows_are_scored_again():
    torch.manual_seed(0)
    policy = ChunkPolicy(OBS, D, H)
    cached, plain = losses(policy, every=3), losses(policy)
    batch = dataset()[torch.arange(8)]
    first = cached(batch)  # step 1: every row scored
    torch.testing.assert_close(first["candidate_errors"], plain(batch)["candidate_errors"])
    with torch.no_grad():
        for parameter in policy.parameters():
            parameter.add_(0.3 * torch.randn_like(parameter))
    for _ in range(2):  # steps 2 and 3: 1 and 2 steps old, selected from the stored errors
        out = cached(batch)
        torch.testing.assert_close(out["candidate_errors"], first["candidate_errors"])
        assert float(out["scored_fraction"]) == 0.0
        assert torch.equal(out["selected_index"], naive_selection(first["candidate_errors"]))
    fresh = plain(batch)["candidate_errors"]
    assert not torch.allclose(fresh, first["candidate_errors"])  # the weights moved
    out = cached(batch)  # step 4: 3 steps old, scored again under the new weights
    torch.testing.assert_close(out["candidate_errors"], fresh)
    agreed = (naive_selection(first["candidate_errors"]) == naive_selection(fresh)).sum()
    assert float(out["stale_compared"]) == 8 and float(out["stale_agreed"]) == float(agreed)


def test_only_the_stale_rows_of_a_batch_are_scored():
    torch.manual_seed(0)
    policy = ChunkPolicy(OBS, D, H)
    cached, plain = losses(policy, every=5), losses(policy)
    rows = dataset()
    stored = cached(rows[torch.arange(4)])["candidate_errors"]  # rows 0..3 at step 1
    with torch.no_grad():
        for parameter in policy.parameters():
            parameter.mul_(1.5)
    out = cached(rows[torch.arange(2, 6)])  # rows 2, 3 stored; 4, 5 never scored
    assert float(out["scored_fraction"]) == 0.5
    torch.testing.assert_close(out["candidate_errors"][:2], stored[2:])
    torch.testing.assert_close(
        out["candidate_errors"][2:], plain(rows[torch.arange(4, 6)])["candidate_errors"]
    )
    assert float(out["stale_compared"]) == 0  # no row was scored twice


def test_the_average_stage_fills_the_cache():
    torch.manual_seed(0)
    policy = make_chunk_policy(OBS, D, H, head="flow", num_steps=2, hidden=16, trunk_cells=(16,))
    loss = losses(policy, every=10, stage="average")
    out = loss(dataset()[torch.arange(6)])
    assert loss.score_cache.scored(torch.arange(6)).all()
    assert not loss.score_cache.scored(torch.arange(6, ROWS)).any()
    torch.testing.assert_close(loss.score_cache.errors[:6], out["candidate_errors"])


def test_bad_cache_input_is_named():
    policy = ChunkPolicy(OBS, D, H)
    loss = losses(policy, every=2)
    with pytest.raises(KeyError, match="buffer row 'index'"):
        loss(dataset().exclude("index")[:3])
    outside = dataset()[:3]
    outside["index"] = torch.tensor([0, 5, ROWS])
    with pytest.raises(ValueError, match=r"must lie in \[0, 20\).*got 0\.\.20"):
        loss(outside)
    with pytest.raises(ValueError, match=r"batched along one dim \[B\].*got batch size \(\)"):
        loss(dataset()[0])
    with pytest.raises(ValueError, match="holds 3 candidates per row but the loss has 4"):
        AutoSpeedLoss(policy, ratios=RATIOS, horizon=H, score_cache=ScoreCache(ROWS, 3, every=2))
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="every must be an integer >= 1"):
            ScoreCache(ROWS, 4, every=bad)


@pytest.mark.slow
def test_train_py_trains_with_a_score_cache_and_logs_its_agreement(tmp_path):
    from pathlib import Path

    from test_storage import demonstrations

    from autospeed_rl.data.storage import write_demonstrations

    root = Path(__file__).resolve().parents[1]
    rows, meta = demonstrations(lengths=(30, 40))
    data = write_demonstrations(rows, meta, tmp_path / "data")
    command = [
        root / "recipes" / "train.py",
        "--config", root / "recipes" / "configs" / "metaworld_quick.yaml",
        f"out_dir={tmp_path / 'out'}", f"data.dir={data}", "data.source=imported",
        "env.name=none", "method=autospeed", "model.head=flow", "train.steps=10",
        "train.batch_size=16", "train.log_every=1", "autospeed.rescore_every=3",
        "progress=false",
    ]  # fmt: skip
    result = run_script(*command)
    assert result.returncode == 0, result.stderr[-2000:]
    logs = tmp_path / "out" / "autospeed" / "logs"
    compared = [float(line.split(",")[1]) for f in logs.rglob("stale_compared.csv")
                for line in f.read_text().split()]  # fmt: skip
    scored = [float(line.split(",")[1]) for f in logs.rglob("scored_fraction.csv")
              for line in f.read_text().split()]  # fmt: skip
    assert len(compared) == len(scored) == 10
    assert scored[0] == 1.0 and min(scored) < 1.0  # the first batch is all new, later ones not
    assert compared[-1] > 0  # rows were scored again, their old selections compared
