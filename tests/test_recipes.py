"""The recipes end to end at a tiny budget: collect -> train -> evaluate -> compare."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from launch import run_script

pytest.importorskip("metaworld")

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "recipes" / "configs" / "metaworld_quick.yaml"
QUICK_RATIOS = [round(0.8 + 0.2 * i, 1) for i in range(17)]  # the config's set, 0.8 to 4.0 by 0.2


# the recipes' tiny budget: two tasks, two demonstrations and two episodes each
TINY = [
    "env.tasks=[reach-v3,drawer-close-v3]",
    "data.num_demos=2",
    "train.steps=20",
    "train.checkpoint_every=10",
    "eval.episodes=2",
    "eval.max_steps=120",
    "progress=false",
]


def run(script, out_dir, *overrides, returncode=0):
    """The script's stdout (its stderr when it is expected to fail)."""
    result = run_script(
        ROOT / "recipes" / script, "--config", CONFIG, f"out_dir={out_dir}", *TINY, *overrides
    )
    assert result.returncode == returncode, result.stderr[-3000:]
    return result.stdout if returncode == 0 else result.stderr


def compare_py(config_name, *overrides):
    """recipes/compare.py on a committed config; its stdout."""
    config = ROOT / "recipes" / "configs" / config_name
    result = run_script(ROOT / "recipes" / "compare.py", "--config", config, *overrides)
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout


