"""The report's speed statistics against loops over the steps, and its files."""

import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from autospeed_rl.eval import EpisodeResult
from autospeed_rl.report import demonstration_stage_speed, stage_speed, wrap_prose, write_report


def test_stage_speed_is_the_mean_over_each_stage():
    speeds = [0.1, 0.3, 0.2, 0.6, 0.5]
    stages = [0, 0, 1, 1, 1]
    assert stage_speed(speeds, stages) == pytest.approx({"free": 0.2, "contact": 13 / 30})
    only_free = stage_speed([1.0, 2.0], [0, 0])
    assert only_free["free"] == 1.5 and math.isnan(only_free["contact"])
    with pytest.raises(ValueError, match="must match"):
        stage_speed([1.0], [0, 1])


def test_demonstration_stage_speed_matches_a_loop_over_episodes():
    generator = torch.Generator().manual_seed(0)
    lengths, tasks = [5, 3, 7], [0, 1, 1]
    observation = torch.randn(sum(lengths), 6, generator=generator)
    stage = torch.randint(0, 2, (sum(lengths),), generator=generator)
    episode = torch.cat([torch.full((n,), e) for e, n in enumerate(lengths)])
    task = torch.cat([torch.full((n, 1), t) for t, n in zip(tasks, lengths, strict=True)])
    rows = TensorDict(
        {"observation": observation, "stage": stage, "episode": episode, "task": task},
        [sum(lengths)],
    )
    summary = demonstration_stage_speed(rows, ["a", "b"], lambda td: td["observation"][..., :3])
    by_task = {0: {0: [], 1: []}, 1: {0: [], 1: []}}
    start = 0
    for e, n in enumerate(lengths):
        for t in range(start, start + n - 1):  # the last step has no successor
            moved = float(np.linalg.norm(observation[t + 1, :3] - observation[t, :3]))
            by_task[tasks[e]][int(stage[t])].append(moved)
        start += n
    for i, name in enumerate(["a", "b"]):
        assert summary["per_task"][name]["free"] == pytest.approx(np.mean(by_task[i][0]))
        assert summary["per_task"][name]["contact"] == pytest.approx(np.mean(by_task[i][1]))
    everything = {s: by_task[0][s] + by_task[1][s] for s in (0, 1)}
    assert summary["free"] == pytest.approx(np.mean(everything[0]))
    assert summary["contact"] == pytest.approx(np.mean(everything[1]))
    assert demonstration_stage_speed(rows.exclude("stage"), ["a", "b"], lambda td: td) is None


