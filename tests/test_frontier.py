"""The speed frontier: its points, its rows over seeds and its verdict, against hand-made
reports and independent references (scipy's interpolation and Wilson interval)."""

import json
import math

import pytest
import scipy.interpolate
import scipy.stats

from autospeed_rl.config import make_config
from autospeed_rl.frontier import (
    dominating_peers,
    frontier_points,
    frontier_rows,
    frontier_verdict,
    interpolate_sr,
    write_frontier,
)

CONFIG = "recipes/configs/metaworld_quick.yaml"
QUICK_RATIOS = [round(0.8 + 0.2 * i, 1) for i in range(17)]  # its set, 0.8 to 4.0 by 0.2


def points_of(*overrides):
    return frontier_points(make_config(CONFIG, list(overrides)))


def test_each_point_once_and_the_configured_values_are_the_configured_point():
    points = points_of(
        "frontier.constant_ratios=[1.5,3.0]",
        "frontier.w=[0.0,-1.5]",  # 0.0 is the config's w
        f"frontier.ratio_sets=[{QUICK_RATIOS},[1.0,2.0,4.0]]",  # the first is the config's
    )
    assert [(p.name, p.method, p.overrides, p.family) for p in points] == [
        ("vanilla", "vanilla", (), "vanilla"),
        ("constant_1.5", "constant", ("constant.ratio=1.5",), "constant"),
        ("constant_3", "constant", ("constant.ratio=3.0",), "constant"),
        ("autospeed", "autospeed", (), "autospeed"),
        ("autospeed_w-1.5", "autospeed", ("autospeed.w=-1.5",), "autospeed_w"),
        ("autospeed_r1-4x3", "autospeed", ("autospeed.ratios=[1.0,2.0,4.0]",), "autospeed_ratios"),
        ("demospeedup", "demospeedup", (), "demospeedup"),
    ]
    variant = points_of("frontier.variants.bounded=[autospeed.out_of_bounds=infeasible]")[-2]
    assert (variant.name, variant.overrides) == (
        "autospeed_bounded",
        ("autospeed.out_of_bounds=infeasible",),
    )
    assert variant.family == "autospeed_variant"
    # every override is a config the recipe loads
    for point in points:
        make_config(CONFIG, list(point.overrides))


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("frontier.ratio_sets=[[1.0,2.0,3.0],[1.0,1.5,3.0]]", "share the name"),
        ("frontier.ratio_sets=[[1.0,1.0]]", "ratios must be distinct"),
        ("frontier.w=[-2.6]", r"w \+ log\(horizon \* r_min\)"),  # log(16 * 0.8) = 2.55
        ("frontier.constant_ratios=[2.0,2.0]", "frontier.constant_ratios must be distinct"),
        ("frontier.constant_ratios=[-1.0]", "ratios must be > 0"),
        ("frontier.seeds=[]", "frontier.seeds"),
        ("frontier.variants.fast=[train.steps=10]", "only AutoSpeed's own settings"),
        ("frontier.variants.fast=[autospeed.out_of_bounds=wrap]", "out_of_bounds must be one of"),
        ("frontier.variants.fast=[autospeed.wide=1]", "Key 'wide' not in 'AutoSpeedConfig'"),
        ("frontier.variants.fast_high_gain=[autospeed.w=1.0]", "second controller's suffix"),
    ],
)
def test_bad_sweeps_are_refused_naming_the_key(override, message):
    with pytest.raises(ValueError, match=message):
        points_of(override)


def test_each_sweep_is_checked_against_the_configured_autospeed_not_a_points():
    """A w and a ratio set that are each valid with the configured AutoSpeed, though not
    with each other: the frontier, and each of its runs, loads (the runs train with their
    point's overrides and the sweeps emptied, as recipes/frontier.py starts them)."""
    sweeps = ["frontier.w=[-2.5]", "frontier.ratio_sets=[[0.5,1.0,2.0]]",
              "frontier.variants.bold=[autospeed.w=-2.5]"]  # fmt: skip
    for point in points_of(*sweeps):
        runs = [*sweeps, "frontier.w=[]", "frontier.ratio_sets=[]", "frontier.variants={}"]
        make_config(CONFIG, [*runs, *point.overrides])


