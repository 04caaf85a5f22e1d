"""The candidate oracle and ``autospeed.scorer=oracle``: selection from errors that are not the
policy's own."""

import json
from pathlib import Path

import pytest
import torch
from launch import run_script
from tensordict import TensorDict
from test_score_cache import OBS, RATIOS, ROWS, D, H, dataset, naive_selection  # noqa: I001

from autospeed_rl.config import make_config
from autospeed_rl.makers import make_loss, make_training_buffer, oracle_errors
from autospeed_rl.modules import ChunkPolicy, observation_stats
from autospeed_rl.objectives import (
    CandidateOracle,
    ScoreCache,
    episode_moving_average,
    fit_oracle,
    oracle_candidate_errors,
)
from autospeed_rl.spec import SpeedSpec

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "recipes" / "configs" / "metaworld_quick.yaml"


def test_a_cache_that_never_goes_stale_keeps_what_was_stored():
    cache = ScoreCache(5, 2, every=None)
    rows = torch.tensor([0, 4])
    assert cache.stale(rows).tolist() == [True, True]  # never scored
    cache.store(rows, torch.tensor([[1.0, 2.0], [3.0, 4.0]]))
    for _ in range(1000):
        cache.tick()
    assert cache.stale(torch.tensor([0, 1, 4])).tolist() == [False, True, False]
    with pytest.raises(ValueError, match="every must be an integer >= 1 or None, got 0"):
        ScoreCache(5, 2, every=0)


def test_the_oracles_errors_select_whatever_the_policy_predicts():
    """With stored errors that never go stale, the selection is the composite cost's argmin
    over them (a naive loop), not over the policy's errors; the policy trains on it."""
    ratios = "autospeed.ratios=[" + ",".join(map(str, RATIOS)) + "]"
    cfg = make_config(QUICK, ["autospeed.scorer=oracle", ratios])
    spec = SpeedSpec(ratios=RATIOS, horizon=H, action_dim=D)
    stored = torch.rand(ROWS, len(RATIOS), generator=torch.Generator().manual_seed(3)) + 0.1
    torch.manual_seed(0)
    policy = ChunkPolicy(OBS, D, H)
    loss = make_loss(cfg, policy, None, spec, num_rows=ROWS, oracle_errors=stored)
    data = dataset()
    out = loss(data)
    torch.testing.assert_close(out["candidate_errors"], stored, rtol=0, atol=0)
    assert out["selected_index"].tolist() == naive_selection(stored).tolist()
    own = make_loss(make_config(QUICK, [ratios]), policy, None, spec)
    assert not torch.equal(own(data)["selected_index"], out["selected_index"])  # not the policy's
    # the policy trains on the oracle's pick: the MSE to that candidate
    chunk = policy(data.select("observation").copy())["vla_action", "chunk"]
    picked = data["autospeed", "candidates"][torch.arange(ROWS), out["selected_index"]]
    torch.testing.assert_close(out["loss_policy"], ((chunk - picked) ** 2).mean())
    with pytest.raises(ValueError, match="needs the oracle's errors of the 20 rows and 4"):
        make_loss(cfg, policy, None, spec, num_rows=ROWS, oracle_errors=stored[:5])


def test_an_oracle_fit_to_every_candidate_learns_each_ones_predictability():
    """Candidate 0 is a linear function of the observation, candidate 1 independent noise of
    unit variance: the fitted oracle's error is about 0 on the first and about 1 (the noise's
    variance, the MSE of its best prediction, the mean 0) on the second."""
    gen = torch.Generator().manual_seed(0)
    n, weights = 4000, torch.randn(OBS, H * D, generator=gen)
    observation = torch.randn(n, OBS, generator=gen)
    candidates = torch.stack(
        [(observation @ weights).view(n, H, D), torch.randn(n, H, D, generator=gen)], dim=1
    )
    data = TensorDict(
        {
            "observation": observation,
            "task": torch.zeros(n, dtype=torch.long),
            ("autospeed", "candidates"): candidates,
        },
        [n],
    )
    torch.manual_seed(0)
    oracle = CandidateOracle(torch.zeros(OBS), torch.ones(OBS), 1, 2, H, D, [64])
    settings = {"ratios": [1.0, 2.0], "delta_dims": [], "error_space": "action"}

    def sample():
        return data[torch.randint(n, (256,))]

    fit_oracle(oracle, sample, steps=600, lr=3e-3, **settings)
    with torch.no_grad():
        errors = oracle_candidate_errors(oracle, data, **settings).mean(0)
    assert errors[0] < 0.05 and abs(errors[1] - 1.0) < 0.1


