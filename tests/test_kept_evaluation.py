"""Evaluations kept on disk: read back while their inputs are the same, redone when not."""

from pathlib import Path

import pytest

from autospeed_rl.config import make_config
from autospeed_rl.eval import EpisodeResult
from autospeed_rl.kept_evaluation import controller_configs, evaluation_inputs, kept_episodes

CONFIG = Path(__file__).parents[1] / "recipes" / "configs" / "metaworld_quick.yaml"


class Evaluation:
    """An evaluation that counts how often it runs; ``fail`` makes it raise mid-way."""

    def __init__(self, episodes):
        self.episodes, self.calls, self.fail = episodes, 0, False

    def __call__(self):
        self.calls += 1
        if self.fail:
            raise RuntimeError("the simulator died")
        return self.episodes


EPISODES = {
    "reach-v3": [
        EpisodeResult(seed=3, success=True, steps_to_success=41, steps=41, ratio_trace=[1.5, 2.0]),
        EpisodeResult(seed=4, success=False, steps_to_success=None, steps=500),
    ]
}


def test_kept_episodes_are_read_back_while_the_inputs_are_the_same(tmp_path):
    path, evaluation = tmp_path / "eval_episodes.json", Evaluation(EPISODES)
    assert kept_episodes(path, {"checkpoint": "a", "seed": 0}, evaluation) == EPISODES
    # the same inputs, whatever their order: read back, equal field for field
    assert kept_episodes(path, {"seed": 0, "checkpoint": "a"}, evaluation) == EPISODES
    assert evaluation.calls == 1
    kept_episodes(path, {"checkpoint": "b", "seed": 0}, evaluation)  # another checkpoint
    assert evaluation.calls == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval_episodes.json"]


def test_an_evaluation_that_fails_leaves_the_kept_one_as_it_was(tmp_path):
    path, evaluation = tmp_path / "eval_episodes.json", Evaluation(EPISODES)
    kept_episodes(path, {"checkpoint": "a"}, evaluation)
    before = path.read_bytes()
    evaluation.fail = True
    with pytest.raises(RuntimeError, match="simulator"):
        kept_episodes(path, {"checkpoint": "b"}, evaluation)
    assert path.read_bytes() == before


def test_no_expert_is_kept_as_no_episodes(tmp_path):
    evaluation = Evaluation(None)
    assert kept_episodes(tmp_path / "expert.json", {"data": "d"}, evaluation) == {}
    assert kept_episodes(tmp_path / "expert.json", {"data": "d"}, evaluation) == {}
    assert evaluation.calls == 1


def test_how_the_episodes_are_dealt_out_does_not_decide_them():
    base = evaluation_inputs(make_config(CONFIG))
    for dealt in ("eval.workers=2", "eval.engine=ray", "eval.high_gain=true"):
        assert evaluation_inputs(make_config(CONFIG, [dealt])) == base, dealt
    for deciding in ("eval.seed=7", "eval.episodes=3", "env.high_gain=true"):
        assert evaluation_inputs(make_config(CONFIG, [deciding])) != base, deciding


def test_the_second_controller_is_the_config_with_the_stiffer_gains():
    assert list(controller_configs(make_config(CONFIG))) == [""]
    configs = controller_configs(make_config(CONFIG, ["eval.high_gain=true"]))
    assert list(configs) == ["", "_high_gain"]
    assert [c.env.high_gain for c in configs.values()] == [False, True]
