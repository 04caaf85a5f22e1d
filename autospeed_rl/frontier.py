r"""The speed frontier: success against speed for every way of making a policy faster.

A method that speeds a policy up is worth its complexity only where it beats the simple
ways of doing so at the same speed. ``recipes/frontier.py`` trains and evaluates, on the
same demonstrations, budget and evaluation seeds, the points of :func:`frontier_points`:
vanilla, the constant speed-up at a sweep of ratios, DemoSpeedup, AutoSpeed as configured
and at a sweep of its style constant ``w`` and of its ratio set, and the scripted expert at
full speed. Each point is summarised over the training seeds by :func:`frontier_rows`, and
AutoSpeed's configured point is judged against the peers by :func:`frontier_verdict`:

- a peer *dominates* AutoSpeed when it is as successful (SR :math:`\ge` AutoSpeed's
  :math:`- 0.02`) and clearly faster (Len ratio lower by more than :math:`0.03`), means over
  the training seeds;
- the constant sweep, with vanilla as its ratio-1 point, is a curve :math:`SR_c(\ell)` of
  the Len ratio :math:`\ell`; linear between its points, it gives the SR that "just play it
  faster" reaches at AutoSpeed's speed, :math:`SR_c(\ell_{AS})`. Stage adaptivity pays
  where :math:`SR_{AS} - SR_c(\ell_{AS}) > 0`; where :math:`SR_c(\ell_{AS})` equals
  vanilla's SR the constant speed-up loses nothing up to that speed, and the setting
  cannot show stage adaptivity at all.

Examples:
    >>> curve = [(1.0, 0.9), (0.5, 0.7), (0.25, 0.1)]  # (Len ratio, SR), in any order
    >>> round(interpolate_sr(curve, 0.75), 6)
    0.8
    >>> interpolate_sr(curve, 0.2) is None  # faster than the sweep reached: not measured
    True
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from autospeed_rl.config import check_frontier_sweeps
from autospeed_rl.eval import wilson_interval

__all__ = [
    "FrontierPoint",
    "dominating_peers",
    "frontier_markdown",
    "frontier_points",
    "frontier_rows",
    "frontier_verdict",
    "interpolate_sr",
    "write_frontier",
]

#: A peer within this much of AutoSpeed's SR counts as successful as it ...
SR_MARGIN = 0.02
#: ... and one whose Len ratio is lower by more than this counts as faster.
LEN_RATIO_MARGIN = 0.03


@dataclass(frozen=True)
class FrontierPoint:
    """One run of the frontier.

    Attributes:
        name: its row and its run's folder (``<seed dir>/<name>/<method>/``).
        method: what ``recipes/train.py`` trains (``vanilla``, ``constant``, ``autospeed``,
            ``demospeedup``).
        overrides: the ``key=value`` changes to the config that make it.
        family: the line it is drawn on: ``vanilla``, ``constant``, ``autospeed`` (the
            configured point, on both of AutoSpeed's sweeps), ``autospeed_w``,
            ``autospeed_ratios``, ``autospeed_variant`` (``frontier.variants``) or
            ``demospeedup``.
    """

    name: str
    method: str
    overrides: tuple[str, ...]
    family: str


def frontier_points(cfg: DictConfig) -> list[FrontierPoint]:
    """The runs of ``cfg.frontier`` (see :class:`~autospeed_rl.config.FrontierConfig`).

    A sweep value equal to the configured one (``autospeed.w``, ``autospeed.ratios``) is
    the configured point itself, so that nothing is trained twice. Ratio sets are named by
    their smallest and largest ratio and their size (``autospeed_r0.8-3x12``); two sets of
    one name are refused. ``frontier.variants`` adds AutoSpeed under other settings of its
    own, each named ``autospeed_<name>``. Each AutoSpeed point is checked to make a valid run
    first (:func:`~autospeed_rl.config.check_frontier_sweeps`).

    Examples:
        >>> from autospeed_rl.config import make_config
        >>> cfg = make_config("recipes/configs/metaworld_quick.yaml", [
        ...     "frontier.constant_ratios=[2.0]", "frontier.w=[0.0,-1.0]",
        ...     "frontier.ratio_sets=[[1.0,2.0,3.0]]", "frontier.demospeedup=false"])
        >>> [p.name for p in frontier_points(cfg)]
        ['vanilla', 'constant_2', 'autospeed', 'autospeed_w-1', 'autospeed_r1-3x3']
        >>> frontier_points(cfg)[-1].overrides
        ('autospeed.ratios=[1.0,2.0,3.0]',)
    """
    check_frontier_sweeps(cfg)
    frontier = cfg.frontier
    points = [FrontierPoint("vanilla", "vanilla", (), "vanilla")]
    points += [
        FrontierPoint(f"constant_{r:g}", "constant", (f"constant.ratio={float(r)!r}",), "constant")
        for r in frontier.constant_ratios
    ]
    points.append(FrontierPoint("autospeed", "autospeed", (), "autospeed"))
    points += [
        FrontierPoint(
            f"autospeed_w{w:g}", "autospeed", (f"autospeed.w={float(w)!r}",), "autospeed_w"
        )
        for w in frontier.w
        if float(w) != float(cfg.autospeed.w)
    ]
    configured = [float(r) for r in cfg.autospeed.ratios]
    for ratios in frontier.ratio_sets:
        ratios = [float(r) for r in ratios]
        if ratios != configured:
            name = f"autospeed_r{min(ratios):g}-{max(ratios):g}x{len(ratios)}"
            listed = ",".join(repr(r) for r in ratios)
            points.append(
                FrontierPoint(
                    name, "autospeed", (f"autospeed.ratios=[{listed}]",), "autospeed_ratios"
                )
            )
    points += [
        FrontierPoint(f"autospeed_{name}", "autospeed", tuple(overrides), "autospeed_variant")
        for name, overrides in frontier.variants.items()
    ]
    if frontier.demospeedup:
        points.append(FrontierPoint("demospeedup", "demospeedup", (), "demospeedup"))
    names = [p.name for p in points]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(
            f"frontier: two points share the name(s) {repeated}: sweep values that print "
            "alike (ratio sets are named by their smallest, largest and count; w and the "
            "constant ratios by their value), or a variant named as a sweep's point."
        )
    return points


def frontier_rows(
    summaries: Sequence[dict], points: Sequence[FrontierPoint], *, suffix: str = ""
) -> dict[str, dict]:
    """Each point (and the expert) over the training seeds' reports.

    Args:
        summaries: one :func:`~autospeed_rl.report.write_report` summary (results.json) per
            training seed, each evaluated on the same episode seeds.
        points: the frontier's runs.
        suffix: ``""`` for the default controller, ``"_high_gain"`` for the stiffer one.

    Returns:
        ``{name: row}``: ``sr`` (the mean over the seeds, which is the pooled SR since each
        seed plays the same episodes), ``sr_ci`` (Wilson 95% of the pooled episodes),
        ``sr_range`` (over the seeds), ``len`` (the mean of the seeds' Len), ``len_ratio``
        (the mean of the seeds' Len over their vanilla's) and ``len_ratio_range``, both over
        the ``len_seeds`` seeds where the run succeeded at all (NaN if none did), the
        paired counts against each seed's vanilla summed over the seeds (``only_vanilla``,
        ``only_method``, ``both``; not for vanilla and the expert), ``seeds``, ``family``.
    """
    if not summaries:
        raise ValueError("frontier_rows needs at least one seed's summary.")
    pairs_of = "high_gain" if suffix else None
    families = {p.name: p.family for p in points} | {"expert": "expert"}
    rows = {}
    for name, family in families.items():
        methods = [s["methods"].get(f"{name}{suffix}") for s in summaries]
        if any(m is None for m in methods):
            if family == "expert":
                continue  # a simulator without a scripted expert
            raise ValueError(f"a seed's report lacks the run {name + suffix!r}.")
        pairs = [s[pairs_of] if pairs_of else s for s in summaries]
        srs = [m["sr"] for m in methods]
        if name == "vanilla":
            ratios = [1.0] * len(methods)
        else:
            base = [s["methods"][f"vanilla{suffix}"]["len"] for s in summaries]
            ratios = [
                m["len"] / b if b > 0 else math.nan for m, b in zip(methods, base, strict=True)
            ]
        row = {
            "family": family,
            "seeds": len(methods),
            "sr": float(np.mean(srs)),
            "sr_ci": list(
                wilson_interval(
                    sum(m["successes"] for m in methods), sum(m["episodes"] for m in methods)
                )
            ),
            "sr_range": [min(srs), max(srs)],
            # a seed without a success has no Len: the means are over the seeds with one
            "len_seeds": int(np.isfinite(ratios).sum()),
            "len": _nan_stat(np.nanmean, [m["len"] for m in methods]),
            "len_ratio": _nan_stat(np.nanmean, ratios),
            "len_ratio_range": [_nan_stat(np.nanmin, ratios), _nan_stat(np.nanmax, ratios)],
        }
        if name not in ("vanilla", "expert"):
            for key, field in (("only_vanilla", "only_baseline"), ("only_method", "only_method"),
                               ("both", "both")):  # fmt: skip
                row[key] = sum(p["paired"][name][field] for p in pairs)
        rows[name] = row
    return rows


def _nan_stat(statistic, values) -> float:
    """``statistic`` over the finite ``values``; NaN when none is."""
    values = np.asarray(values, dtype=np.float64)
    return float(statistic(values[np.isfinite(values)])) if np.isfinite(values).any() else math.nan


def interpolate_sr(curve: Sequence[tuple[float, float]], len_ratio: float) -> float | None:
    """The SR of a sweep ``[(len_ratio, sr), ...]`` at ``len_ratio``, linear between the
    sweep's two nearest points in Len ratio; None outside the sweep's range (no
    extrapolation) or at a NaN Len ratio."""
    points = sorted((x, y) for x, y in curve if not math.isnan(x))
    if not points or math.isnan(len_ratio) or not points[0][0] <= len_ratio <= points[-1][0]:
        return None
    xs, ys = zip(*points, strict=True)
    return float(np.interp(len_ratio, xs, ys))


def dominating_peers(
    rows: dict[str, dict],
    *,
    against: str = "autospeed",
    sr_margin: float = SR_MARGIN,
    len_ratio_margin: float = LEN_RATIO_MARGIN,
) -> list[str]:
    """The constant and DemoSpeedup points at least as successful as ``against`` (SR
    ``>= its SR - sr_margin``) and faster by more than ``len_ratio_margin`` in Len ratio."""
    target = rows[against]
    return [
        name
        for name, row in rows.items()
        if row["family"] in ("constant", "demospeedup")
        and row["sr"] >= target["sr"] - sr_margin
        and row["len_ratio"] < target["len_ratio"] - len_ratio_margin
    ]


def frontier_verdict(rows: dict[str, dict], *, against: str = "autospeed") -> dict:
    """AutoSpeed's configured point against the peers (see the module's docstring).

    Returns:
        ``dominated_by`` (:func:`dominating_peers`), ``constant_sr_at_autospeed``
        (:func:`interpolate_sr` of the constant sweep with vanilla at Len ratio 1; None when
        AutoSpeed is faster than the whole sweep), ``stage_gain`` (AutoSpeed's SR minus
        that), ``constant_loss`` (vanilla's SR minus that: what playing the policy faster
        costs at AutoSpeed's speed) and ``fastest_constant_within`` (the fastest constant
        point at least as successful as AutoSpeed, :data:`SR_MARGIN` allowed; None if none).
    """
    target = rows[against]
    curve = [
        (r["len_ratio"], r["sr"]) for r in rows.values() if r["family"] in ("vanilla", "constant")
    ]
    at = interpolate_sr(curve, target["len_ratio"])
    keeping = [
        name
        for name, r in rows.items()
        if r["family"] == "constant" and r["sr"] >= target["sr"] - SR_MARGIN
    ]
    return {
        "dominated_by": dominating_peers(rows, against=against),
        "constant_sr_at_autospeed": at,
        "stage_gain": None if at is None else target["sr"] - at,
        "constant_loss": None if at is None else rows["vanilla"]["sr"] - at,
        "fastest_constant_within": min(keeping, key=lambda n: rows[n]["len_ratio"], default=None),
    }


def write_frontier(
    out_dir: str | Path,
    summaries: Sequence[dict],
    points: Sequence[FrontierPoint],
    *,
    controllers: Sequence[str] = ("",),
) -> dict:
    """Writes ``frontier.json``, ``frontier.md`` and ``frontier.png`` (one panel per
    controller: ``""`` the default, ``"_high_gain"``); returns what frontier.json holds:
    ``{controller: {"rows": ..., "verdict": ...}}`` keyed ``default`` / ``high_gain``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = {}
    for suffix in controllers:
        rows = frontier_rows(summaries, points, suffix=suffix)
        result[suffix.lstrip("_") or "default"] = {
            "rows": rows,
            "verdict": frontier_verdict(rows),
        }
    (out_dir / "frontier.json").write_text(json.dumps(result, indent=2))
    (out_dir / "frontier.md").write_text(frontier_markdown(result))
    _plot(out_dir / "frontier.png", result)
    return result