def test_a_seed_without_a_success_leaves_the_len_to_the_others():
    failed = {**SEED_B, "methods": {**SEED_B["methods"]}}
    failed["methods"]["autospeed"] = {"sr": 0.0, "successes": 0, "episodes": 10, "len": math.nan}
    auto = frontier_rows([SEED_A, failed], POINTS)["autospeed"]
    assert auto["sr"] == 0.5 and auto["len_seeds"] == 1
    assert auto["len_ratio"] == pytest.approx(0.45) and auto["len_ratio_range"] == [0.45, 0.45]


@pytest.mark.parametrize("at", [1.0, 0.9, 0.62, 0.5, 0.41, 0.3])
def test_interpolated_sr_is_scipys_linear_interpolation(at):
    curve = [(0.5, 0.8), (1.0, 0.95), (0.3, 0.2), (0.7, 0.9)]
    xs, ys = zip(*sorted(curve), strict=True)
    reference = float(scipy.interpolate.interp1d(xs, ys)(at))
    assert interpolate_sr(curve, at) == pytest.approx(reference, abs=1e-12)


def test_no_interpolation_outside_the_sweep_or_at_nan():
    curve = [(0.5, 0.8), (1.0, 0.95)]
    assert interpolate_sr(curve, 0.49) is None
    assert interpolate_sr(curve, 1.01) is None
    assert interpolate_sr(curve, math.nan) is None
    assert interpolate_sr([], 0.5) is None


def summary(methods, *, high_gain=False):
    """A write_report summary: ``methods`` maps a name to (successes of 10, Len, paired counts
    only vanilla / only method / both)."""
    rows, paired = {}, {}
    for name, (successes, length, counts) in methods.items():
        rows[name] = {"sr": successes / 10, "successes": successes, "episodes": 10, "len": length}
        if counts is not None:
            paired[name] = dict(zip(("only_baseline", "only_method", "both"), counts, strict=True))
    if high_gain:
        return {"methods": {f"{n}_high_gain": m for n, m in rows.items()},
                "high_gain": {"paired": paired}}  # fmt: skip
    return {"methods": rows, "paired": paired}


POINTS = points_of("frontier.constant_ratios=[2.0,3.0]", "frontier.demospeedup=true")
SEED_A = summary({
    "vanilla": (10, 200.0, None), "constant_2": (9, 100.0, (1, 0, 9)),
    "constant_3": (6, 70.0, (4, 0, 6)), "autospeed": (10, 90.0, (0, 0, 10)),
    "demospeedup": (10, 80.0, (0, 0, 10)), "expert": (10, 60.0, None),
})  # fmt: skip
SEED_B = summary({
    "vanilla": (8, 100.0, None), "constant_2": (8, 60.0, (1, 1, 7)),
    "constant_3": (4, 40.0, (4, 0, 4)), "autospeed": (9, 50.0, (0, 1, 8)),
    "demospeedup": (7, 45.0, (2, 1, 6)), "expert": (10, 30.0, None),
})  # fmt: skip


def test_rows_are_means_over_seeds_with_the_pooled_wilson_interval():
    rows = frontier_rows([SEED_A, SEED_B], POINTS)
    assert set(rows) == {
        "vanilla",
        "constant_2",
        "constant_3",
        "autospeed",
        "demospeedup",
        "expert",
    }
    auto = rows["autospeed"]
    assert auto["sr"] == pytest.approx(0.95)
    pooled = scipy.stats.binomtest(19, 20).proportion_ci(method="wilson")
    assert auto["sr_ci"] == pytest.approx([pooled.low, pooled.high], abs=1e-9)
    assert auto["sr_range"] == [0.9, 1.0]
    assert auto["len"] == pytest.approx(70.0)
    assert auto["len_ratio"] == pytest.approx((90 / 200 + 50 / 100) / 2)  # each seed's vanilla
    assert auto["len_ratio_range"] == pytest.approx([0.45, 0.5])
    assert (auto["only_vanilla"], auto["only_method"], auto["both"]) == (0, 1, 18)
    assert rows["vanilla"]["len_ratio"] == 1.0 and "both" not in rows["vanilla"]
    assert rows["expert"]["family"] == "expert" and rows["expert"]["len_ratio"] == pytest.approx(
        0.3
    )


