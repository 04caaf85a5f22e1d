"""LIBERO demonstrations: the scripted expert human-paced, recorded from sampled placements."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("libero")

from autospeed_rl.data import DemoSettings, load_demonstrations  # noqa: E402
from autospeed_rl.data.libero_demos import collect_libero, record_libero_episode  # noqa: E402
from autospeed_rl.data.libero_experts import LiberoExpert  # noqa: E402
from autospeed_rl.envs.libero import LIBERO_10, LiberoEnv, libero_stage  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# the soup and the cream cheese into the basket: the shortest plan
TASK = LIBERO_10[7]
MAX_STEPS = 1500


def human() -> DemoSettings:
    # LIBERO's action 1 is 5 cm: a 3 mm corrective drift, as recipes/configs/libero_10.yaml
    return DemoSettings((TASK,), 1, "human", 0.15, max_steps=MAX_STEPS, correction=0.06)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("libero") / "data"
    collect_libero(human(), out, progress=False)
    return out


def test_a_human_paced_demonstration(demos):
    rows, meta = load_demonstrations(demos)
    assert meta["source"] == "libero" and meta["tasks"] == [TASK]
    assert meta["initial_states"] == "sampled" and meta["fps"] == 20
    assert meta["action_kinds"] == ["delta"] * 6 + ["absolute"]
    assert meta["episodes"] == 1 and meta["settings"]["correction"] == 0.06
    observations, actions = rows["observation"], rows["action"]
    assert rows["next", "success"][-1].item() and not rows["next", "success"][:-1].any()
    # each step staged by LIBERO's episode rule (computed here from the whole episode)
    assert torch.equal(rows["stage"], libero_stage(observations))
    assert 0 < rows["stage"].float().mean() < 1
    # the operator: pauses hold the arm still, the pace is lower near contact
    pace, pause = rows["pace"], rows["pause"]
    assert pause.any() and (pace[pause] == 0).all() and (actions[pause, :6] == 0).all()
    moving = ~pause
    near, free = moving & (rows["stage"] == 1), moving & (rows["stage"] == 0)
    assert pace[near].mean() < 0.6 * pace[free].mean()
    assert actions.abs().max() <= 1.0
    # the gripper command lags: it passes through values between open and closed
    assert ((actions[:, 6] > -0.9) & (actions[:, 6] < 0.9)).any()
    # the same placement at the expert's own speed: the recorder at pace 1 is the expert's
    # rollout step for step, and the human pace takes well over twice its steps
    attempt = meta["counts"][TASK]["attempts"] - 1  # the collection's only success
    env = LiberoEnv(TASK, max_steps=MAX_STEPS, initial_states="sampled")
    try:
        expert = LiberoExpert(env)
        full = DemoSettings((TASK,), 1, max_steps=MAX_STEPS)
        recorded = record_libero_episode(env, expert, full, attempt)
        env.set_seed(attempt)
        rollout = env.rollout(MAX_STEPS, expert)
    finally:
        env.close()
    assert recorded is not None and rollout["next", "success"][-1].item()
    assert torch.equal(recorded["action"], rollout["action"])
    assert torch.equal(recorded["observation"], rollout["observation"])
    assert (recorded["pace"] == 1).all()
    assert len(rows) > 2 * len(recorded)
    np.testing.assert_allclose(observations[0].numpy(), recorded["observation"][0].numpy())


def test_a_rerun_reuses_the_collection(demos):
    meta = json.loads((demos / "meta.json").read_text())
    stamp = (demos / "meta.json").stat().st_mtime_ns
    assert collect_libero(human(), demos, progress=False) == demos
    assert (demos / "meta.json").stat().st_mtime_ns == stamp
    assert json.loads((demos / "meta.json").read_text()) == meta


def test_a_task_without_an_expert_is_refused_before_a_scene_is_built(tmp_path):
    with pytest.raises(ValueError, match=r"no scripted LIBERO expert .*\[0, 2, 4, 6, 7\]"):
        collect_libero(DemoSettings((LIBERO_10[9],), 1), tmp_path / "data")
    assert not (tmp_path / "data").exists()


def test_the_config_collects_every_expert_task_with_libero_units():
    from autospeed_rl.config import make_config
    from autospeed_rl.data.libero_experts import LIBERO_EXPERT_TASKS

    cfg = make_config(ROOT / "recipes" / "configs" / "libero_10.yaml")
    settings = DemoSettings.from_config(cfg)
    assert settings.tasks == LIBERO_EXPERT_TASKS and cfg.env.name == "libero"
    assert settings.correction == 0.06 and settings.pace_model == "human"
    # the official initial states 0-49 of every task, in order
    from autospeed_rl.eval import eval_seeds

    for task_id in range(len(settings.tasks)):
        assert [seed % 50 for seed in eval_seeds(cfg, task_id)] == list(range(50))
