"""Comparison reports: results.json, report.md and plots for vanilla against AutoSpeed."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from autospeed_rl.eval import EpisodeResult, compare, summarize

__all__ = ["demonstration_stage_speed", "method_summary", "stage_speed", "write_report"]

STAGE_NAMES = ((0, "free"), (1, "contact"))


def stage_speed(speeds, stages) -> dict[str, float]:
    """The mean of ``speeds`` over the steps of each stage: ``{"free": ..., "contact": ...}``.

    ``speeds`` and ``stages`` are per-step sequences of one length (stage 0 free motion, 1
    near contact); a stage with no step is NaN.
    """
    speeds, stages = np.asarray(speeds, dtype=np.float64), np.asarray(stages)
    if speeds.shape != stages.shape:
        raise ValueError(f"speeds {speeds.shape} and stages {stages.shape} must match.")
    return {
        name: float(speeds[stages == stage].mean()) if (stages == stage).any() else math.nan
        for stage, name in STAGE_NAMES
    }


def _traced(episodes: list[EpisodeResult], trace: str) -> tuple[list, list]:
    values, stages = [], []
    for r in episodes:
        series = getattr(r, trace)
        if series and len(r.stage_trace) == len(series):
            values.extend(series)
            stages.extend(r.stage_trace)
    return values, stages


def method_summary(results: dict[str, list[EpisodeResult]]) -> dict:
    """SR and Len with intervals over every episode, per task, and the speeds by stage.

    ``ratio_by_stage`` is the mean executed ratio (the progress clock's rate, relative to
    the demonstrations) over the steps of each stage (0 free motion, 1 near contact), over
    every episode: the paper's question "do the inferred ratios indicate task stages?"
    answered with numbers. ``stage_speed`` (overall and per task) is the mean hand speed
    (length per control step) by stage over the *successful* episodes: what the robot did,
    not relative to anything, and not diluted by failures that stall. Each is absent when
    the episodes carry no such trace.
    """
    episodes = [r for task_results in results.values() for r in task_results]
    summary = summarize(episodes)
    summary["per_task"] = {task: summarize(rs) for task, rs in results.items()}
    ratios, stages = _traced(episodes, "ratio_trace")
    if ratios:
        summary["ratio_by_stage"] = stage_speed(ratios, stages)
    speeds, stages = _traced([r for r in episodes if r.success], "speed_trace")
    if speeds:
        summary["stage_speed"] = stage_speed(speeds, stages)
        for task, rs in results.items():
            speeds, stages = _traced([r for r in rs if r.success], "speed_trace")
            if speeds:
                summary["per_task"][task]["stage_speed"] = stage_speed(speeds, stages)
    return summary


def demonstration_stage_speed(
    rows: TensorDict, tasks: list[str], hand_fn: Callable[[TensorDict], torch.Tensor]
) -> dict | None:
    """The demonstrations' mean hand speed by stage, overall and per task (None: no stages).

    Step ``t``'s speed is the distance between the hand positions (``hand_fn``) of rows
    ``t`` and ``t + 1`` of one episode; each episode's last step has no successor and is
    left out. Needs the rows' ``"stage"`` (recorded by the scripted collectors).
    """
    if "stage" not in rows.keys():
        return None
    hands = hand_fn(rows).double()
    moved = (hands[1:] - hands[:-1]).norm(dim=-1).reshape(len(rows) - 1, -1).mean(-1)
    same_episode = rows["episode"][1:] == rows["episode"][:-1]
    stages, task_ids = rows["stage"][:-1], rows["task"][:-1].reshape(-1)
    summary = stage_speed(moved[same_episode].numpy(), stages[same_episode].numpy())
    summary["per_task"] = {
        task: stage_speed(
            moved[same_episode & (task_ids == i)].numpy(),
            stages[same_episode & (task_ids == i)].numpy(),
        )
        for i, task in enumerate(tasks)
    }
    return summary


def write_report(
    out_dir: str | Path,
    config: dict,
    results: dict[str, dict[str, list[EpisodeResult]]],
    *,
    demonstrations: dict | None = None,
) -> dict:
    """Writes ``results.json``, ``episodes.json``, ``report.md`` and the plots; returns the results.

    ``results`` maps ``"vanilla"`` and ``"autospeed"`` to ``{task: [EpisodeResult]}``
    evaluated on the same seeds, optionally ``"expert"`` (the scripted expert at full
    speed on those seeds: a reference row) and ``"vanilla_high_gain"`` and
    ``"autospeed_high_gain"`` (the same policies under a stiffer controller), reported in a
    second table and under ``"high_gain"``. ``demonstrations`` is
    :func:`demonstration_stage_speed` of the training data.

    ``stage_speed`` in results.json holds the hand speed by stage of the demonstrations and
    of each method and, when both methods have successful episodes, AutoSpeed's speed-up
    over vanilla in each stage (``speedup``) and ``claim_holds``: whether that speed-up is
    larger in free motion than near contact (the paper's claim).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    methods = {name: method_summary(per_task) for name, per_task in results.items()}
    flat = {name: [r for rs in per_task.values() for r in rs] for name, per_task in results.items()}
    summary = {"methods": methods, **_pair(methods, flat, ""), "config": config}
    speeds = _stage_speeds(methods, demonstrations)
    if speeds is not None:
        summary["stage_speed"] = speeds
    if "vanilla_high_gain" in results:
        summary["high_gain"] = _pair(methods, flat, "_high_gain")
    (out_dir / "results.json").write_text(json.dumps(summary, indent=2))
    episodes = {
        name: {task: [r.to_dict() for r in rs] for task, rs in per_task.items()}
        for name, per_task in results.items()
    }
    (out_dir / "episodes.json").write_text(json.dumps(episodes))
    (out_dir / "report.md").write_text(_markdown(summary))
    _plot_ratio_traces(out_dir / "ratio_traces.png", results["autospeed"])
    _plot_bars(out_dir / "sr_len.png", methods)
    if any(r.speed_trace for rs in results["vanilla"].values() for r in rs):
        _plot_hand_speed(out_dir / "hand_speed.png", results)
    return summary


def _pair(methods: dict, flat: dict, suffix: str) -> dict:
    """The Len ratio and the paired comparison of AutoSpeed against vanilla."""
    vanilla, autospeed = f"vanilla{suffix}", f"autospeed{suffix}"
    vanilla_len, autospeed_len = methods[vanilla]["len"], methods[autospeed]["len"]
    return {
        "len_ratio": autospeed_len / vanilla_len if vanilla_len > 0 else math.nan,
        "paired": compare(flat[vanilla], flat[autospeed]),
    }


def _stage_speeds(methods: dict, demonstrations: dict | None) -> dict | None:
    """Hand speed by stage per source, AutoSpeed's speed-up per stage, the paper's claim.

    The speed-up and the claim need successful episodes of both methods; None when there
    is no speed at all (no hand traces and no demonstration stages).
    """
    speeds = {name: m["stage_speed"] for name, m in methods.items() if "stage_speed" in m}
    if demonstrations is None and not speeds:
        return None
    out = {"demonstrations": demonstrations, **speeds}
    if "vanilla" in speeds and "autospeed" in speeds:
        vanilla, autospeed = speeds["vanilla"], speeds["autospeed"]
        out["speedup"] = {stage: autospeed[stage] / vanilla[stage] for stage in ("free", "contact")}
        out["claim_holds"] = bool(out["speedup"]["free"] > out["speedup"]["contact"])
    return out


def _markdown(summary: dict) -> str:
    lines = ["# Vanilla (temporal ensembling) vs AutoSpeed (NTA)", ""]
    lines += _table(summary["methods"], summary, "")
    if "stage_speed" in summary:
        lines += ["", "## Hand speed by stage", ""]
        lines += _speed_table(summary["methods"], summary["stage_speed"])
    if "high_gain" in summary:
        lines += ["", "## Under the high-gain controller", ""]
        lines += _table(summary["methods"], summary["high_gain"], "_high_gain")
    return "\n".join(lines) + "\n"


def _table(methods: dict, pair: dict, suffix: str) -> list[str]:
    vanilla, autospeed = methods[f"vanilla{suffix}"], methods[f"autospeed{suffix}"]
    expert = methods.get("expert") if not suffix else None
    head = "| task | vanilla SR | AutoSpeed SR | vanilla Len | AutoSpeed Len | Len ratio |"
    rule = "|---|---|---|---|---|---|"
    if expert is not None:
        head += " expert SR | expert Len | AutoSpeed Len / expert Len |"
        rule += "---|---|---|"
    lines = [head, rule]
    rows = [(task, v, autospeed["per_task"][task]) for task, v in vanilla["per_task"].items()]
    rows.append(("**all**", vanilla, autospeed))
    for name, v, a in rows:
        ratio = a["len"] / v["len"] if v["len"] > 0 else math.nan
        line = (
            f"| {name} | {_ci(v['sr'], v['sr_ci'], 2)} | {_ci(a['sr'], a['sr_ci'], 2)} | "
            f"{_ci(v['len'], v['len_ci'], 1)} | {_ci(a['len'], a['len_ci'], 1)} | {ratio:.2f} |"
        )
        if expert is not None:
            e = expert if name == "**all**" else expert["per_task"][name]
            line += f" {e['sr']:.2f} | {e['len']:.1f} | {a['len'] / e['len']:.2f} |"
        lines.append(line)
    lines += [
        "",
        "SR with Wilson 95% intervals, Len (mean steps to success over successful episodes) "
        "with bootstrap 95% intervals."
        + (" Expert: the scripted expert at full speed on the same seeds." if expert else ""),
    ]
    paired = pair["paired"]
    lines += [
        "",
        f"Paired over {paired['episodes']} shared seeds: both succeeded {paired['both']}, "
        f"only vanilla {paired['only_baseline']}, only AutoSpeed {paired['only_method']}, "
        f"neither {paired['neither']}; on the episodes both solved, Len ratio "
        f"{paired['len_ratio']:.2f} {_interval(paired['len_ratio_ci'], 2)}.",
    ]
    if "ratio_by_stage" in autospeed:
        stage = autospeed["ratio_by_stage"]
        lines += [
            "",
            f"AutoSpeed's executed ratio (relative to the demonstrations): {stage['free']:.2f} "
            f"in free motion, {stage['contact']:.2f} near contact.",
        ]
    return lines


def _speed_table(methods: dict, speeds: dict) -> list[str]:
    names = ("demonstrations", "expert", "vanilla", "autospeed")
    lines = [
        "| source | free motion | near contact | free / contact |",
        "|---|---|---|---|",
    ]
    for name in names:
        s = speeds.get(name)
        if s is not None:
            ratio = s["free"] / s["contact"] if s["contact"] > 0 else math.nan
            lines.append(f"| {name} | {s['free']:.4f} | {s['contact']:.4f} | {ratio:.2f} |")
    lines += [
        "",
        "Mean hand speed (length per control step) by stage, over the successful episodes.",
    ]
    if "speedup" not in speeds:
        return lines + ["No successful episode of both methods: no speed-up to compare."]
    up = speeds["speedup"]
    verdict = "holds" if speeds["claim_holds"] else "does not hold"
    return lines + [
        f"AutoSpeed's speed-up over vanilla: {up['free']:.2f}x in free motion, "
        f"{up['contact']:.2f}x near contact: the paper's claim (larger in free motion) "
        f"{verdict}."
    ]


def _ci(value: float, interval: list[float], digits: int) -> str:
    return f"{value:.{digits}f} {_interval(interval, digits)}"


def _interval(interval: list[float], digits: int) -> str:
    return f"[{interval[0]:.{digits}f}, {interval[1]:.{digits}f}]"


def _shade_contact(ax, episode: EpisodeResult, steps: np.ndarray) -> None:
    if len(episode.stage_trace) == len(steps):
        contact = np.asarray(episode.stage_trace) == 1
        ax.fill_between(steps, 0, 1, where=contact, color="orange", alpha=0.25,
                        transform=ax.get_xaxis_transform(), label="near contact")  # fmt: skip


def _plot_ratio_traces(path: Path, results: dict[str, list[EpisodeResult]]) -> None:
    import matplotlib.pyplot as plt

    tasks = list(results)
    fig, axes = plt.subplots(len(tasks), 1, figsize=(9, 2.2 * len(tasks)), squeeze=False)
    for ax, task in zip(axes[:, 0], tasks, strict=True):
        episode = next((r for r in results[task] if r.success), results[task][0])
        steps = np.arange(len(episode.ratio_trace))
        _shade_contact(ax, episode, steps)
        ax.plot(steps, episode.ratio_trace, color="tab:blue", label="executed ratio")
        ax.set(title=f"{task} (seed {episode.seed})", ylabel="ratio")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("control step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_hand_speed(path: Path, results: dict[str, dict[str, list[EpisodeResult]]]) -> None:
    """Per task, the hand speed over one episode (a seed both methods solved) of each."""
    import matplotlib.pyplot as plt

    tasks, names = list(results["vanilla"]), ("vanilla", "autospeed")
    fig, axes = plt.subplots(len(tasks), 2, figsize=(12, 2.2 * len(tasks)), squeeze=False)
    for row, task in zip(axes, tasks, strict=True):
        by_seed = [{r.seed: r for r in results[name][task]} for name in names]
        solved = [s for s, r in by_seed[0].items() if r.success and by_seed[1][s].success]
        seed = solved[0] if solved else next(iter(by_seed[0]))
        top = max(max(d[seed].speed_trace, default=0.0) for d in by_seed) * 1.05 or 1.0
        for ax, name, episodes in zip(row, names, by_seed, strict=True):
            episode = episodes[seed]
            steps = np.arange(len(episode.speed_trace))
            _shade_contact(ax, episode, steps)
            ax.plot(steps, episode.speed_trace, color="tab:blue", label="hand speed")
            ax.set(title=f"{name}: {task} (seed {seed})", ylabel="m / step", ylim=(0, top))
            ax.legend(loc="upper right", fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("control step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_bars(path: Path, methods: dict) -> None:
    import matplotlib.pyplot as plt

    tasks = list(methods["vanilla"]["per_task"])
    names = [n for n in ("expert", "vanilla", "autospeed") if n in methods]
    width = 0.8 / len(names)
    x = np.arange(len(tasks))
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    for i, name in enumerate(names):
        per_task, offset = methods[name]["per_task"], (i - (len(names) - 1) / 2) * width
        axes[0].bar(x + offset, [per_task[t]["sr"] for t in tasks], width, label=name)
        axes[1].bar(x + offset, [per_task[t]["len"] for t in tasks], width, label=name)
    for ax, label in zip(axes, ("success rate", "steps to success (Len)"), strict=True):
        ax.set_xticks(x, tasks, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(label)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
