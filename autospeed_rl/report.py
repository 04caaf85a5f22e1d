"""Comparison reports: results.json, report.md and plots for vanilla against AutoSpeed."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from autospeed_rl.eval import EpisodeResult, compare, summarize

__all__ = ["method_summary", "write_report"]


def method_summary(results: dict[str, list[EpisodeResult]]) -> dict:
    """SR and Len with intervals over every episode, per task, and the ratio by stage.

    ``ratio_by_stage`` is the mean executed speed over the steps of each stage (0 free
    motion, 1 near contact): the paper's question "do the inferred ratios indicate task
    stages?" answered with numbers. Absent when the episodes carry no ratio trace.
    """
    episodes = [r for task_results in results.values() for r in task_results]
    summary = summarize(episodes)
    summary["per_task"] = {task: summarize(rs) for task, rs in results.items()}
    ratios, stages = [], []
    for r in episodes:
        if r.ratio_trace and len(r.stage_trace) == len(r.ratio_trace):
            ratios.extend(r.ratio_trace)
            stages.extend(r.stage_trace)
    if ratios:
        ratios, stages = np.asarray(ratios), np.asarray(stages)
        summary["ratio_by_stage"] = {
            name: float(ratios[stages == stage].mean()) if (stages == stage).any() else math.nan
            for stage, name in ((0, "free"), (1, "contact"))
        }
    return summary


def write_report(
    out_dir: str | Path, config: dict, results: dict[str, dict[str, list[EpisodeResult]]]
) -> dict:
    """Writes ``results.json``, ``episodes.json``, ``report.md`` and the plots; returns the results.

    ``results`` maps ``"vanilla"`` and ``"autospeed"`` to ``{task: [EpisodeResult]}``
    evaluated on the same seeds, and optionally ``"vanilla_high_gain"`` and
    ``"autospeed_high_gain"`` (the same policies under a stiffer controller), reported in a
    second table and under ``"high_gain"``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    methods = {name: method_summary(per_task) for name, per_task in results.items()}
    flat = {name: [r for rs in per_task.values() for r in rs] for name, per_task in results.items()}
    summary = {"methods": methods, **_pair(methods, flat, ""), "config": config}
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
    return summary


def _pair(methods: dict, flat: dict, suffix: str) -> dict:
    """The Len ratio and the paired comparison of AutoSpeed against vanilla."""
    vanilla, autospeed = f"vanilla{suffix}", f"autospeed{suffix}"
    vanilla_len, autospeed_len = methods[vanilla]["len"], methods[autospeed]["len"]
    return {
        "len_ratio": autospeed_len / vanilla_len if vanilla_len > 0 else math.nan,
        "paired": compare(flat[vanilla], flat[autospeed]),
    }


def _markdown(summary: dict) -> str:
    lines = ["# Vanilla (temporal ensembling) vs AutoSpeed (NTA)", ""]
    lines += _table(summary["methods"], summary, "")
    if "high_gain" in summary:
        lines += ["", "## Under the high-gain controller", ""]
        lines += _table(summary["methods"], summary["high_gain"], "_high_gain")
    return "\n".join(lines) + "\n"


def _table(methods: dict, pair: dict, suffix: str) -> list[str]:
    vanilla, autospeed = methods[f"vanilla{suffix}"], methods[f"autospeed{suffix}"]
    lines = [
        "| task | vanilla SR | AutoSpeed SR | vanilla Len | AutoSpeed Len | Len ratio |",
        "|---|---|---|---|---|---|",
    ]
    rows = [(task, v, autospeed["per_task"][task]) for task, v in vanilla["per_task"].items()]
    rows.append(("**all**", vanilla, autospeed))
    for name, v, a in rows:
        ratio = a["len"] / v["len"] if v["len"] > 0 else math.nan
        lines.append(
            f"| {name} | {_ci(v['sr'], v['sr_ci'], 2)} | {_ci(a['sr'], a['sr_ci'], 2)} | "
            f"{_ci(v['len'], v['len_ci'], 1)} | {_ci(a['len'], a['len_ci'], 1)} | {ratio:.2f} |"
        )
    a = autospeed
    lines += [
        "",
        "SR with Wilson 95% intervals, Len (mean steps to success over successful episodes) "
        "with bootstrap 95% intervals.",
    ]
    paired = pair["paired"]
    lines += [
        "",
        f"Paired over {paired['episodes']} shared seeds: both succeeded {paired['both']}, "
        f"only vanilla {paired['only_baseline']}, only AutoSpeed {paired['only_method']}, "
        f"neither {paired['neither']}; on the episodes both solved, Len ratio "
        f"{paired['len_ratio']:.2f} {_interval(paired['len_ratio_ci'], 2)}.",
    ]
    if "ratio_by_stage" in a:
        stage = a["ratio_by_stage"]
        lines += [
            "",
            f"AutoSpeed's executed speed: {stage['free']:.2f} in free motion, "
            f"{stage['contact']:.2f} near contact.",
        ]
    return lines


def _ci(value: float, interval: list[float], digits: int) -> str:
    return f"{value:.{digits}f} {_interval(interval, digits)}"


def _interval(interval: list[float], digits: int) -> str:
    return f"[{interval[0]:.{digits}f}, {interval[1]:.{digits}f}]"


def _plot_ratio_traces(path: Path, results: dict[str, list[EpisodeResult]]) -> None:
    import matplotlib.pyplot as plt

    tasks = list(results)
    fig, axes = plt.subplots(len(tasks), 1, figsize=(9, 2.2 * len(tasks)), squeeze=False)
    for ax, task in zip(axes[:, 0], tasks, strict=True):
        episode = next((r for r in results[task] if r.success), results[task][0])
        steps = np.arange(len(episode.ratio_trace))
        if len(episode.stage_trace) == len(steps):
            contact = np.asarray(episode.stage_trace) == 1
            ax.fill_between(steps, 0, 1, where=contact, color="orange", alpha=0.25,
                            transform=ax.get_xaxis_transform(), label="near contact")  # fmt: skip
        ax.plot(steps, episode.ratio_trace, color="tab:blue", label="executed ratio")
        ax.set(title=f"{task} (seed {episode.seed})", ylabel="ratio")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("control step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_bars(path: Path, methods: dict) -> None:
    import matplotlib.pyplot as plt

    tasks = list(methods["vanilla"]["per_task"])
    x = np.arange(len(tasks))
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    for offset, name in ((-0.2, "vanilla"), (0.2, "autospeed")):
        per_task = methods[name]["per_task"]
        axes[0].bar(x + offset, [per_task[t]["sr"] for t in tasks], 0.4, label=name)
        axes[1].bar(x + offset, [per_task[t]["len"] for t in tasks], 0.4, label=name)
    for ax, label in zip(axes, ("success rate", "steps to success (Len)"), strict=True):
        ax.set_xticks(x, tasks, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(label)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