def test_a_seed_without_a_run_is_refused_and_one_without_the_expert_is_not():
    no_expert = {**SEED_B, "methods": dict(SEED_B["methods"])}
    del no_expert["methods"]["expert"]
    assert "expert" not in frontier_rows([SEED_A, no_expert], POINTS)
    del no_expert["methods"]["constant_3"]
    with pytest.raises(ValueError, match="lacks the run 'constant_3'"):
        frontier_rows([SEED_A, no_expert], POINTS)


def test_rows_of_the_high_gain_controller_read_its_own_entries():
    rows = frontier_rows([summary({"vanilla": (5, 100.0, None), "autospeed": (7, 50.0, (0, 2, 5)),
                                   "constant_2": (5, 55.0, (0, 0, 5))}, high_gain=True)],
                         points_of("frontier.constant_ratios=[2.0]", "frontier.demospeedup=false"),
                         suffix="_high_gain")  # fmt: skip
    assert rows["autospeed"]["sr"] == 0.7 and rows["autospeed"]["both"] == 5
    assert rows["constant_2"]["len_ratio"] == pytest.approx(0.55)


def row(family, sr, len_ratio):
    return {"family": family, "sr": sr, "len_ratio": len_ratio}


def test_a_peer_dominates_only_when_as_successful_and_clearly_faster():
    rows = {
        "vanilla": row("vanilla", 1.0, 1.0),
        "autospeed": row("autospeed", 0.95, 0.50),
        "faster_equal": row("constant", 0.93, 0.46),  # 0.02 below, 0.04 faster: dominates
        "less_successful": row("constant", 0.92, 0.30),  # 0.03 below
        "not_faster_enough": row("demospeedup", 1.0, 0.475),  # 0.025 faster
        "demo_faster": row("demospeedup", 0.97, 0.40),
        "own_sweep": row("autospeed_ratios", 1.0, 0.2),  # AutoSpeed's own points never count
    }
    assert dominating_peers(rows) == ["faster_equal", "demo_faster"]


def test_the_verdict_reads_the_constant_sweep_at_autospeeds_len_ratio():
    rows = {
        "vanilla": row("vanilla", 0.9, 1.0),
        "constant_2": row("constant", 0.7, 0.5),
        "constant_4": row("constant", 0.3, 0.25),
        "autospeed": row("autospeed", 0.88, 0.4),
    }
    verdict = frontier_verdict(rows)
    # between (0.25, 0.3) and (0.5, 0.7): 0.3 + 0.4 * (0.4 - 0.25) / 0.25
    assert verdict["constant_sr_at_autospeed"] == pytest.approx(0.54)
    assert verdict["stage_gain"] == pytest.approx(0.34)
    assert verdict["constant_loss"] == pytest.approx(0.36)
    assert verdict["dominated_by"] == [] and verdict["fastest_constant_within"] is None
    rows["autospeed"] = row("autospeed", 0.6, 0.2)  # faster than the whole sweep
    verdict = frontier_verdict(rows)
    assert verdict["constant_sr_at_autospeed"] is None and verdict["stage_gain"] is None
    assert verdict["fastest_constant_within"] == "constant_2"


def test_write_frontier_writes_the_table_the_verdict_and_the_plot(tmp_path):
    result = write_frontier(tmp_path, [SEED_A, SEED_B], POINTS)
    assert json.loads((tmp_path / "frontier.json").read_text()) == json.loads(json.dumps(result))
    verdict = result["default"]["verdict"]
    assert verdict["dominated_by"] == []  # DemoSpeedup: 0.85 < 0.95 - 0.02
    table = (tmp_path / "frontier.md").read_text()
    assert "| autospeed | 0.95 [" in table and "| 0 / 1 / 18 |" in table
    assert "No constant or DemoSpeedup point dominates it." in table
    slow = {
        **SEED_A,
        "methods": {
            **SEED_A["methods"],
            "autospeed": {**SEED_A["methods"]["autospeed"], "len": 260.0},
        },
    }
    write_frontier(tmp_path, [slow], POINTS)  # slower than vanilla: outside the sweep
    assert "outside the constant sweep's (0.35 to 1.00)" in (tmp_path / "frontier.md").read_text()
    assert (tmp_path / "frontier.png").stat().st_size > 0