def test_each_episodes_errors_come_from_an_oracle_that_never_saw_it():
    """The observation names the episode (a one-hot) and the action is the episode's own
    random constant: an oracle trained on an episode memorises its action (an error near 0),
    one that never saw it cannot (that unit of the one-hot was never on in its training)."""
    from test_storage import episode_ends

    lengths = (40,) * 6
    episode = torch.cat([torch.full((n,), e) for e, n in enumerate(lengths)])
    target = torch.randn(6, 2, generator=torch.Generator().manual_seed(1))
    rows = TensorDict(
        {
            "observation": torch.nn.functional.one_hot(episode, 6).float(),
            "action": target[episode],
            "task": torch.zeros(len(episode), 1, dtype=torch.long),
            "episode": episode,
            ("next", "done"): episode_ends(lengths),
        },
        [len(episode)],
    )
    meta = {"tasks": ["task"]}
    training = ["train.steps=300", "train.batch_size=64", "train.lr=0.01", "model.trunk_cells=[64]"]
    cfg = make_config(QUICK, ["autospeed.scorer=oracle", "autospeed.oracle_folds=3", *training])
    spec = SpeedSpec(ratios=[1.0, 2.0], horizon=4, action_dim=2)
    torch.manual_seed(0)
    held_out = oracle_errors(cfg, rows, meta, spec)
    # the control: the same oracle trained on every episode, scored on them
    torch.manual_seed(0)
    loc, scale = observation_stats(rows["observation"])
    oracle = CandidateOracle(loc, scale, 1, 2, 4, 2, [64])
    settings = {"ratios": [1.0, 2.0], "delta_dims": [], "error_space": cfg.autospeed.error_space}
    fit_oracle(oracle, make_training_buffer(rows, spec, 64).sample, steps=300, lr=0.01, **settings)
    with torch.no_grad():
        seen = oracle_candidate_errors(oracle, make_training_buffer(rows, spec, 240)[:], **settings)
    assert held_out.shape == seen.shape == (240, 2)
    assert float(seen.max()) < 0.01 and float(held_out.mean()) > 0.3
    with pytest.raises(ValueError, match="oracle_folds=7 needs at least as many episodes, got 6"):
        oracle_errors(make_config(QUICK, ["autospeed.oracle_folds=7"]), rows, meta, spec)


def test_the_moving_average_is_each_rows_mean_over_its_episodes_window():
    gen = torch.Generator().manual_seed(0)
    episode = torch.tensor([0] * 7 + [1] * 2 + [2] * 5)
    values = torch.randn(len(episode), 3, generator=gen)
    for k in (0, 1, 3, 10):
        expected = torch.empty_like(values)
        for i in range(len(episode)):  # the naive loop: the window's rows of the same episode
            window = [j for j in range(i - k, i + k + 1) if 0 <= j < len(episode)]
            window = [j for j in window if episode[j] == episode[i]]
            expected[i] = values[window].mean(0)
        torch.testing.assert_close(episode_moving_average(values, episode, k), expected)
    weights = torch.rand(len(episode), 3, generator=gen) > 0.3
    weights[7:9, 0] = False  # a window whose weights are all 0 keeps the row's own value
    for k in (1, 3):
        expected = values.clone()
        for i in range(len(episode)):
            window = [j for j in range(i - k, i + k + 1) if 0 <= j < len(episode)]
            for m in range(3):
                kept = [j for j in window if episode[j] == episode[i] and weights[j, m]]
                if kept:
                    expected[i, m] = values[kept, m].mean()
        got = episode_moving_average(values, episode, k, weights=weights)
        torch.testing.assert_close(got, expected)
    with pytest.raises(ValueError, match="rows must be contiguous"):
        episode_moving_average(values[:3], torch.tensor([0, 1, 0]), 1)
    with pytest.raises(ValueError, match="half_window must be an integer >= 0, got -1"):
        episode_moving_average(values, episode, -1)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["autospeed.scorer=model"], "autospeed.scorer must be one of"),
        (["autospeed.scorer=oracle", "autospeed.oracle_folds=1"], "oracle_folds must be >= 2"),
        (["autospeed.scorer=oracle", "autospeed.rescore_every=3"], "rescore_every=3 would"),
        (["autospeed.scorer=oracle", "model.head=flow"], "set autospeed.average=0"),
        (["autospeed.oracle_smoothing=4"], "oracle_smoothing smooths the oracle's errors: it"),
        (["autospeed.scorer=oracle", "autospeed.oracle_smoothing=-1"], "must be >= 0, got -1"),
    ],
)
def test_bad_scorer_settings_are_refused_naming_the_key(overrides, match):
    with pytest.raises(ValueError, match=match):
        make_config(QUICK, overrides)


@pytest.mark.slow
def test_train_py_selects_from_the_oracles_errors(tmp_path):
    from test_storage import demonstrations, write_demonstrations

    data = write_demonstrations(*demonstrations(lengths=(30, 40, 30)), tmp_path / "data")

    def train(steps):
        return run_script(
            ROOT / "recipes" / "train.py", "--config", QUICK, f"out_dir={tmp_path / 'out'}",
            f"data.dir={data}", "data.source=imported", "env.name=none", "method=autospeed",
            "autospeed.scorer=oracle", "autospeed.oracle_folds=3",
            "autospeed.oracle_smoothing=2", f"train.steps={steps}",
            "train.batch_size=16", "train.log_every=1", "progress=false",
        )  # fmt: skip

    run_dir = tmp_path / "out" / "autospeed"
    result = train(6)
    assert result.returncode == 0, result.stderr[-2000:]
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert state["config"]["autospeed"]["scorer"] == "oracle" and state["step"] == 6
    assert state["oracle_errors"].shape == (100, len(state["spec"]["ratios"]))
    (scored,) = (run_dir / "logs").rglob("scored_fraction.csv")
    assert {line.split(",")[1] for line in scored.read_text().split()} == {"0.0"}  # never
    timing = json.loads((run_dir / "train_time.json").read_text())
    assert timing["oracle_seconds"] > 0 and timing["steps"] == 6
    # resumed with more steps (an oracle fitted for 9 steps would score otherwise): the
    # run goes on selecting from the errors it began with
    result = train(9)
    assert result.returncode == 0, result.stderr[-2000:]
    resumed = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert resumed["step"] == 9
    assert torch.equal(resumed["oracle_errors"], state["oracle_errors"])
    assert json.loads((run_dir / "train_time.json").read_text())["oracle_seconds"] is None
