"""The tables of README.md and docs/, written from the results files under docs/results/.

    python docs/tables.py          # rewrite every stale table in place
    python docs/tables.py --check  # exit 1 naming every stale file, change nothing

A table lives in its page between ``<!-- table: NAME -->`` and ``<!-- /table -->``; what is
between the two markers is this script's, so an edited figure there is written back. The
results files are what the recipes wrote: a ``frontier.json`` of ``recipes/frontier.py`` or
a ``results.json`` of ``recipes/compare.py``. Each committed ``frontier.md`` is checked
against its ``frontier.json`` too (``autospeed_rl.frontier.frontier_markdown``).
``tests/test_docs.py`` runs the check, so a table cannot drift from its file.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from autospeed_rl.frontier import SR_MARGIN, FrontierPoint, frontier_markdown, frontier_rows

ROOT = Path(__file__).resolve().parent.parent
RESULTS = "docs/results"
PEER_FAMILIES = ("constant", "demospeedup")


@dataclass(frozen=True)
class Benchmark:
    """One row of the headline table.

    Attributes:
        name: the row's label.
        page: the page (from the repository's root) that tells its story and its commands.
        results: its results file under ``docs/results/`` (a frontier.json or a compare
            results.json); None while no run of it has kept one.
        autospeed: the row of the results that is AutoSpeed as committed.
        controller: ``default`` or ``high_gain`` (ALOHA's stiffer controller).
    """

    name: str
    page: str
    results: str | None
    autospeed: str = "autospeed"
    controller: str = "default"


HEADLINE = (
    Benchmark(
        "make demo's 4 Meta-World tasks, MLP head",
        "docs/frontier.md#make-demos-setup-nothing-there-costs-success",
        "frontier/make_demo/frontier.json",
        autospeed="autospeed_allow_r4",  # the config's setting since that frontier ran
    ),
    Benchmark(
        "MT10, MLP head",
        "docs/frontier.md#mt10-three-training-seeds",
        "frontier/mt10_seeds012/frontier.json",
    ),
    Benchmark(
        "MT50 less 3 (47 tasks), MLP head",
        "docs/metaworld.md#mt50",
        "mt50/seeds01/frontier.json",
    ),
    Benchmark(
        "door-lock (Meta-World, outside make demo's set)",
        "docs/frontier.md#door-lock-where-speed-costs-success",
        "frontier/door_lock/frontier.json",
        autospeed="autospeed_allow_r4",  # make demo's config, the task changed
    ),
    Benchmark(
        "ALOHA Transfer Cube, ACT",
        "docs/frontier.md#aloha-transfer-cube-nothing-there-costs-success-up-to-4x-seed-0",
        "frontier/transfer_cube/frontier.json",
    ),
    Benchmark(
        "ALOHA Transfer Cube, ACT, high-gain controller",
        "docs/frontier.md#aloha-transfer-cube-nothing-there-costs-success-up-to-4x-seed-0",
        "frontier/transfer_cube/frontier.json",
        controller="high_gain",
    ),
    Benchmark(
        "ALOHA Insertion, ACT",
        "docs/frontier.md#aloha-insertion-where-speed-costs-success-three-seeds",
        "frontier/insertion_seeds012/frontier.json",
    ),
    Benchmark(
        "ALOHA Insertion, ACT, high-gain controller",
        "docs/frontier.md#aloha-insertion-where-speed-costs-success-three-seeds",
        "frontier/insertion_seeds012/frontier.json",
        controller="high_gain",
    ),
    Benchmark(
        "make demo's 4 Meta-World tasks from pixels, MLP head",
        "docs/cameras.md",
        "metaworld_pixels/results.json",
    ),
)


def result_rows(path: Path, controller: str = "default") -> dict[str, dict]:
    """The frontier rows (``autospeed_rl.frontier.frontier_rows``) of a results file, for
    ``controller``: a frontier.json holds them; a compare results.json is one seed's report,
    made into rows here (each method its own point)."""
    result = json.loads(path.read_text())
    if "methods" not in result:  # frontier.json: {controller: {"rows", "verdict"}}
        if controller not in result:
            raise KeyError(f"{path}: no controller {controller!r}; it has {sorted(result)}.")
        return result[controller]["rows"]
    suffix = "" if controller == "default" else f"_{controller}"
    names = [m for m in result["methods"] if not m.endswith("_high_gain") and m != "expert"]
    points = [FrontierPoint(n, n, (), n) for n in names]  # each family its own method
    rows = frontier_rows([result], points, suffix=suffix)
    if "constant" in rows:  # named by its ratio, as the frontier's constant points are
        rows[f"constant_{result['config']['constant']['ratio']:g}"] = rows.pop("constant")
    return rows


def best_peer(rows: dict[str, dict], against: str = "autospeed") -> str | None:
    """The peer (a constant speed-up or DemoSpeedup) a user would pick over ``against``:
    the fastest one as successful as it (SR within ``SR_MARGIN``), else the most successful
    one; None when no peer was run."""
    peers = [name for name, row in rows.items() if row["family"] in PEER_FAMILIES]
    keeping = [n for n in peers if rows[n]["sr"] >= rows[against]["sr"] - SR_MARGIN]
    if keeping:
        return min(keeping, key=lambda n: rows[n]["len_ratio"])
    return max(peers, key=lambda n: rows[n]["sr"], default=None)


def _sr(row: dict) -> str:
    low, high = row["sr_ci"]
    text = f"{row['sr']:.2f} [{low:.2f}, {high:.2f}]"
    if row["seeds"] > 1:
        text += f", seeds {row['sr_range'][0]:.2f}-{row['sr_range'][1]:.2f}"
    return text


def _len_ratio(row: dict) -> str:
    if math.isnan(row["len_ratio"]):
        return "no success"
    text = f"{row['len_ratio']:.2f}"
    if row["seeds"] > 1:
        text += f" ({row['len_ratio_range'][0]:.2f}-{row['len_ratio_range'][1]:.2f})"
    return text


def _peer_name(name: str) -> str:
    return f"constant {name.removeprefix('constant_')}x" if name.startswith("constant_") else name


def headline_table(root: Path = ROOT, benchmarks=HEADLINE) -> str:
    """The headline: per benchmark, vanilla, AutoSpeed as committed, the best peer and the
    expert at full speed; SR with its Wilson 95% interval over the pooled episodes (and the
    range over the training seeds), Len ratio against vanilla (and its range)."""
    lines = [
        "| benchmark | seeds | vanilla SR | vanilla Len | AutoSpeed SR | AutoSpeed Len ratio "
        "| best peer: SR, Len ratio | expert: SR, Len ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for bench in benchmarks:
        link = f"[{bench.name}]({bench.page})"
        if bench.results is None:
            lines.append(f"| {link} | | no results file yet: see its page | | | | | |")
            continue
        rows = result_rows(root / RESULTS / bench.results, bench.controller)
        vanilla, autospeed = rows["vanilla"], rows[bench.autospeed]
        peer = best_peer(rows, bench.autospeed)
        peer_text = (
            "not run"
            if peer is None
            else f"{_peer_name(peer)}: {rows[peer]['sr']:.2f}, {_len_ratio(rows[peer])}"
        )
        expert = rows.get("expert")
        expert_text = "none" if expert is None else f"{expert['sr']:.2f}, {_len_ratio(expert)}"
        lines.append(
            f"| {link} | {vanilla['seeds']} | {_sr(vanilla)} | {vanilla['len']:.1f} | "
            f"{_sr(autospeed)} | {_len_ratio(autospeed)} | {peer_text} | {expert_text} |"
        )
    return "\n".join(lines)


#: Each table block's page (from the repository's root) and what writes it.
TABLES = {"headline": ("README.md", headline_table)}

_BLOCK = re.compile(r"(<!-- table: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)


def _with_tables(text: str, root: Path) -> str:
    def fill(match: re.Match) -> str:
        name = match["name"]
        if name not in TABLES:
            raise KeyError(f"a table block names {name!r}; the tables are {sorted(TABLES)}.")
        return match[1] + TABLES[name][1](root) + "\n" + match[4]

    return _BLOCK.sub(fill, text)


def stale_files(root: Path = ROOT) -> dict[Path, str]:
    """``{path: the text it should have}`` for every page whose table blocks, and every
    ``frontier.md`` whose table, disagree with the results files."""
    stale = {}
    for page in sorted({page for page, _ in TABLES.values()}):
        path = root / page
        text = path.read_text()
        expected = _with_tables(text, root)
        if expected != text:
            stale[path] = expected
    for table in sorted((root / RESULTS).rglob("frontier.json")):
        result = json.loads(table.read_text())
        expected = frontier_markdown(result)
        markdown = table.with_name("frontier.md")
        if not markdown.exists() or markdown.read_text() != expected:
            stale[markdown] = expected
    return stale


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="report stale files, change none")
    parser.add_argument("--root", type=Path, default=ROOT, help="the repository's root")
    args = parser.parse_args(argv)
    stale = stale_files(args.root)
    for path, text in stale.items():
        if args.check:
            print(f"stale: {path.relative_to(args.root)}")
        else:
            path.write_text(text)
            print(f"wrote: {path.relative_to(args.root)}")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