_CONTROLLER_TITLES = {"default": "default controller", "high_gain": "high-gain controller"}


def frontier_markdown(result: dict) -> str:
    """frontier.md: per controller of ``result`` (what :func:`write_frontier` returns), the
    table of its rows from the slowest to the fastest and the verdict in words."""
    seeds = next(iter(result.values()))["rows"]["vanilla"]["seeds"]
    lines = [f"# The speed frontier ({seeds} training seed{'s' if seeds > 1 else ''})", ""]
    for controller, part in result.items():
        rows, verdict = part["rows"], part["verdict"]
        if len(result) > 1:
            lines += [f"## {_CONTROLLER_TITLES[controller]}", ""]
        lines += [
            "| run | SR | SR over seeds | Len | Len ratio | Len ratio over seeds | "
            "paired: only vanilla / only run / both |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, r in sorted(rows.items(), key=lambda item: -item[1]["len_ratio"]):
            paired = (
                f"{r['only_vanilla']} / {r['only_method']} / {r['both']}" if "both" in r else ""
            )
            lines.append(
                f"| {name} | {r['sr']:.2f} [{r['sr_ci'][0]:.2f}, {r['sr_ci'][1]:.2f}] | "
                f"{r['sr_range'][0]:.2f}-{r['sr_range'][1]:.2f} | {r['len']:.1f} | "
                f"{r['len_ratio']:.2f} | {r['len_ratio_range'][0]:.2f}-"
                f"{r['len_ratio_range'][1]:.2f} | {paired} |"
            )
        lines += ["", _verdict_text(rows, verdict), ""]
    lines += [
        "SR: the mean over the training seeds with the Wilson 95% interval of the pooled "
        "episodes; Len: mean steps to success; Len ratio: a run's Len over its seed's vanilla, "
        "the mean over the seeds; paired: counts against vanilla on the shared episode seeds, "
        "summed over the training seeds. Rows from the slowest to the fastest.",
    ]
    return "\n".join(lines) + "\n"


def _verdict_text(rows: dict, verdict: dict) -> str:
    autospeed = rows["autospeed"]
    dominated = verdict["dominated_by"]
    text = [
        f"AutoSpeed as configured: SR {autospeed['sr']:.2f} at Len ratio "
        f"{autospeed['len_ratio']:.2f}. "
        + (
            f"Dominated by {', '.join(dominated)} (SR within {SR_MARGIN} and Len ratio lower by "
            f"more than {LEN_RATIO_MARGIN})."
            if dominated
            else "No constant or DemoSpeedup point dominates it."
        )
    ]
    at = verdict["constant_sr_at_autospeed"]
    if at is None:
        curve = [r["len_ratio"] for r in rows.values() if r["family"] in ("vanilla", "constant")]
        text.append(
            f"Its Len ratio is outside the constant sweep's ({min(curve):.2f} to "
            f"{max(curve):.2f}): the sweep says nothing at its speed."
        )
    else:
        text.append(
            f"The constant sweep at its Len ratio: SR {at:.2f}, against vanilla's "
            f"{rows['vanilla']['sr']:.2f}; AutoSpeed's SR minus the sweep's: "
            f"{verdict['stage_gain']:+.2f}."
        )
    return " ".join(text)


def _plot(path: Path, result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(result), figsize=(6 * len(result), 4.5), squeeze=False)
    for ax, (controller, part) in zip(axes[0], result.items(), strict=True):
        rows = part["rows"]

        def draw(names, style, label, rows=rows, ax=ax):
            names = sorted(names, key=lambda n: rows[n]["len_ratio"])
            if not names:
                return
            x = np.array([rows[n]["len_ratio"] for n in names])
            y = np.array([rows[n]["sr"] for n in names])
            xerr = np.abs(np.array([rows[n]["len_ratio_range"] for n in names]).T - x)
            yerr = np.abs(np.array([rows[n]["sr_ci"] for n in names]).T - y)
            size = 14 if style == "*" else 7
            ax.errorbar(x, y, xerr=xerr, yerr=yerr, fmt=style, ms=size, capsize=3, label=label)

        by_family = {}
        for name, r in rows.items():
            by_family.setdefault(r["family"], []).append(name)
        draw(by_family.get("vanilla", []) + by_family.get("constant", []), "o-", "constant sweep")
        for family, label in (("autospeed_w", "AutoSpeed, w sweep"),
                              ("autospeed_ratios", "AutoSpeed, ratio-set sweep")):  # fmt: skip
            if family in by_family:
                draw(["autospeed", *by_family[family]], "s--", label)
        draw(by_family.get("autospeed_variant", []), "P", "AutoSpeed, other settings")
        draw(["autospeed"], "*", "AutoSpeed as configured")
        draw(by_family.get("demospeedup", []), "D", "DemoSpeedup")
        draw(by_family.get("expert", []), "^", "expert, full speed")
        for name, r in rows.items():
            short = name.replace("autospeed", "AS").replace("constant_", "c")
            ax.annotate(short, (r["len_ratio"], r["sr"]), fontsize=6, rotation=30,
                        xytext=(3, 3), textcoords="offset points")  # fmt: skip
        ax.set_xlabel("Len ratio (run / vanilla; lower is faster)")
        ax.set_ylabel("success rate")
        ax.set_title(_CONTROLLER_TITLES[controller])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
