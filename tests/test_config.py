"""Typed recipe configs: typos, wrong types, missing keys and impossible combinations fail
when the config is loaded, naming the key."""

from pathlib import Path

import pytest
import torch
import yaml
from launch import run_script

from autospeed_rl.config import RecipeConfig, config_of, make_config
from autospeed_rl.makers import make_policy
from autospeed_rl.spec import SpeedSpec

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "recipes" / "configs").glob("*.yaml"))
QUICK = ROOT / "recipes" / "configs" / "metaworld_quick.yaml"
TRANSFER_CUBE = ROOT / "recipes" / "configs" / "aloha_transfer_cube.yaml"


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_committed_config_loads_and_keeps_its_values(path):
    cfg = make_config(path)
    written = yaml.safe_load(path.read_text())  # the file read independently of omegaconf

    def same(expected, actual, key):
        if isinstance(expected, dict):
            for name, value in expected.items():
                same(value, actual[name], f"{key}.{name}")
        elif isinstance(expected, str) and "${" in expected:
            assert "${" not in actual, key  # interpolations are resolved
        elif isinstance(expected, list):
            assert list(actual) == expected, key
        else:
            assert actual == expected, key

    same(written, cfg, path.stem)
    # what the file leaves out comes from the schema's one set of defaults
    defaults = RecipeConfig()
    if "init_from" not in written["train"]:
        assert cfg.train.init_from is defaults.train.init_from is None
    if "ratio_rule" not in written["execution"]:
        assert cfg.execution.ratio_rule == defaults.execution.ratio_rule == "argmax"


@pytest.mark.parametrize(
    "override, message",
    [
        ("train.stpes=10", "Key 'stpes' not in 'TrainConfig'.*train.stpes"),
        ("trian.steps=10", "Key 'trian' not in 'RecipeConfig'"),
        ("train.steps=ten", "'ten' of type 'str' could not be converted to Integer.*train.steps"),
        ("autospeed.ratio_detach=maybe", "autospeed.ratio_detach"),
        ("model.observation_ranges=[[0.5,3]]", r"model.observation_ranges\[0\]\[0\]"),
        ("model.head=transformer", r"model.head must be one of \('mlp', 'diffusion', 'flow', 'act"),
        ("env.name=gazebo", "env.name must be one of"),
        ("data.source=teleop", "data.source must be one of"),
        ("execution.ratio_rule=mode", "execution.ratio_rule must be one of"),
        ("train.device=tpu", r"train.device must be one of \('auto', 'cpu', 'cuda'\), got 'tpu'"),
        ("train.precision=fp8", r"train.precision must be one of .*, got .fp8."),
        ("autospeed.error_space=joint", "autospeed.error_space must be one of"),
        ("method=fast", "method must be one of"),
        ("train.batch_size=0", "train.batch_size must be >= 1, got 0"),
        ("eval.episodes=-1", "eval.episodes must be >= 1"),
        ("train.lr=-0.1", "train.lr must be >= 0"),
        ("env.name=aloha", "data.source='metaworld' collects in the metaworld simulator"),
        ("env.name=none", "set env.name=metaworld, or data.source=imported"),
        ("env.tasks=[]", "collects env.tasks: name at least one"),
        ("autospeed.w=inf", "autospeed.w must be finite, got inf"),
        ("env.tasks=reach-v3", r"not a ListConfig.*\(env.tasks\)"),
        ("autospeed.ratios='12'", r"not a ListConfig.*\(autospeed.ratios\)"),
        ("train.checkpoint_every=0", "train.checkpoint_every must be >= 1, got 0"),
        ("train.batch_size=0", "train.batch_size must be >= 1, got 0"),
        ("train.steps=abc", r"'abc' .* could not be converted to Integer \(train.steps\)"),
        ("autospeed.ratio_cells=[128,0]", r"autospeed.ratio_cells must be sizes >= 1.*\[128, 0\]"),
        ("model.image.encoder=resnet18 model.image.features=64", "ResNet-18 gives 512 per camera"),
        ("model.image.batch_norm=frozen", "batch_norm='frozen' is ResNet-18's"),
        (
            "model.image.batch_norm=none",
            r"model.image.encoder=.*batch_norm='none': batch_norm must be one of",
        ),
        ("model.image.encoder=vit", r"model.image.encoder='vit'.*: backbone must be one of"),
        (
            "model.image.features=0",
            r"model.image.encoder='conv', features=0 .* features must be an integer >= 1",
        ),
        ("data.image_size=[64,64]", r"data.image_size=\[64, 64\] .* data.cameras is empty"),
        ("data.render_quality=fast", "render_quality='fast' set how data.cameras"),
        (
            "data.human.jitter_range=[1.2,1.0]",
            r"data.human.\*\): jitter_range must satisfy 0 <= low <= high, got \(1.2, 1.0\)",
        ),
        ("data.human.cruise_range=[0.4]", r"cruise_range must be \[low, high\], got \[0.4\]"),
        ("data.human.cruise_range=[0.1,0.5]", "cruise_range must satisfy pace_min=0.15 <= low"),
        ("data.human.pause_rate=1.0", "need 0 <= pause_rate < 1 .* got 1.0, 0.05"),
        ("data.human.correction=2.0", "correction must lie in"),
        ("data.pace_min=0", r"pace_min must lie in \(0, 1\], got 0.0"),
    ],
)
def test_a_bad_override_names_the_key(override, message):
    with pytest.raises(ValueError, match=message):
        make_config(QUICK, override.split(" "))