@pytest.mark.slow
def test_collect_train_evaluate_compare(tmp_path):
    out = tmp_path / "run"
    assert "4 demonstrations" in run("collect.py", out)
    assert json.loads((out / "data" / "meta.json").read_text())["successes"] == 4

    run("train.py", out, "method=autospeed")
    checkpoint = out / "autospeed" / "checkpoint.pt"
    state = torch.load(checkpoint, weights_only=True)
    assert state["step"] == 20 and state["method"] == "autospeed"
    logs = out / "autospeed" / "logs"

    def logged(name):  # the values a CSV log holds, step by step
        (path,) = logs.rglob(f"{name}.csv")
        return [float(line.split(",")[1]) for line in path.read_text().split()]

    # the mean over the batch is the mean over each stage's rows weighted by their counts:
    # between the two stages' means
    free, contact, mean = (logged(f"selected_ratio_{n}") for n in ("free", "contact", "mean"))
    assert len(free) == len(contact) == len(mean) == 2  # step 0 and the last (log_every 100)
    lowest, highest = min(QUICK_RATIOS), max(QUICK_RATIOS)
    for f, c, m in zip(free, contact, mean, strict=True):
        assert min(f, c) - 1e-6 <= m <= max(f, c) + 1e-6
        assert lowest <= min(f, c) <= max(f, c) <= highest

    from autospeed_rl.checkpoint import load_checkpoint
    from autospeed_rl.config import make_config
    from autospeed_rl.eval import evaluate_checkpoint

    with pytest.raises(ValueError, match="model.horizon=8 but .* trained with model.horizon=16"):
        evaluate_checkpoint(make_config(CONFIG, ["model.horizon=8"]), checkpoint)
    # the checkpoint holds the policy, the ratio head and the speed spec, not the loss
    state = torch.load(checkpoint, weights_only=True)
    assert "loss" not in state and state["ratio_head"] and state["policy"]
    config = make_config(CONFIG)
    assert state["spec"]["ratios"] == list(config.autospeed.ratios)
    assert state["spec"]["horizon"] == 16 and state["spec"]["delta_dims"] == [0, 1, 2]
    loaded = load_checkpoint(checkpoint)
    torch.testing.assert_close(
        loaded.ratio_head.ratios, torch.tensor(list(config.autospeed.ratios))
    )
    for key, value in state["policy"].items():
        torch.testing.assert_close(loaded.policy.state_dict()[key], value, rtol=0, atol=0)
    # another spec cannot resume it
    reversed_ratios = "autospeed.ratios=[" + ",".join(map(str, config.autospeed.ratios[::-1])) + "]"
    refused = run(
        "train.py", out, "method=autospeed", "train.steps=40", reversed_ratios, returncode=1
    )
    assert "was trained as autospeed with the speed spec" in refused
    assert torch.load(checkpoint, weights_only=True)["step"] == 20  # left as it was

    # the ratio head on the demonstrations, beside the training selection of the last step
    table = run("ratio_head.py", out).split("\n")
    for name, selection in (("free", free), ("contact", contact)):
        (line,) = [row for row in table if row.startswith(f"| {name} |")]
        steps, mean, p10, p50, p90, selected = line.strip("|").split("|")[1:]
        assert 0 < int(steps) and lowest <= float(p10) <= float(p50) <= float(p90) <= highest
        assert lowest <= float(mean) <= highest and selected.strip() == f"{selection[-1]:.2f}"

    printed = run("evaluate.py", out, "method=autospeed")
    assert "SR" in printed
    summary = json.loads((out / "autospeed" / "eval.json").read_text())
    assert summary["episodes"] == 4 and set(summary["per_task"]) == {"reach-v3", "drawer-close-v3"}
    # the episodes are kept beside the checkpoint; the trace of one replays it step for step
    kept = json.loads((out / "autospeed" / "eval_episodes.json").read_text())["episodes"]
    (episode,) = [e for e in kept["drawer-close-v3"] if e["seed"] == 2001]
    traced = run("trace_episode.py", out, "method=autospeed", "--task", "1", "--episode", "1",
                 "--every", "7").splitlines()  # fmt: skip
    rows = [line for line in traced if line.startswith("step")]
    assert len(rows) == -(-episode["steps"] // 7) and "eval seed 2001" in traced[0]
    for row in rows:
        step = int(row.split()[1])
        assert f"moved {episode['speed_trace'][step - 1]:.4f}" in row
        assert f"stage {episode['stage_trace'][step - 1]}" in row
        assert f"ratio {episode['head_ratio_trace'][step - 1]:.2f}" in row
    assert traced[-1].endswith(f"({episode['steps']} steps)")

    # episodes dealt out to 2 worker processes are the serial episodes, traces and all
    from autospeed_rl.eval import evaluate_expert

    # 3 episodes a task on 2 workers: one worker plays 2 episodes in one env (40 steps each
    # are enough to tell the traces apart)
    serial, dealt = (
        make_config(CONFIG, [*TINY, "eval.episodes=3", "eval.max_steps=40", f"eval.workers={n}"])
        for n in (1, 2)
    )
    policy = evaluate_checkpoint(serial, checkpoint, progress=False)
    assert all(r.ratio_trace and r.speed_trace for r in policy["reach-v3"])  # NTA's clock
    assert policy == evaluate_checkpoint(dealt, checkpoint, progress=False)
    expert = evaluate_expert(serial, loaded.meta, progress=False)
    assert expert == evaluate_expert(dealt, loaded.meta, progress=False)
    # the robot runtime, from the checkpoint alone: at latency 0 it plays the same episodes
    from autospeed_rl.eval import evaluate_runner

    driven = evaluate_runner(serial, checkpoint, latency=0.0, asynchronous=True, progress=False)
    for task, episodes in policy.items():
        for a, b in zip(episodes, driven[task], strict=True):
            assert (a.seed, a.success, a.steps, a.speed_trace) == (
                b.seed, b.success, b.steps, b.speed_trace
            )  # fmt: skip
    for results in (policy, expert):
        assert list(results) == ["reach-v3", "drawer-close-v3"]
        assert [r.seed for r in results["drawer-close-v3"]] == [2000, 2001, 2002]

    # the recipe itself (the constant speed-up: the frontier's test); AutoSpeed's run at 20
    # steps resumes and continues to 30; DemoSpeedup's proxy sampled sparsely
    sparse_proxy = ("demospeedup.samples=2",)
    report = run(
        "compare.py", out, "train.steps=30", "methods=[vanilla,autospeed,demospeedup]",
        *sparse_proxy,
    )  # fmt: skip
    assert torch.load(checkpoint, weights_only=True)["step"] == 30
    for label in ("| AutoSpeed |", "| DemoSpeedup |"):
        assert label in report
    results = json.loads((out / "results.json").read_text())
    assert set(results["methods"]) == {"vanilla", "autospeed", "demospeedup", "expert"}
    for method in results["methods"].values():
        assert {"sr", "sr_ci", "len", "len_ci", "episodes", "per_task"} <= set(method)
    others = {"autospeed", "demospeedup"}
    assert set(results["len_ratio"]) == set(results["paired"]) == others
    assert results["config"]["train"]["steps"] == 30
    # DemoSpeedup trained twice: its flow proxy, then the policy on the downsampled data
    proxy = torch.load(out / "demospeedup/proxy/vanilla/checkpoint.pt", weights_only=True)
    assert proxy["config"]["model"]["head"] == "flow" and proxy["step"] == 30
    labels = np.load(out / "demospeedup" / "labels.npz", allow_pickle=False)
    collected = json.loads((out / "data" / "meta.json").read_text())
    assert len(labels["entropy"]) == len(labels["stage"]) == collected["steps"]
    assert np.isfinite(labels["entropy"]).all() and labels["precise"].dtype == bool
    fast = json.loads((out / "demospeedup" / "data" / "meta.json").read_text())
    assert fast["source"] == "demospeedup" and fast["episodes"] == collected["episodes"]
    # at least every 4th frame (casual) is kept, and some are dropped
    assert collected["steps"] / 4 <= fast["steps"] < collected["steps"]
    final = torch.load(out / "demospeedup" / "checkpoint.pt", weights_only=True)
    assert final["method"] == "demospeedup" and final["meta"]["source"] == "demospeedup"
    assert (out / "demospeedup" / "labels.png").stat().st_size > 0
    kept = [out / "demospeedup" / name for name in ("labels.npz", "checkpoint.pt")]
    stamps = [path.stat().st_mtime_ns for path in kept]
    # finished: not sampled again, and its train.py run, complete, has nothing to do
    run("demospeedup.py", out, "train.steps=30", *sparse_proxy)
    assert [path.stat().st_mtime_ns for path in kept] == stamps
    assert results["methods"]["expert"]["sr"] == 1.0  # the scripted expert at full speed
    speeds = results["stage_speed"]
    assert set(speeds["demonstrations"]["per_task"]) == {"reach-v3", "drawer-close-v3"}
    assert speeds["demonstrations"]["free"] > speeds["demonstrations"]["contact"] > 0
    assert "## Hand speed by stage" in report and "| expert |" in report
    for name in ("report.md", "ratio_traces.png", "sr_len.png", "hand_speed.png", "episodes.json"):
        assert (out / name).stat().st_size > 0

    # both trained runs under a latency of 2 control periods beside latency 0 (the modes
    # themselves: tests/test_deploy.py)
    printed = run(
        "deploy_sim.py", out, "train.steps=30", "methods=[vanilla,autospeed]",
        "deploy.latencies=[2.0]", "deploy.modes=[sync]", "eval.episodes=1", "eval.max_steps=40",
    )  # fmt: skip
    rows = json.loads((out / "deploy.json").read_text())["rows"]
    assert [(r["method"], r["latency"], r["mode"]) for r in rows] == [
        (m, latency, mode) for m in ("vanilla", "autospeed")
        for latency, mode in ((0.0, "-"), (2.0, "sync"))
    ]  # fmt: skip
    for row in rows:  # each paired with its method's latency 0 on the same seeds
        assert row["paired"]["episodes"] == row["episodes"] == 2
    assert "| autospeed | 2 | sync |" in printed


@pytest.mark.slow
def test_pixel_compare_collects_trains_and_evaluates_on_frames(tmp_path):
    """metaworld_pixels_cpu.yaml at a tiny budget: frames recorded, a camera policy trained
    on them and evaluated in the simulator rendering the same camera."""
    out = tmp_path / "run"
    overrides = [
        f"out_dir={out}", "env.tasks=[button-press-topdown-v3]", "data.num_demos=2",
        "data.image_size=[32,32]", "train.steps=10", "train.batch_size=16",
        "train.checkpoint_every=10", "eval.episodes=1", "eval.max_steps=40", "progress=false",
    ]  # fmt: skip
    compare_py("metaworld_pixels_cpu.yaml", *overrides)
    meta = json.loads((out / "data" / "meta.json").read_text())
    assert meta["cameras"] == {"corner2": [32, 32]} and meta["render_quality"] == "fast"
    for method in ("vanilla", "autospeed"):
        state = torch.load(out / method / "checkpoint.pt", weights_only=True)
        assert state["policy"]["camera_encoder.image_loc"].shape == (1, 3)
        assert state["policy"]["camera_encoder.image_scale"].gt(0).all()
    results = json.loads((out / "results.json").read_text())
    assert results["methods"]["autospeed"]["episodes"] == 1


@pytest.mark.slow
def test_aloha_compare_with_act_and_the_high_gain_evaluation(tmp_path):
    pytest.importorskip("gym_aloha")
    from autospeed_rl.envs.aloha import REWARD_LEVELS

    tiny = [
        f"out_dir={tmp_path}",
        "data.num_demos=2",
        "train.steps=4",
        "train.batch_size=8",
        "eval.episodes=1",
        "eval.max_steps=30",
        "progress=false",
    ]
    report = compare_py("aloha_transfer_cube.yaml", *tiny)
    assert "## Under the high-gain controller" in report
    results = json.loads((tmp_path / "results.json").read_text())
    assert set(results["methods"]) == {
        "vanilla",
        "autospeed",
        "expert",  # ALOHA's scripted expert on ACT's schedule, under each controller
        "vanilla_high_gain",
        "autospeed_high_gain",
        "expert_high_gain",
    }
    assert results["methods"]["expert"]["episodes"] == 1
    assert results["high_gain"]["paired"]["autospeed"]["episodes"] == 1
    for name, method in results["methods"].items():  # the failures by ALOHA's staged reward
        fails = method["per_task"]["transfer_cube"]["failures_by_reward"]
        assert list(fails) == list(REWARD_LEVELS["transfer_cube"]), name
        assert sum(fails.values()) == round(method["episodes"] * (1 - method["sr"])), name
    assert "## Failed episodes by the highest reward reached" in report
    state = torch.load(tmp_path / "autospeed" / "checkpoint.pt", weights_only=True)
    assert state["config"]["model"]["head"] == "act" and state["step"] == 4
    meta = json.loads((tmp_path / "data" / "meta.json").read_text())
    assert meta["source"] == "aloha" and meta["episodes"] == 2 and meta["fps"] == 50


@pytest.mark.slow
def test_aloha_pixel_compare_at_a_tiny_budget(tmp_path):
    """aloha_transfer_cube_pixels_cpu.yaml: ACT reading the top camera, end to end."""
    pytest.importorskip("gym_aloha")
    tiny = [
        f"out_dir={tmp_path}", "data.num_demos=1", "data.image_size=[24,32]", "train.steps=4",
        "train.batch_size=8", "eval.episodes=1", "eval.max_steps=30", "progress=false",
    ]  # fmt: skip
    compare_py("aloha_transfer_cube_pixels_cpu.yaml", *tiny)
    meta = json.loads((tmp_path / "data" / "meta.json").read_text())
    assert meta["cameras"] == {"top": [24, 32]} and meta["render_quality"] == "fast"
    state = torch.load(tmp_path / "autospeed" / "checkpoint.pt", weights_only=True)
    assert state["config"]["model"]["head"] == "act"
    assert "camera_encoder.backbone.project.0.weight" in state["policy"]
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["paired"]["autospeed"]["episodes"] == 1


def test_evaluation_needs_a_simulator(tmp_path):
    from omegaconf import OmegaConf

    from autospeed_rl.makers import make_eval_env

    cfg = OmegaConf.create({"env": {"name": "none"}, "eval": {"max_steps": 10}})
    meta = {"tasks": ["my robot task"], "obs_dim": 14, "fps": 30}
    with pytest.raises(ValueError, match="no simulator to evaluate in"):
        make_eval_env(cfg, meta, 0)
    with pytest.raises(ValueError, match="env.name must be one of"):
        make_eval_env(OmegaConf.merge(cfg, {"env": {"name": "gazebo"}}), meta, 0)


def test_observation_ranges_select_the_policy_inputs():
    from omegaconf import OmegaConf

    from autospeed_rl.makers import make_policy, observation_dims
    from autospeed_rl.spec import SpeedSpec

    cfg = OmegaConf.create({"model": {"observation_ranges": [[0, 3], [5, 7]]}})
    assert observation_dims(cfg, 8) == [0, 1, 2, 5, 6]
    assert observation_dims(OmegaConf.create({"model": {"observation_ranges": None}}), 8) is None
    for bad in ([[0, 9]], [[3, 3]], [[0, 1, 2]], [4], [[0.5, 3]], [[0, 4], [2, 6]]):
        with pytest.raises(ValueError, match="model.observation_ranges"):
            observation_dims(OmegaConf.create({"model": {"observation_ranges": bad}}), 8)
    act = OmegaConf.create(
        {
            "model": {
                "head": "act",
                "horizon": 4,
                "observation_ranges": [[0, 3], [5, 7]],
                "act": {"hidden_dim": 16, "nheads": 2, "num_encoder_layers": 1},
                "image": {"cameras": []},  # state only
            }
        }
    )
    spec = SpeedSpec(ratios=(1.0,), horizon=4, action_dim=2)
    policy, _ = make_policy(act, {"obs_dim": 8, "tasks": ["t"]}, spec)
    assert policy.normalizer.obs_dims == [0, 1, 2, 5, 6]
    assert policy.model.obs_proj.in_features == 5


@pytest.mark.slow
def test_predictability_reports_each_stage_and_error_space(tmp_path):
    out = tmp_path / "run"
    printed = run("predictability.py", out, "data.num_demos=3", "model.trunk_cells=[32]")
    results = json.loads((out / "predictability.json").read_text())
    ratios = results["ratios"]
    assert ratios == QUICK_RATIOS
    # 2 tasks x 3 demonstrations: episodes 0 and 5 are held out, the other four train
    meta = json.loads((out / "data" / "meta.json").read_text())
    assert meta["episodes"] == 6 and 0 < results["held_out_rows"] < meta["steps"] / 2
    for space in ("action", "unit", "path"):
        stages = results[space]
        assert set(stages) == {"free", "contact"}
        assert sum(row["rows_all_feasible"] for row in stages.values()) <= results["held_out_rows"]
        for row in stages.values():
            curve = row["median_relative_error"]
            assert len(curve) == len(ratios) and curve[1] == 1.0  # relative to r = 1
            assert all(value > 0 and value == value for value in curve)
            assert ratios[0] <= row["picked_ratio_mean"] <= ratios[-1]
    for fractions in results["feasible_fraction"].values():
        assert len(fractions) == len(ratios) and fractions[1] == 1.0  # r = 1 is always feasible
        assert all(0.0 <= value <= 1.0 for value in fractions)
    assert "the cost picks" in printed
    # the expert at full speed saturates the bound in free motion: under the bounds no row
    # there has every candidate feasible, and the curve is null rather than a median over
    # nothing
    expert = tmp_path / "expert"
    printed = run(
        "predictability.py", expert, "data.num_demos=3", "model.trunk_cells=[32]",
        "data.pace_model=none", "data.pace_min=1.0", "autospeed.out_of_bounds=infeasible",
    )  # fmt: skip
    results = json.loads((expert / "predictability.json").read_text())
    free = results["unit"]["free"]
    assert free["rows"] > 0 and free["rows_all_feasible"] == 0
    assert free["median_relative_error"] is None and ratios[0] <= free["picked_ratio_mean"] < 1.5
    assert results["feasible_fraction"]["free"][-1] == 0.0 and "no such row" in printed
    refused = run("predictability.py", out, "autospeed.ratios=[0.8,1.5]", returncode=1)
    assert "must hold 1.0" in refused


@pytest.mark.slow
def test_ray_tasks_play_the_serial_episodes():
    pytest.importorskip("ray")
    import ray

    from autospeed_rl.config import make_config
    from autospeed_rl.eval import evaluate_expert

    meta = {"tasks": ["reach-v3", "drawer-close-v3"], "obs_dim": 39, "fps": 80}
    serial = make_config(CONFIG, TINY)
    on_ray = make_config(CONFIG, [*TINY, "eval.workers=2", "eval.engine=ray"])
    try:
        assert evaluate_expert(on_ray, meta, progress=False) == evaluate_expert(
            serial, meta, progress=False
        )
        assert ray.cluster_resources()["CPU"] == 2  # the local Ray that eval.workers asked for
    finally:
        ray.shutdown()


@pytest.mark.slow
def test_frontier_trains_each_point_once_and_reuses_runs_and_evaluations(tmp_path):
    from autospeed_rl.config import make_config

    out = tmp_path / "run"
    sweep = ["env.tasks=[reach-v3]", "frontier.constant_ratios=[2.0]", "frontier.demospeedup=false"]
    run("frontier.py", out, *sweep)
    root = out / "frontier"
    runs = {"vanilla": "vanilla", "constant_2": "constant", "autospeed": "autospeed"}
    checkpoints = {
        name: root / "seed0" / name / method / "checkpoint.pt" for name, method in runs.items()
    }
    kept = [
        root / "seed0" / "autospeed" / "autospeed" / "eval_episodes.json",
        *checkpoints.values(),
    ]
    stamps = [path.stat().st_mtime_ns for path in kept]

    # a grown sweep (a ratio set) trains and evaluates only its new point
    printed = run("frontier.py", out, *sweep, "frontier.ratio_sets=[[1.0,2.0]]")
    assert [path.stat().st_mtime_ns for path in kept] == stamps
    runs["autospeed_r1-2x2"] = "autospeed"
    checkpoints["autospeed_r1-2x2"] = root / "seed0" / "autospeed_r1-2x2/autospeed/checkpoint.pt"
    specs = {
        name: torch.load(path, weights_only=True)["spec"] for name, path in checkpoints.items()
    }
    constant = torch.load(checkpoints["constant_2"], weights_only=True)
    assert specs["constant_2"]["ratios"] == [2.0] and constant["ratio_head"] is None
    assert specs["autospeed_r1-2x2"]["ratios"] == [1.0, 2.0]
    assert specs["autospeed"]["ratios"] == list(make_config(CONFIG).autospeed.ratios)
    assert (root / "seed0" / "autospeed_r1-2x2" / "autospeed" / "eval_episodes.json").exists()
    frontier = json.loads((root / "frontier.json").read_text())["default"]
    assert set(frontier["rows"]) == {*runs, "expert"}
    seed_report = json.loads((root / "seed0" / "results.json").read_text())
    for name in set(runs) - {"vanilla"}:  # the rows are the seed's report's
        assert frontier["rows"][name]["sr"] == seed_report["methods"][name]["sr"]
        assert frontier["rows"][name]["both"] == seed_report["paired"][name]["both"]
    assert "| autospeed_r1-2x2 |" in printed and (root / "frontier.png").stat().st_size > 0


@pytest.mark.slow
def test_feasible_speed_finds_no_room_where_the_expert_saturates_the_bounds(tmp_path):
    """Meta-World's expert at full speed saturates the action bound in free motion, so no
    ratio above 1 replays it within the bounds there; the human pace leaves room."""
    table = {}
    for pace in ("none", "human"):
        printed = run("feasible_speed.py", tmp_path / pace, f"data.pace_model={pace}",
                      "env.tasks=[reach-v3]", "--ratios", "1.0", "1.5", "2.0", "3.0")  # fmt: skip
        cells = next(line for line in printed.splitlines() if line.startswith("| free motion"))
        table[pace] = [float(c) for c in cells.strip("|").split("|")[2:]]  # p10 .. p90
    assert table["none"][2] == 1.0  # the median step: only the demonstration's own speed
    assert table["human"][2] >= 1.5
