"""docs/tables.py: the README's and docs' tables agree with the committed results files."""

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("docs_tables", ROOT / "docs" / "tables.py")
tables = sys.modules["docs_tables"] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tables)

MAKE_DEMO = "docs/results/frontier/make_demo"


def test_the_committed_tables_agree_with_their_results_files():
    assert tables.stale_files() == {}, "run `python docs/tables.py` and commit what it writes"


@pytest.fixture
def copy_root(tmp_path):
    """The pages with tables and the results files, copied where a test may edit them."""
    for page, _ in tables.TABLES.values():
        (tmp_path / page).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / page, tmp_path / page)
    shutil.copytree(ROOT / tables.RESULTS, tmp_path / tables.RESULTS)
    return tmp_path


def _headline(root: Path) -> str:
    text = (root / "README.md").read_text()
    return text.split("<!-- table: headline -->\n", 1)[1].split("<!-- /table -->", 1)[0]


def test_an_edited_figure_is_found_and_written_back(copy_root, capsys):
    readme = copy_root / "README.md"
    original = readme.read_text()
    row = next(
        line for line in _headline(copy_root).splitlines() if line.startswith("| [make demo")
    )
    cells = row.split("|")
    cells[6] = " 0.11 "  # AutoSpeed's Len ratio
    readme.write_text(original.replace(row, "|".join(cells)))
    assert tables.main(["--check", "--root", str(copy_root)]) == 1
    assert "stale: README.md" in capsys.readouterr().out
    assert tables.main(["--root", str(copy_root)]) == 0
    assert readme.read_text() == original
    assert tables.main(["--check", "--root", str(copy_root)]) == 0


def test_a_changed_results_file_reaches_the_table_and_its_markdown(copy_root):
    path = copy_root / MAKE_DEMO / "frontier.json"
    result = json.loads(path.read_text())
    result["default"]["rows"][tables.HEADLINE[0].autospeed]["len_ratio"] = 0.4444
    path.write_text(json.dumps(result))
    stale = tables.stale_files(copy_root)
    assert set(stale) == {copy_root / "README.md", copy_root / MAKE_DEMO / "frontier.md"}
    row = next(
        line
        for line in stale[copy_root / "README.md"].splitlines()
        if line.startswith("| [make demo")
    )
    assert "| 0.44 (" in row


def test_best_peer_is_the_fastest_peer_that_keeps_autospeeds_success():
    rows = {
        name: {"family": family, "sr": sr, "len_ratio": len_ratio}
        for name, (family, sr, len_ratio) in {
            "vanilla": ("vanilla", 0.90, 1.0),
            "autospeed": ("autospeed", 0.95, 0.5),
            "autospeed_w-1": ("autospeed_w", 1.00, 0.3),  # AutoSpeed's own sweep: no peer
            "constant_2": ("constant", 0.94, 0.5),  # within 0.02
            "constant_3": ("constant", 0.935, 0.4),  # within 0.02, faster
            "constant_4": ("constant", 0.80, 0.3),  # faster, loses success
            "demospeedup": ("demospeedup", 0.99, 0.45),
        }.items()
    }
    assert tables.best_peer(rows) == "constant_3"
    losing = {k: v for k, v in rows.items() if k not in ("constant_2", "constant_3", "demospeedup")}
    assert tables.best_peer(losing) == "constant_4"  # none keeps it: the most successful
    assert tables.best_peer({k: rows[k] for k in ("vanilla", "autospeed")}) is None


def _method(successes, episodes, length):
    return {"sr": successes / episodes, "successes": successes, "episodes": episodes, "len": length}


def test_a_compare_report_becomes_rows_of_each_controller(tmp_path):
    report = {
        "methods": {
            "vanilla": _method(9, 10, 200.0),
            "autospeed": _method(10, 10, 120.0),
            "vanilla_high_gain": _method(5, 10, 180.0),
            "autospeed_high_gain": _method(8, 10, 90.0),
            "constant": _method(7, 10, 100.0),
            "constant_high_gain": _method(2, 10, 95.0),
            "expert": _method(10, 10, 80.0),
            "expert_high_gain": _method(10, 10, 72.0),
        },
        "paired": {
            "autospeed": {"only_baseline": 0, "only_method": 1, "both": 9},
            "constant": {"only_baseline": 2, "only_method": 0, "both": 7},
        },
        "high_gain": {
            "paired": {
                "autospeed": {"only_baseline": 1, "only_method": 4, "both": 4},
                "constant": {"only_baseline": 4, "only_method": 1, "both": 1},
            }
        },
        "config": {"constant": {"ratio": 2.0}},
    }
    path = tmp_path / "results.json"
    path.write_text(json.dumps(report))
    rows = tables.result_rows(path)
    assert rows["autospeed"]["len_ratio"] == pytest.approx(120.0 / 200.0)
    assert rows["expert"]["len_ratio"] == pytest.approx(80.0 / 200.0)
    assert (rows["autospeed"]["only_vanilla"], rows["autospeed"]["both"]) == (0, 9)
    assert rows["constant_2"]["family"] == "constant" and "constant" not in rows
    assert rows["constant_2"]["len_ratio"] == pytest.approx(100.0 / 200.0)
    assert tables.best_peer(rows) == "constant_2"  # none keeps 1.00: the most successful
    high = tables.result_rows(path, "high_gain")
    assert high["autospeed"]["sr"] == 0.8
    assert high["autospeed"]["len_ratio"] == pytest.approx(90.0 / 180.0)
    assert high["autospeed"]["only_method"] == 4


def test_the_readmes_python_example_runs():
    blocks = (ROOT / "README.md").read_text().split("```python\n")[1:]
    assert blocks, "the README's example is a ```python block"
    for block in blocks:
        namespace = {}
        exec(compile(block.split("\n```", 1)[0], "README.md", "exec"), namespace)
        losses = namespace["losses"]
        assert losses["loss_policy"].isfinite() and losses["loss_ratio"].isfinite()
        assert namespace["policy"].parameters().__next__().grad is not None  # it backpropagated