@pytest.mark.parametrize(
    "override, message",
    [
        ("data.grasp_lift=0.5", r"data \(an ALOHA collection\): grasp_lift must lie in \[0, "),
        ("data.pace_min=0.9", r"need 0 < pace_min <= contact_pace_max <= free_pace_min <= 1"),
        ("env.tasks=[sim_lift]", r"unknown ALOHA tasks \['sim_lift'\]"),
    ],
)
def test_a_bad_aloha_collection_setting_is_refused_when_the_config_loads(override, message):
    with pytest.raises(ValueError, match=message):
        make_config(TRANSFER_CUBE, [override])


def test_the_ratio_head_has_the_hidden_sizes_of_the_config():
    meta = {"obs_dim": 39, "tasks": ["reach-v3"], "action_dim": 4}
    spec = SpeedSpec(ratios=(1.0, 2.0), horizon=4, action_dim=4)
    for cells, layers in (
        ("[128]", [(256, 128), (128, 2)]),
        ("[]", [(256, 2)]),
        ("[8,4]", [(256, 8), (8, 4), (4, 2)]),
    ):
        cfg = make_config(QUICK, [f"autospeed.ratio_cells={cells}"])
        _, head = make_policy(cfg, meta, spec)
        linear = [m for m in head.modules() if isinstance(m, torch.nn.Linear)]
        assert [(m.in_features, m.out_features) for m in linear] == layers


def test_a_generative_head_takes_every_error_space():
    for space in ("action", "unit", "path"):
        cfg = make_config(QUICK, ["model.head=flow", f"autospeed.error_space={space}"])
        assert (cfg.model.head, cfg.autospeed.error_space) == ("flow", space)


def test_required_keys_and_bad_overrides(tmp_path):
    partial = tmp_path / "partial.yaml"
    partial.write_text("env: {name: metaworld, tasks: [reach-v3]}\ndata: {source: metaworld}\n")
    with pytest.raises(ValueError, match=r"lacks \['data.dir', 'eval.episodes', 'eval.seed'"):
        make_config(partial)
    with pytest.raises(ValueError, match="overrides must be key=value"):
        make_config(QUICK, ["train.steps"])
    with pytest.raises(ValueError, match="Key 'extra' not in 'RecipeConfig'"):
        config_of({"extra": 1})


def test_the_command_line_reports_a_typo_and_writes_nothing(tmp_path):
    result = run_script(
        ROOT / "recipes" / "collect.py", "--config", QUICK, f"out_dir={tmp_path / 'run'}",
        "data.num_demo=3",
    )  # fmt: skip
    assert result.returncode == 2
    assert "Key 'num_demo' not in 'DataConfig'" in result.stderr
    assert "(data.num_demo)" in result.stderr
    assert not (tmp_path / "run").exists()


def test_resume_changes_name_what_would_alter_the_run():
    from omegaconf import OmegaConf

    from autospeed_rl.config import resume_changes

    saved = OmegaConf.to_container(make_config(QUICK), resolve=True)
    same_run = ["progress=false", "train.steps=9000", "eval.episodes=3", "execution.decay=0.1"]
    assert resume_changes(saved, make_config(QUICK, same_run)) == []
    changed = make_config(QUICK, ["train.lr=0.5", "autospeed.w=1.0", "data.num_demos=3"])
    assert resume_changes(saved, changed) == [
        "autospeed.w: 0.0 -> 1.0",
        "data.num_demos: 20 -> 3",
        "train.lr: 0.0003 -> 0.5",
    ]
    # a one-ratio method selects nothing: the autospeed section does not alter it
    vanilla = OmegaConf.to_container(make_config(QUICK, ["method=vanilla"]), resolve=True)
    other_space = make_config(QUICK, ["method=vanilla", "autospeed.error_space=action"])
    assert resume_changes(vanilla, other_space) == []
    lr = make_config(QUICK, ["method=vanilla", "autospeed.w=2.0", "train.lr=0.1"])
    assert resume_changes(vanilla, lr) == ["train.lr: 0.0003 -> 0.1"]
