"""Comparison reports: results.json, report.md and plots for any methods against vanilla."""

from __future__ import annotations

import json
import math
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from autospeed_rl.eval import EpisodeResult, compare, summarize

__all__ = [
    "demonstration_stage_speed",
    "method_summary",
    "stage_speed",
    "wrap_prose",
    "write_report",
]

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


def method_summary(
    results: dict[str, list[EpisodeResult]],
    *,
    reward_levels: dict[str, Sequence[str]] | None = None,
) -> dict:
    """SR and Len with intervals over every episode, per task, and the speeds by stage.

    ``ratio_by_stage`` is the mean executed ratio (the progress clock's rate, relative to
    the demonstrations) over the steps of each stage (0 free motion, 1 near contact), over
    every episode: the paper's question "do the inferred ratios indicate task stages?"
    answered with numbers; ``head_ratio_by_stage`` the same of the ratio the policy asked
    for (its ratio head's), which NTA blends over the chunks it keeps. ``stage_speed``
    (overall and per task) is the mean hand speed (length per control step) by stage over
    the *successful* episodes: what the robot did, not relative to anything, and not
    diluted by failures that stall; ``tracking_by_stage`` the mean lag of the servos behind
    their targets by stage over the same episodes (a position-controlled arm's, radians).
    Each is absent when the episodes carry no such trace.

    ``reward_levels`` names the values of a staged reward per task (``{task: names}``, name
    ``i`` for reward ``i``, e.g. :data:`~autospeed_rl.envs.aloha.REWARD_LEVELS`): each such
    task's ``failures_by_reward`` then counts its failed episodes by the highest reward they
    reached (``{name: count}``; not the reward they ended with: a failure can lose ground).
    """
    episodes = [r for task_results in results.values() for r in task_results]
    summary = summarize(episodes)
    summary["per_task"] = {task: summarize(rs) for task, rs in results.items()}
    ratios, stages = _traced(episodes, "ratio_trace")
    if ratios:
        summary["ratio_by_stage"] = stage_speed(ratios, stages)
    asked, stages = _traced(episodes, "head_ratio_trace")
    if asked:
        summary["head_ratio_by_stage"] = stage_speed(asked, stages)
    solved = [r for r in episodes if r.success]
    speeds, stages = _traced(solved, "speed_trace")
    if speeds:
        summary["stage_speed"] = stage_speed(speeds, stages)
        for task, rs in results.items():
            speeds, stages = _traced([r for r in rs if r.success], "speed_trace")
            if speeds:
                summary["per_task"][task]["stage_speed"] = stage_speed(speeds, stages)
    lags, stages = _traced(solved, "tracking_trace")
    if lags:
        summary["tracking_by_stage"] = stage_speed(lags, stages)
    for task, names in (reward_levels or {}).items():
        if task in results:
            summary["per_task"][task]["failures_by_reward"] = _failures_by_reward(
                task, results[task], names
            )
    return summary


def _failures_by_reward(
    task: str, episodes: list[EpisodeResult], names: Sequence[str]
) -> dict[str, int]:
    """``{name: count}``: the failed episodes by the highest staged reward they reached."""
    counts = dict.fromkeys(names, 0)
    for r in episodes:
        if r.success:
            continue
        if not r.reward_trace:
            raise ValueError(
                f"{task} episode {r.seed} has no reward_trace (the rollout's ('next', "
                "'reward')) to read the highest reward it reached."
            )
        highest = max(r.reward_trace)
        if not (float(highest).is_integer() and 0 <= highest < len(names)):
            raise ValueError(
                f"{task} episode {r.seed} reached reward {highest}, not one of the staged "
                f"levels 0..{len(names) - 1} ({list(names)})."
            )
        counts[names[int(highest)]] += 1
    return counts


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


#: The method every other is paired against.
BASELINE = "vanilla"
#: The scripted expert's reference row (not a trained method; never paired).
EXPERT = "expert"
#: A label per method for the report (an unknown method is shown by its name).
LABELS = {
    "vanilla": "vanilla",
    "autospeed": "AutoSpeed",
    "constant": "constant",
    "demospeedup": "DemoSpeedup",
    "expert": "expert",
}


