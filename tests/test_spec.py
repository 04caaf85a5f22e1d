"""SpeedSpec: one checked value that every piece is built from."""

import math

import pytest
import torch
from tensordict import TensorDict

from autospeed_rl.modules import ChunkPolicy, RatioHead
from autospeed_rl.objectives import AutoSpeedLoss
from autospeed_rl.spec import DEFAULT_RATIOS, SpeedSpec
from autospeed_rl.transforms import NonlinearTemporalAggregation, SpeedCandidates

META = {
    "action_dim": 4,
    "action_kinds": ["delta", "delta", "delta", "absolute"],
    "delta_dims": [0, 1, 2],
    "action_low": [-1.0] * 4,
    "action_high": [1.0] * 4,
}


def test_from_meta_keeps_the_ratio_order_and_the_layout():
    spec = SpeedSpec.from_meta(META, ratios=[2.0, 0.8, 1.0], horizon=8, w=0.5)
    assert spec.ratios == (2.0, 0.8, 1.0)  # the candidates' order, not sorted
    assert (spec.horizon, spec.action_dim, spec.delta_dims, spec.w) == (8, 4, (0, 1, 2), 0.5)
    assert spec.action_low == (-1.0,) * 4 and spec.action_high == (1.0,) * 4
    # the window the candidates need: the longer of ceil(H r_max) (delta) and
    # ceil((H - 1) r_max) + 1 (absolute)
    assert spec.window_length == max(math.ceil(8 * 2.0), math.ceil(7 * 2.0) + 1) == 16
    only_absolute = SpeedSpec(ratios=(1.0, 1.5), horizon=8, action_dim=2)
    assert only_absolute.window_length == math.ceil(7 * 1.5) + 1
    assert only_absolute.action_low == (-math.inf, -math.inf)  # no bounds: unbounded
    only_delta = SpeedSpec(ratios=(1.0, 1.5), horizon=8, action_dim=1, delta_dims=(0,))
    assert only_delta.window_length == math.ceil(8 * 1.5)
    vanilla = spec.with_ratios([1.0])
    assert vanilla.ratios == (1.0,) and vanilla.horizon == 8 and spec.ratios[0] == 2.0
    with pytest.raises(AttributeError):
        spec.horizon = 4  # frozen


def test_to_dict_survives_a_weights_only_checkpoint(tmp_path):
    spec = SpeedSpec.from_meta(META, ratios=DEFAULT_RATIOS, horizon=16)
    torch.save({"spec": spec.to_dict()}, tmp_path / "c.pt")
    loaded = torch.load(tmp_path / "c.pt", weights_only=True)["spec"]
    assert SpeedSpec.from_dict(loaded) == spec
    with pytest.raises(ValueError, match="needs the fields"):
        SpeedSpec.from_dict({**loaded, "ratio": [1.0]})
    missing = dict(loaded)
    del missing["w"]
    with pytest.raises(ValueError, match="needs the fields"):
        SpeedSpec.from_dict(missing)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"ratios": (1.0, 1.0)}, "distinct"),
        ({"ratios": (1.0, -2.0)}, "> 0"),
        ({"ratios": ()}, "non-empty"),
        ({"horizon": 0}, "horizon must be an integer >= 1"),
        ({"horizon": 2.5}, "horizon must be an integer >= 1"),
        ({"horizon": True}, "horizon must be an integer >= 1"),
        ({"action_dim": 0}, "action_dim must be an integer >= 1"),
        ({"delta_dims": (2, 0)}, "distinct sorted indices"),
        ({"delta_dims": (0, 0)}, "distinct sorted indices"),
        ({"delta_dims": (4,)}, r"in \[0, 4\)"),
        ({"action_low": (-1.0,) * 3}, "action_low must hold action_dim=4"),
        ({"action_high": (1.0, 1.0, math.nan, 1.0)}, "not NaN"),
        ({"action_low": (2.0,) * 4}, "exceeds action_high"),
        ({"w": math.inf}, "w must be finite"),
        ({"w": -math.log(16 * 0.8)}, r"w \+ log\(horizon \* r_min\)"),
    ],
)
def test_bad_values_are_refused_with_the_field(changes, message):
    values = {
        "ratios": (0.8, 1.0, 2.0),
        "horizon": 16,
        "action_dim": 4,
        "delta_dims": (0, 1, 2),
        "action_low": (-1.0,) * 4,
        "action_high": (1.0,) * 4,
        **changes,
    }
    with pytest.raises(ValueError, match=message):
        SpeedSpec(**values)


def test_a_meta_json_edited_in_one_place_is_refused():
    with pytest.raises(ValueError, match="disagree with its action_kinds"):
        SpeedSpec.from_meta({**META, "delta_dims": [0, 1]}, ratios=[1.0], horizon=4)
    without = {k: v for k, v in META.items() if k != "delta_dims"}
    with pytest.raises(ValueError, match=r"lacks \['delta_dims'\]"):
        SpeedSpec.from_meta(without, ratios=[1.0], horizon=4)


def test_every_piece_built_from_one_spec_agrees():
    spec = SpeedSpec.from_meta(META, ratios=[1.5, 1.0, 0.8], horizon=4, w=0.3)
    candidates = SpeedCandidates.from_spec(spec)
    policy = ChunkPolicy(obs_dim=3, action_dim=4, horizon=4)
    head = RatioHead(policy.feature_dim, spec.ratios)
    loss_fn = AutoSpeedLoss.from_spec(policy, head, spec, error_space="unit")
    nta = NonlinearTemporalAggregation.from_spec(spec, decay=0.0)
    assert candidates.ratios.tolist() == head.ratios.tolist() == loss_fn.ratios.tolist()
    assert candidates.horizon == loss_fn.horizon == nta.horizon == 4 and loss_fn.w == 0.3
    assert candidates.delta_dims == loss_fn.delta_dims == nta.delta_dims == [0, 1, 2]
    assert candidates.window_length == spec.window_length
    # only the delta dims are bounded (absolute dims resample demonstrated positions)
    assert candidates.action_low.tolist() == [-1.0, -1.0, -1.0, -math.inf]
    window = torch.randn(2, spec.window_length, 4) * 0.1
    td = TensorDict(
        {
            "observation": torch.randn(2, 3),
            ("vla_action", "chunk"): window,
            "action_is_pad": torch.zeros(2, spec.window_length, dtype=torch.bool),
        },
        [2],
    )
    losses = loss_fn(candidates(td))
    assert losses["cost"].shape == (2, 3) and torch.isfinite(losses["loss_policy"])
    # a loss made from the same ratios in another order refuses these candidates
    other = AutoSpeedLoss.from_spec(policy, None, spec.with_ratios([0.8, 1.0, 1.5]))
    with pytest.raises(ValueError, match="candidate_ratios"):
        other(candidates(td))