def episode(seed, success, steps, speed_free, speed_contact):
    stages = [0] * (steps // 2) + [1] * (steps - steps // 2)
    speeds = [speed_free if s == 0 else speed_contact for s in stages]
    return EpisodeResult(
        seed, success, steps if success else None, steps, [1.0] * steps, stages, speeds
    )


def test_report_speeds_the_claim_and_the_expert_row(tmp_path):
    results = {
        "vanilla": {"t": [episode(0, True, 10, 0.01, 0.005), episode(1, True, 12, 0.01, 0.005)]},
        "autospeed": {"t": [episode(0, True, 6, 0.02, 0.006), episode(1, False, 40, 0.0, 0.0)]},
        "expert": {"t": [episode(0, True, 4, 0.04, 0.01), episode(1, True, 4, 0.04, 0.01)]},
    }
    demonstrations = {"free": 0.01, "contact": 0.004, "per_task": {}}
    summary = write_report(tmp_path, {}, results, demonstrations=demonstrations)
    speeds = summary["stage_speed"]
    # over the successful episodes only: the failed AutoSpeed episode does not count
    assert speeds["autospeed"] == pytest.approx({"free": 0.02, "contact": 0.006})
    assert speeds["speedup"]["autospeed"] == pytest.approx({"free": 2.0, "contact": 1.2})
    assert speeds["claim_holds"] == {"autospeed": True}
    assert speeds["demonstrations"] == demonstrations
    assert summary["methods"]["expert"]["len"] == 4
    report = (tmp_path / "report.md").read_text()
    assert "| expert | 0.0400 | 0.0100 | 4.00 |  |" in report
    assert "2.00x in free motion, 1.20x near contact" in report and "claim" in report
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["stage_speed"]["claim_holds"]["autospeed"] is True
    for name in ("hand_speed.png", "ratio_traces.png", "sr_len.png"):
        assert (tmp_path / name).stat().st_size > 0


def test_the_ratio_heads_requests_are_summarised_by_stage_beside_the_executed(tmp_path):
    stages = [0, 0, 1, 1]
    autospeed = EpisodeResult(0, True, 4, 4, [2.0, 2.5, 1.5, 1.0], stages, [], [3.0, 3.0, 1.0, 1.5])
    results = {"vanilla": {"t": [EpisodeResult(0, True, 6, 6)]}, "autospeed": {"t": [autospeed]}}
    methods = write_report(tmp_path, {}, results)["methods"]
    assert methods["autospeed"]["ratio_by_stage"] == pytest.approx({"free": 2.25, "contact": 1.25})
    assert methods["autospeed"]["head_ratio_by_stage"] == pytest.approx(
        {"free": 3.0, "contact": 1.25}
    )
    assert "head_ratio_by_stage" not in methods["vanilla"]
    assert (
        "2.25 in free motion, 1.25 near contact (its ratio head asked for 3.00 and 1.25)."
        in (tmp_path / "report.md").read_text()
    )


def test_the_tracking_error_is_summarised_by_stage_over_the_successful_episodes(tmp_path):
    def lagging(seed, success, lag):
        stages = [0, 0, 1] if success else [0] * len(lag)
        solved = len(lag) if success else None
        return EpisodeResult(seed, success, solved, len(lag), [], stages, [], [], lag)

    def runs(lag):  # a success, and a failure whose lag stays out
        return {"t": [lagging(0, True, lag), lagging(1, False, [9.0] * 5)]}

    results = {
        "vanilla": runs([0.01, 0.03, 0.005]),
        "autospeed": runs([0.02, 0.04, 0.01]),
        "autospeed_high_gain": runs([0.004, 0.006, 0.001]),
        "vanilla_high_gain": runs([0.001, 0.001, 0.001]),
    }
    methods = write_report(tmp_path, {}, results)["methods"]
    # the means over the successful episode's stages
    assert methods["vanilla"]["tracking_by_stage"] == pytest.approx(
        {"free": 0.02, "contact": 0.005}
    )
    assert methods["autospeed_high_gain"]["tracking_by_stage"] == pytest.approx(
        {"free": 0.005, "contact": 0.001}
    )
    table = (tmp_path / "report.md").read_text().split("## Arm tracking error by stage")[1]
    rows = [line for line in table.splitlines() if line.startswith("| ") and "source" not in line]
    assert rows == [
        "| vanilla | 0.0200 | 0.0050 |",
        "| AutoSpeed | 0.0300 | 0.0100 |",
        "| vanilla, high gain | 0.0010 | 0.0010 |",
        "| AutoSpeed, high gain | 0.0050 | 0.0010 |",
    ]


def test_failures_are_counted_by_the_highest_staged_reward_they_reached(tmp_path):
    levels = {"t": ("none", "touched", "lifted", "done")}

    def rewarded(seed, rewards):
        success = rewards[-1] == 3.0
        steps = len(rewards)
        return EpisodeResult(seed, success, steps if success else None, steps, reward_trace=rewards)

    results = {  # the highest reward counts, not the last: 1 -> 2 -> 1 stopped at "lifted"
        "vanilla": {
            "t": [
                rewarded(0, [0.0, 1.0, 3.0]),
                rewarded(1, [0.0, 1.0, 2.0, 1.0]),
                rewarded(2, [3.0]),
            ]
        },
        "autospeed": {"t": [rewarded(0, [0.0, 0.0]), rewarded(1, [1.0, 1.0]), rewarded(2, [0.0])]},
        "expert": {"t": [rewarded(0, [3.0]), rewarded(1, [3.0])]},
    }
    methods = write_report(tmp_path, {}, results, reward_levels=levels)["methods"]
    by_reward = {n: m["per_task"]["t"]["failures_by_reward"] for n, m in methods.items()}
    assert by_reward == {
        "vanilla": {"none": 0, "touched": 0, "lifted": 1, "done": 0},
        "autospeed": {"none": 2, "touched": 1, "lifted": 0, "done": 0},
        "expert": {"none": 0, "touched": 0, "lifted": 0, "done": 0},
    }
    table = (tmp_path / "report.md").read_text().split("## Failed episodes by the highest")[1]
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    assert rows == [
        "| t: method | none | touched | lifted | done |",
        "| vanilla | 0 | 0 | 1 | 0 |",
        "| AutoSpeed | 2 | 1 | 0 | 0 |",
        "| expert | 0 | 0 | 0 | 0 |",
    ]
    # without levels (a dense reward) there is no such table
    write_report(tmp_path, {}, results)
    assert "highest reward" not in (tmp_path / "report.md").read_text()
    for reward in (7.0, 1.5, -1.0):
        bad = {"vanilla": {"t": [rewarded(0, [reward])]}}
        with pytest.raises(ValueError, match=rf"t episode 0 reached reward {reward}, not one of"):
            write_report(tmp_path, {}, bad, reward_levels=levels)
    untraced = {"vanilla": {"t": [EpisodeResult(4, False, None, 3)]}}
    with pytest.raises(ValueError, match="t episode 4 has no reward_trace"):
        write_report(tmp_path, {}, untraced, reward_levels=levels)


def test_each_controller_has_its_expert_row_and_pairs_only_the_methods(tmp_path):
    def runs(steps):  # two seeds, both solved in ``steps``
        return {"t": [episode(seed, True, steps, 0.01, 0.005) for seed in (0, 1)]}

    results = {
        "vanilla": runs(10),
        "autospeed": runs(6),
        "expert": runs(4),
        "vanilla_high_gain": runs(8),
        "autospeed_high_gain": runs(5),
        "expert_high_gain": runs(3),
    }
    summary = write_report(tmp_path, {}, results)
    assert summary["len_ratio"] == {"autospeed": 0.6}
    assert summary["high_gain"]["len_ratio"] == {"autospeed": 5 / 8}
    assert set(summary["high_gain"]["paired"]) == {"autospeed"}
    main, high_gain = (
        part.splitlines()
        for part in (tmp_path / "report.md").read_text().split("## Under the high-gain")
    )
    # Wilson's interval of 2 / 2; the expert's Len, unpaired; then SR / Len per task
    for lines, expert_len, per_task in ((main, 4, (10, 6)), (high_gain, 3, (8, 5))):
        assert (
            f"| expert | 1.00 [0.34, 1.00] | {expert_len:.1f} [{expert_len:.1f}, "
            f"{expert_len:.1f}] |  |  |  |" in lines
        )
        assert "| task | vanilla SR / Len | AutoSpeed SR / Len | expert SR / Len |" in lines
        assert (
            f"| t | 1.00 / {per_task[0]}.0 | 1.00 / {per_task[1]}.0 | 1.00 / {expert_len}.0 |"
            in lines
        )


def test_every_method_is_paired_against_vanilla(tmp_path):
    rng = np.random.default_rng(0)

    def evaluation(success_rate, mean_len):  # each task its own seeds, as eval_seeds gives
        runs = {}
        for t, task in enumerate(("a", "b")):
            runs[task] = []
            for seed in range(1000 * t, 1000 * t + 12):
                steps = int(mean_len + rng.integers(-3, 4))
                runs[task].append(
                    episode(seed, bool(rng.random() < success_rate), steps, 0.01, 0.0)
                )
        return runs

    results = {
        "vanilla": evaluation(0.8, 40),
        "autospeed": evaluation(0.8, 24),
        "constant": evaluation(0.5, 20),
    }
    summary = write_report(tmp_path, {}, results)
    for name in ("autospeed", "constant"):
        # the paired counts, by a loop over the shared seeds
        pairs = [
            (v.success, m.success)
            for task in ("a", "b")
            for v, m in zip(results["vanilla"][task], results[name][task], strict=True)
        ]
        paired = summary["paired"][name]
        assert paired["only_baseline"] == sum(v and not m for v, m in pairs)
        assert paired["only_method"] == sum(m and not v for v, m in pairs)
        assert paired["both"] == sum(v and m for v, m in pairs)
        lens = {
            n: np.mean([r.steps for t in ("a", "b") for r in results[n][t] if r.success])
            for n in ("vanilla", name)
        }
        assert summary["len_ratio"][name] == pytest.approx(lens[name] / lens["vanilla"])
    assert set(summary["paired"]) == {"autospeed", "constant"}
    report = (tmp_path / "report.md").read_text()
    assert report.startswith("# vanilla, AutoSpeed, constant on the same seeds")
    for label in ("| vanilla |", "| AutoSpeed |", "| constant |"):
        assert label in report
    assert "constant SR / Len" in report
    with pytest.raises(ValueError, match="must hold the baseline 'vanilla'"):
        write_report(tmp_path, {}, {"autospeed": results["autospeed"]})


def test_no_claim_without_both_stages(tmp_path):
    def free_only(seed, steps, speed):
        return EpisodeResult(seed, True, steps, steps, [1.0] * steps, [0] * steps, [speed] * steps)

    results = {
        "vanilla": {"t": [free_only(0, 10, 0.01)]},
        "autospeed": {"t": [free_only(0, 6, 0.02)]},
    }
    speeds = write_report(tmp_path, {}, results)["stage_speed"]
    assert speeds["speedup"]["autospeed"]["free"] == pytest.approx(2.0)
    assert math.isnan(speeds["speedup"]["autospeed"]["contact"])
    assert speeds["claim_holds"] == {"autospeed": None}
    assert (
        "the paper's claim (larger in free motion) cannot be checked"
        in (tmp_path / "report.md").read_text()
    )


def test_wrapped_prose_keeps_every_word_and_the_tables_as_they_are():
    prose = " ".join(f"word{i}" for i in range(200))
    table = "| method | SR |" + " long cell |" * 30
    text = f"# A heading that is long enough {'x' * 120}\n{table}\n\n{prose}\n```\n{prose}\n```\n"
    wrapped = wrap_prose(text, width=60)
    lines = wrapped.splitlines()
    assert wrapped.split() == text.split()  # the same words in the same order
    assert lines[0] == text.splitlines()[0] and table in lines and f"```\n{prose}\n```" in wrapped
    prose_lines = lines[3 : lines.index("```")]
    assert len(prose_lines) > 1 and all(len(line) <= 60 for line in prose_lines)