def write_report(
    out_dir: str | Path,
    config: dict,
    results: dict[str, dict[str, list[EpisodeResult]]],
    *,
    demonstrations: dict | None = None,
    reward_levels: dict[str, Sequence[str]] | None = None,
) -> dict:
    """Writes ``results.json``, ``episodes.json``, ``report.md`` and the plots; returns the results.

    ``results`` maps each method (``"vanilla"``, the baseline, and any others) to ``{task:
    [EpisodeResult]}`` evaluated on the same seeds, optionally ``"expert"`` (the scripted
    expert at full speed on those seeds: a reference row) and ``"<method>_high_gain"`` (the
    same policies under a stiffer controller), reported in a second table and under
    ``"high_gain"`` (with ``"expert_high_gain"``, the expert under that controller).
    ``demonstrations`` is :func:`demonstration_stage_speed` of the
    training data; ``reward_levels`` (see :func:`method_summary`) adds each method's failed
    episodes by the furthest reward they reached.

    results.json holds ``methods`` (each one's summary), and, for each method other than
    vanilla, ``len_ratio`` (its mean Len over vanilla's) and ``paired`` (the paired
    comparison against vanilla, :func:`~autospeed_rl.eval.compare`), both keyed by method.
    ``stage_speed`` holds the hand speed by stage of the demonstrations and of each method
    and, for each method with successful episodes as vanilla has, its speed-up over vanilla
    in each stage (``speedup``) and ``claim_holds``: whether that speed-up is larger in free
    motion than near contact (the paper's claim for AutoSpeed; None where a stage has no
    step). report.md shows them, and each method's ``tracking_by_stage`` (a position-
    controlled arm's) and failures by reward in their own tables.
    """
    if BASELINE not in results:
        raise ValueError(f"results must hold the baseline {BASELINE!r}, got {sorted(results)}.")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    methods = {
        name: method_summary(per_task, reward_levels=reward_levels)
        for name, per_task in results.items()
    }
    flat = {name: [r for rs in per_task.values() for r in rs] for name, per_task in results.items()}
    summary = {"methods": methods, **_pairs(methods, flat, ""), "config": config}
    speeds = _stage_speeds(methods, demonstrations)
    if speeds is not None:
        summary["stage_speed"] = speeds
    if f"{BASELINE}_high_gain" in results:
        summary["high_gain"] = _pairs(methods, flat, "_high_gain")
    (out_dir / "results.json").write_text(json.dumps(summary, indent=2))
    episodes = {
        name: {task: [r.to_dict() for r in rs] for task, rs in per_task.items()}
        for name, per_task in results.items()
    }
    (out_dir / "episodes.json").write_text(json.dumps(episodes))
    (out_dir / "report.md").write_text(_markdown(summary))
    traced = {
        n: results[n]
        for n in _evaluated(results)
        if any(r.ratio_trace for rs in results[n].values() for r in rs)
    }
    if traced:
        _plot_ratio_traces(out_dir / "ratio_traces.png", traced)
    _plot_bars(out_dir / "sr_len.png", methods)
    if any(r.speed_trace for rs in results[BASELINE].values() for r in rs):
        _plot_hand_speed(out_dir / "hand_speed.png", {n: results[n] for n in _evaluated(results)})
    return summary


def _evaluated(names, suffix: str = "") -> list[str]:
    """The trained methods among ``names`` (with ``suffix``), vanilla first."""
    trained = [
        n
        for n in names
        if n.removesuffix("_high_gain") != EXPERT
        and n.endswith(suffix)
        and (suffix or not n.endswith("_high_gain"))
    ]
    return sorted(trained, key=lambda n: n != f"{BASELINE}{suffix}")


def _pairs(methods: dict, flat: dict, suffix: str) -> dict:
    """Each method's Len ratio and paired comparison against vanilla, keyed by method."""
    baseline = f"{BASELINE}{suffix}"
    others = [n for n in _evaluated(methods, suffix) if n != baseline]
    base_len = methods[baseline]["len"]
    return {
        "len_ratio": {
            n.removesuffix(suffix): methods[n]["len"] / base_len if base_len > 0 else math.nan
            for n in others
        },
        "paired": {n.removesuffix(suffix): compare(flat[baseline], flat[n]) for n in others},
    }


