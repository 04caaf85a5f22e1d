"""The methods compare.py trains: what each one trains on and how it is executed."""

from pathlib import Path

import numpy as np
import pytest
import torch
from reference import paper_retime
from tensordict import TensorDict

from autospeed_rl.config import make_config
from autospeed_rl.data.storage import episode_ends
from autospeed_rl.makers import (
    make_execution,
    make_loss,
    make_policy,
    make_training_buffer,
    speed_spec,
)
from autospeed_rl.transforms import NonlinearTemporalAggregation, TemporalEnsemble

QUICK = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "metaworld_quick.yaml"
META = {
    "tasks": ["t"],
    "obs_dim": 3,
    "action_kinds": ["absolute", "absolute"],
    "action_low": [-10.0, -10.0],
    "action_high": [10.0, 10.0],
    "action_dim": 2,
    "delta_dims": [],
}


def rows(lengths=(80, 90)):
    steps = sum(lengths)
    t = torch.arange(steps, dtype=torch.float32)
    return TensorDict(
        {
            "observation": torch.stack([t.sin(), t.cos(), t / 100], -1),
            "action": torch.stack([(0.05 * t).sin(), (0.03 * t).cos()], -1),
            "task": torch.zeros(steps, 1, dtype=torch.long),
            ("next", "done"): episode_ends(lengths),
        },
        [steps],
    )


@pytest.mark.parametrize("ratio", [1.5, 2.0, 3.0])
def test_the_constant_baseline_trains_on_the_demonstrations_retimed_at_its_ratio(ratio):
    cfg = make_config(QUICK, [f"constant.ratio={ratio}", "model.horizon=8"])
    spec = speed_spec(cfg, META, "constant")
    assert spec.ratios == (ratio,)
    data = rows()
    sample = make_training_buffer(data, spec, 16).sample()
    targets = sample["autospeed", "candidates"][:, 0]
    windows = sample["vla_action", "chunk"]
    pad = sample["autospeed", "candidates_is_pad"][:, 0]
    for b in range(16):
        expected = paper_retime(windows[b].double().numpy(), [ratio], 8)[0]
        valid = ~pad[b].numpy()
        np.testing.assert_allclose(targets[b].numpy()[valid], expected[valid], atol=1e-4)
    torch.manual_seed(0)
    policy, ratio_head = make_policy(cfg, META, spec)
    assert ratio_head is None
    losses = make_loss(cfg, policy, None, spec)(sample)
    chunk = policy(sample.clone())["vla_action", "chunk"]
    per_step = (chunk - targets).square().mean(-1)  # the MSE to the one target, valid steps
    expected = (per_step * ~pad).sum(-1) / (~pad).sum(-1)
    torch.testing.assert_close(losses["loss_policy"], expected.mean())


def test_only_autospeeds_spec_takes_the_style_constant():
    # a vanilla run trained beside one AutoSpeed variant serves the comparison of another
    default, styled = make_config(QUICK, []), make_config(QUICK, ["autospeed.w=-2.0"])
    for method in ("vanilla", "constant", "demospeedup"):
        assert speed_spec(styled, META, method) == speed_spec(default, META, method)
        assert speed_spec(styled, META, method).w == 0.0
    assert speed_spec(styled, META, "autospeed").w == -2.0


def test_the_constant_baseline_is_executed_step_by_step_as_vanilla():
    cfg = make_config(QUICK, ["constant.ratio=2.0"])
    spec = speed_spec(cfg, META, "constant")
    assert type(make_execution(cfg, "constant", spec)) is TemporalEnsemble
    windowed = make_config(QUICK, ["constant.ratio=2.0", "execution.window=1"])
    nta = make_execution(windowed, "constant", spec)
    assert type(nta) is NonlinearTemporalAggregation and nta.ratio_key is None
    assert type(make_execution(cfg, "autospeed", speed_spec(cfg, META, "autospeed"))) is (
        NonlinearTemporalAggregation
    )


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("methods=[autospeed]", "including vanilla"),
        ("methods=[vanilla,vanilla]", "must be distinct names"),
        ("methods=[vanilla,fast]", r"from \('vanilla', 'autospeed', 'constant', 'demospeedup'\)"),
        ("constant.ratio=0", "constant.ratio must be finite and > 0, got 0"),
        ("constant.ratio=inf", "constant.ratio must be finite and > 0, got inf"),
    ],
)
def test_bad_methods_are_refused(override, message):
    with pytest.raises(ValueError, match=message):
        make_config(QUICK, [override])