def _stage_speeds(methods: dict, demonstrations: dict | None) -> dict | None:
    """Hand speed by stage per source, each method's speed-up over vanilla per stage, and
    the paper's claim for each.

    A speed-up needs successful episodes of the method and of vanilla; None when there is
    no speed at all (no hand traces and no demonstration stages).
    """
    speeds = {name: m["stage_speed"] for name, m in methods.items() if "stage_speed" in m}
    if demonstrations is None and not speeds:
        return None
    out = {"demonstrations": demonstrations, **speeds, "speedup": {}, "claim_holds": {}}
    if BASELINE in speeds:
        base = speeds[BASELINE]
        for name in _evaluated(speeds):
            if name != BASELINE:
                up = {
                    stage: speeds[name][stage] / base[stage] if base[stage] > 0 else math.nan
                    for stage in ("free", "contact")
                }
                out["speedup"][name] = up
                measured = not any(math.isnan(v) for v in up.values())
                out["claim_holds"][name] = bool(up["free"] > up["contact"]) if measured else None
    return out


def _label(name: str) -> str:
    return LABELS.get(name, name)


def _markdown(summary: dict) -> str:
    methods = summary["methods"]
    names = _evaluated(methods)
    lines = [f"# {', '.join(_label(n) for n in names)} on the same seeds", ""]
    lines += _table(methods, summary, "")
    if "stage_speed" in summary:
        lines += ["", "## Hand speed by stage", ""]
        lines += _speed_table(names, summary["stage_speed"])
    if "high_gain" in summary:
        lines += ["", "## Under the high-gain controller", ""]
        lines += _table(methods, summary["high_gain"], "_high_gain")
    rows = _by_controller(methods)
    tracked = [n for n in rows if "tracking_by_stage" in methods[n]]
    if tracked:
        lines += ["", "## Arm tracking error by stage", ""]
        lines += _tracking_table(methods, tracked)
    staged = [
        n for n in rows if any("failures_by_reward" in t for t in methods[n]["per_task"].values())
    ]
    if staged:
        lines += ["", "## Failed episodes by the highest reward reached", ""]
        lines += _failures_table(methods, staged)
    return "\n".join(lines) + "\n"


def _by_controller(methods: dict) -> list[str]:
    """The rows of a per-controller table, the default controller's first: vanilla, the
    other methods, the expert."""
    return [
        n
        for suffix in ("", "_high_gain")
        for n in [*_evaluated(methods, suffix), f"{EXPERT}{suffix}"]
        if n in methods
    ]


def _failures_table(methods: dict, names: list[str]) -> list[str]:
    """Per task, one row per method and controller of names: its failures by reward."""
    lines = []
    tasks = [t for t, m in methods[names[0]]["per_task"].items() if "failures_by_reward" in m]
    for task in tasks:
        levels = list(methods[names[0]]["per_task"][task]["failures_by_reward"])
        lines += [f"| {task}: method | " + " | ".join(levels) + " |"]
        lines += ["|---" * (len(levels) + 1) + "|"]
        for name in names:
            counts = methods[name]["per_task"][task]["failures_by_reward"]
            cells = [_controller_label(name), *(str(counts[level]) for level in levels)]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return lines + [
        "Failed episodes counted by the highest staged reward they reached (not the one they "
        "ended with).",
    ]


def _controller_label(name: str) -> str:
    """A method's label, with its controller when not the default."""
    base = name.removesuffix("_high_gain")
    return _label(base) + (", high gain" if base != name else "")


def _tracking_table(methods: dict, names: list[str]) -> list[str]:
    """One row per method and controller of names: its arm tracking error by stage."""
    lines = ["| source | free motion | near contact |", "|---|---|---|"]
    for name in names:
        lag = methods[name]["tracking_by_stage"]
        lines.append(f"| {_controller_label(name)} | {lag['free']:.4f} | {lag['contact']:.4f} |")
    return lines + [
        "",
        "Mean |target - position| of the arm joints after each step (rad), by stage, over the "
        "successful episodes: how far the servos lag what the execution commands.",
    ]


def _table(methods: dict, pairs: dict, suffix: str) -> list[str]:
    """One row per method (and the expert's), then SR / Len per task and method."""
    names = _evaluated(methods, suffix)
    expert = f"{EXPERT}{suffix}" if f"{EXPERT}{suffix}" in methods else None
    lines = [
        "| method | SR | Len | Len ratio | paired: only vanilla / only method / both | "
        "paired Len ratio |",
        "|---|---|---|---|---|---|",
    ]
    for name in names + ([expert] if expert is not None else []):
        m, key = methods[name], name.removesuffix(suffix)
        cells = [_label(key), _ci(m["sr"], m["sr_ci"], 2), _ci(m["len"], m["len_ci"], 1)]
        paired = pairs["paired"].get(key)
        if paired is None:
            cells += ["", "", ""]
        else:
            counts = f"{paired['only_baseline']} / {paired['only_method']} / {paired['both']}"
            interval = _interval(paired["len_ratio_ci"], 2)
            cells += [
                f"{pairs['len_ratio'][key]:.2f}",
                counts,
                f"{paired['len_ratio']:.2f} {interval}",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    episodes = methods[names[0]]["episodes"]
    lines += [
        "",
        f"{episodes} episodes per method on shared seeds. SR with Wilson 95% intervals, Len "
        "(mean steps to success over successful episodes) with bootstrap 95% intervals; Len "
        "ratio: the method's Len over vanilla's; paired: over the seeds of both, the counts "
        "each solved and the Len ratio on the seeds both solved (paired bootstrap 95%)."
        + (" Expert: the scripted expert at full speed on the same seeds." if expert else ""),
        "",
    ]
    tasks = list(methods[names[0]]["per_task"])
    shown = names + ([expert] if expert is not None else [])
    lines += [
        "| task | "
        + " | ".join(f"{_label(n.removesuffix(suffix))} SR / Len" for n in shown)
        + " |",
        "|---|" + "---|" * len(shown),
    ]
    for task in tasks:
        cells = [
            f"{methods[n]['per_task'][task]['sr']:.2f} / {methods[n]['per_task'][task]['len']:.1f}"
            for n in shown
        ]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    for name in names:
        if "ratio_by_stage" in methods[name] and name.removesuffix(suffix) != BASELINE:
            stage = methods[name]["ratio_by_stage"]
            asked = methods[name].get("head_ratio_by_stage")
            lines += [
                "",
                f"{_label(name.removesuffix(suffix))}'s executed ratio (the rate of NTA's "
                "progress clock against the demonstrations; with absolute actions it aligns "
                "the chunks, and the hand speeds are how fast the robot moved): "
                f"{stage['free']:.2f} in free motion, {stage['contact']:.2f} "
                "near contact"
                + (
                    f" (its ratio head asked for {asked['free']:.2f} and {asked['contact']:.2f})."
                    if asked
                    else "."
                ),
            ]
    return lines


def _speed_table(names: list[str], speeds: dict) -> list[str]:
    lines = [
        "| source | free motion | near contact | free / contact | speed-up over vanilla, free / "
        "contact |",
        "|---|---|---|---|---|",
    ]
    for name in ("demonstrations", EXPERT, *names):
        s = speeds.get(name)
        if s is not None:
            ratio = s["free"] / s["contact"] if s["contact"] > 0 else math.nan
            up = speeds["speedup"].get(name)
            gain = f"{up['free']:.2f}x / {up['contact']:.2f}x" if up else ""
            lines.append(
                f"| {_label(name)} | {s['free']:.4f} | {s['contact']:.4f} | {ratio:.2f} | {gain} |"
            )
    lines += [
        "",
        "Mean hand speed (length per control step) by stage, over the successful episodes.",
    ]
    if "autospeed" not in speeds["speedup"]:
        return lines
    up, holds = speeds["speedup"]["autospeed"], speeds["claim_holds"]["autospeed"]
    verdict = {True: "holds", False: "does not hold", None: "cannot be checked"}[holds]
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


def _plot_ratio_traces(path: Path, results: dict[str, dict[str, list[EpisodeResult]]]) -> None:
    """Per task, the executed ratio over one episode of each method (a successful one where
    it has one), dotted: the ratio its head asked for."""
    import matplotlib.pyplot as plt

    names = list(results)
    tasks = list(results[names[0]])
    fig, axes = plt.subplots(len(tasks), 1, figsize=(9, 2.2 * len(tasks)), squeeze=False)
    for ax, task in zip(axes[:, 0], tasks, strict=True):
        for name in names:
            episode = next((r for r in results[name][task] if r.success), results[name][task][0])
            steps = np.arange(len(episode.ratio_trace))
            if name == names[0]:
                _shade_contact(ax, episode, steps)
            line = ax.plot(
                steps, episode.ratio_trace, label=f"{_label(name)} (seed {episode.seed})"
            )[0]
            if episode.head_ratio_trace:
                ax.plot(steps, episode.head_ratio_trace, ":", color=line.get_color(),
                        label=f"{_label(name)}: its ratio head")  # fmt: skip
        ax.set(title=task, ylabel="ratio")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("control step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_hand_speed(path: Path, results: dict[str, dict[str, list[EpisodeResult]]]) -> None:
    """Per task, the hand speed over one episode (a seed every method solved) of each."""
    import matplotlib.pyplot as plt

    names = list(results)
    tasks = list(results[names[0]])
    fig, axes = plt.subplots(
        len(tasks), len(names), figsize=(6 * len(names), 2.2 * len(tasks)), squeeze=False
    )
    for row, task in zip(axes, tasks, strict=True):
        by_seed = [{r.seed: r for r in results[name][task]} for name in names]
        solved = [s for s in by_seed[0] if all(d[s].success for d in by_seed)]
        seed = solved[0] if solved else next(iter(by_seed[0]))
        top = max(max(d[seed].speed_trace, default=0.0) for d in by_seed) * 1.05 or 1.0
        for ax, name, episodes in zip(row, names, by_seed, strict=True):
            episode = episodes[seed]
            steps = np.arange(len(episode.speed_trace))
            _shade_contact(ax, episode, steps)
            ax.plot(steps, episode.speed_trace, color="tab:blue", label="hand speed")
            ax.set(title=f"{_label(name)}: {task} (seed {seed})", ylabel="m / step", ylim=(0, top))
            ax.legend(loc="upper right", fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("control step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_bars(path: Path, methods: dict) -> None:
    import matplotlib.pyplot as plt

    tasks = list(methods[BASELINE]["per_task"])
    names = [n for n in (EXPERT, *_evaluated(methods)) if n in methods]
    width = 0.8 / len(names)
    x = np.arange(len(tasks))
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    for i, name in enumerate(names):
        per_task, offset = methods[name]["per_task"], (i - (len(names) - 1) / 2) * width
        label = _label(name)
        axes[0].bar(x + offset, [per_task[t]["sr"] for t in tasks], width, label=label)
        axes[1].bar(x + offset, [per_task[t]["len"] for t in tasks], width, label=label)
    for ax, label in zip(axes, ("success rate", "steps to success (Len)"), strict=True):
        ax.set_xticks(x, tasks, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(label)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def wrap_prose(markdown: str, width: int = 100) -> str:
    r"""``markdown`` (report.md, frontier.md) for a terminal or a log: each prose line longer
    than ``width`` wrapped at word boundaries; table rows, headings and code blocks as they
    are.

    Examples:
        >>> print(wrap_prose("# Title\n| a | b |\nfour short words here", width=10))
        # Title
        | a | b |
        four short
        words here
    """
    lines, fenced = [], False
    for line in markdown.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        if fenced or line.startswith(("|", "#", "```")) or len(line) <= width:
            lines.append(line)
        else:
            lines += textwrap.wrap(line, width, break_long_words=False, break_on_hyphens=False)
    return "\n".join(lines) + ("\n" if markdown.endswith("\n") else "")
