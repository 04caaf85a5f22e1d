"""Demonstrations on disk: what a write may replace, what a load refuses, one writer per folder."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from launch import run_script
from tensordict import TensorDict

from autospeed_rl.data.storage import (
    episode_ends,
    load_demonstrations,
    reuse_collection,
    write_demonstrations,
)
from autospeed_rl.locks import acquire_folder_lock

ROOT = Path(__file__).resolve().parents[1]


def demonstrations(lengths=(5, 7), seed=0, scale=1.0):
    """Rows of ``len(lengths)`` episodes (obs 3, action 2) and their meta."""
    gen = torch.Generator().manual_seed(seed)
    steps = sum(lengths)
    rows = TensorDict(
        {
            "observation": torch.randn(steps, 3, generator=gen),
            "action": scale * torch.rand(steps, 2, generator=gen),
            "task": torch.zeros(steps, 1, dtype=torch.long),
            "episode": torch.cat([torch.full((n,), e) for e, n in enumerate(lengths)]),
            "step": torch.cat([torch.arange(n) for n in lengths]),
            ("next", "done"): episode_ends(lengths),
        },
        [steps],
    )
    meta = {
        "source": "test",
        "fps": 10,
        "tasks": ["task"],
        "action_kinds": ["absolute", "absolute"],
        "action_low": [0.0, 0.0],
        "action_high": [scale, scale],
    }
    return rows, meta


def test_a_write_replaces_only_a_demonstrations_folder(tmp_path):
    rows, meta = demonstrations()
    other = tmp_path / "photos"
    other.mkdir()
    (other / "keep.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(FileExistsError, match="is not a folder this library wrote"):
        write_demonstrations(rows, meta, other)
    assert [p.name for p in other.iterdir()] == ["keep.jpg"]
    assert [p.name for p in tmp_path.iterdir()] == ["photos"]  # no staging folder left

    data = tmp_path / "data"
    data.mkdir()  # an empty folder is fine
    write_demonstrations(rows, meta, data)
    new_rows, _ = demonstrations(lengths=(4,), seed=1)
    write_demonstrations(new_rows, meta, data)  # a demonstrations folder is replaced
    loaded, loaded_meta = load_demonstrations(data)
    assert loaded_meta["steps"] == 4
    torch.testing.assert_close(loaded["action"], new_rows["action"], rtol=0, atol=0)


def test_a_write_never_replaces_the_working_folder_or_the_source(tmp_path, monkeypatch):
    rows, meta = demonstrations()
    work = tmp_path / "work"
    write_demonstrations(rows, meta, work)  # a demonstrations folder, yet the working one
    monkeypatch.chdir(work)
    for target in (".", work, tmp_path):
        with pytest.raises(ValueError, match="the working folder"):
            write_demonstrations(rows, meta, target)
    monkeypatch.chdir(tmp_path.parent)
    source = tmp_path / "source"
    write_demonstrations(rows, meta, source)
    for target in (source, tmp_path):
        with pytest.raises(ValueError, match=f"the source {source}"):
            write_demonstrations(rows, {**meta, "src": str(source)}, target)
    assert load_demonstrations(source)[1]["steps"] == load_demonstrations(work)[1]["steps"] == 12


def test_a_collection_reuses_warns_or_refuses(tmp_path):
    rows, meta = demonstrations()
    settings = {"tasks": ["reach-v3"], "num_demos": 2, "seed": 0}
    folder = tmp_path / "data"
    assert not reuse_collection(folder, "metaworld", settings)  # absent
    write_demonstrations(rows, {**meta, "source": "metaworld", "settings": settings}, folder)
    assert reuse_collection(folder, "metaworld", settings)
    with pytest.warns(UserWarning, match=r"num_demos 2 -> 5; seed 0 -> 1"):
        assert not reuse_collection(folder, "metaworld", {**settings, "num_demos": 5, "seed": 1})
    imported = tmp_path / "imported"
    write_demonstrations(rows, {**meta, "source": "lerobot"}, imported)
    with pytest.raises(ValueError, match="holds lerobot demonstrations.*data.source=imported"):
        reuse_collection(imported, "metaworld", settings)
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="is not a folder this library wrote"):
        reuse_collection(tmp_path / "notes", "metaworld", settings)


def test_a_setting_added_since_a_collection_is_read_at_its_unrecorded_value(tmp_path):
    rows, meta = demonstrations()
    settings = {"tasks": ["insertion"], "num_demos": 2}  # recorded before "lift" existed
    folder = tmp_path / "data"
    write_demonstrations(rows, {**meta, "source": "aloha", "settings": settings}, folder)
    unrecorded = {"lift": 0.0, "cameras": []}  # "cameras": not a key of these settings
    assert reuse_collection(folder, "aloha", {**settings, "lift": 0.0}, unrecorded=unrecorded)
    with pytest.warns(UserWarning, match=r"lift 0.0 -> 0.01"):
        assert not reuse_collection(
            folder, "aloha", {**settings, "lift": 0.01}, unrecorded=unrecorded
        )
    # without the value a collection lacking the setting is one of other settings
    with pytest.warns(UserWarning, match=r"lift None -> 0.0"):
        assert not reuse_collection(folder, "aloha", {**settings, "lift": 0.0})
    # a recorded value is compared as it is, whatever the unrecorded one
    recorded = tmp_path / "recorded"
    write_demonstrations(
        rows, {**meta, "source": "aloha", "settings": {**settings, "lift": 0.02}}, recorded
    )
    with pytest.warns(UserWarning, match=r"lift 0.02 -> 0.0"):
        assert not reuse_collection(
            recorded, "aloha", {**settings, "lift": 0.0}, unrecorded=unrecorded
        )


def test_the_collector_refuses_imported_data_before_collecting(tmp_path):
    pytest.importorskip("metaworld")
    from autospeed_rl.data import DemoSettings, collect_metaworld

    rows, meta = demonstrations()
    folder = write_demonstrations(rows, {**meta, "source": "act_hdf5"}, tmp_path / "data")
    stamp = (folder / "meta.json").stat().st_mtime_ns
    with pytest.raises(ValueError, match="holds act_hdf5 demonstrations"):
        collect_metaworld(DemoSettings(("reach-v3",), 1, "none", 1.0), folder, progress=False)
    assert (folder / "meta.json").stat().st_mtime_ns == stamp


def test_loading_checks_every_file_and_never_writes_back(tmp_path):
    rows, meta = demonstrations()
    folder = write_demonstrations(rows, meta, tmp_path / "data")
    loaded, _ = load_demonstrations(folder)
    for key in rows.keys(True, True):
        assert torch.equal(loaded[key], rows[key]) and loaded[key].dtype == rows[key].dtype
    action_file = folder / "buffer" / "action.memmap"
    before = action_file.read_bytes()
    loaded["action"][0] += 100  # in memory only
    assert action_file.read_bytes() == before
    assert torch.equal(load_demonstrations(folder)[0]["action"], rows["action"])

    action_file.write_bytes(before[: len(before) // 2])  # truncated
    with pytest.raises(ValueError, match=r"action.memmap: 48 bytes, but its declared shape"):
        load_demonstrations(folder)
    action_file.write_bytes(before)
    described = json.loads((folder / "buffer" / "meta.json").read_text())
    described["observation"]["shape"] = [20, 3]  # the buffer's own metadata edited
    (folder / "buffer" / "meta.json").write_text(json.dumps(described))
    with pytest.raises(ValueError, match=r"observation.memmap: 144 bytes, but .* needs 240"):
        load_demonstrations(folder)
    described["observation"]["shape"] = [3, 12]  # the same bytes, not one row per step
    (folder / "buffer" / "meta.json").write_text(json.dumps(described))
    with pytest.raises(ValueError, match=r"buffer/meta.json: .*shape"):
        load_demonstrations(folder)


def test_a_non_finite_value_is_refused_at_load(tmp_path):
    rows, meta = demonstrations()
    rows["observation"][8, 1] = float("nan")  # episode 1
    folder = write_demonstrations(rows, meta, tmp_path / "data")
    with pytest.raises(ValueError, match=r"'observation' holds a non-finite value \(first at "
                                         r"row 8, episode 1\)"):  # fmt: skip
        load_demonstrations(folder)
    rows, meta = demonstrations()
    rows["pace"] = torch.ones(len(rows))  # a 1-D column, as the collectors record
    rows["pace"][3] = float("inf")
    folder = write_demonstrations(rows, meta, tmp_path / "paced")
    with pytest.raises(ValueError, match=r"'pace' holds a non-finite value \(first at row 3"):
        load_demonstrations(folder)


def test_a_column_name_cannot_reach_outside_the_buffer(tmp_path):
    rows, meta = demonstrations()
    folder = write_demonstrations(rows, meta, tmp_path / "data")
    described = json.loads((folder / "buffer" / "meta.json").read_text())
    described["../../secret"] = described.pop("observation")
    (folder / "buffer" / "meta.json").write_text(json.dumps(described))
    with pytest.raises(ValueError, match=r"'../../secret' is not a column name"):
        load_demonstrations(folder)


def test_a_second_writer_of_a_folder_is_refused(tmp_path):
    folder = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import sys, time
            from autospeed_rl.locks import acquire_folder_lock
            lock = acquire_folder_lock({str(folder)!r}, "the holder")
            print("locked", flush=True)
            time.sleep(60)
        """)],
        stdout=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RuntimeError, match=rf"in use by the holder \(pid {holder.pid}\)"):
            acquire_folder_lock(folder, "a second run")
    finally:
        holder.kill()
        holder.wait()
    acquire_folder_lock(folder, "a second run").close()  # released when its holder died
    # another spelling of the same folder is the same lock
    folder.mkdir()
    (tmp_path / "link").symlink_to(folder)
    first = acquire_folder_lock(folder, "the first")
    with pytest.raises(RuntimeError, match="in use by the first"):
        acquire_folder_lock(tmp_path / "link", "a second")
    with pytest.raises(RuntimeError, match="in use by the first"):
        acquire_folder_lock(tmp_path / "other" / ".." / "run", "a third")
    first.close()


def test_train_py_refuses_a_busy_run_folder_and_stops_on_a_non_finite_loss(tmp_path):
    rows, meta = demonstrations(lengths=(30, 30), scale=1e30)  # finite, but its MSE is not
    data = write_demonstrations(rows, meta, tmp_path / "data")
    out = tmp_path / "out"
    command = [
        ROOT / "recipes" / "train.py",
        "--config", ROOT / "recipes" / "configs" / "metaworld_quick.yaml",
        f"out_dir={out}", f"data.dir={data}", "data.source=imported", "env.name=none",
        "method=vanilla", "train.steps=5", "train.batch_size=8", "progress=false",
    ]  # fmt: skip
    lock = acquire_folder_lock(out / "vanilla", "a test")
    busy = run_script(*command)
    lock.close()
    assert busy.returncode == 1 and "vanilla is in use by a test" in busy.stderr
    result = run_script(*command)
    assert result.returncode == 1
    assert "step 0: the loss terms {'loss_policy': inf} are not finite" in result.stderr
    assert not (out / "vanilla" / "checkpoint.pt").exists()


def test_train_py_resumes_only_the_same_run_and_evaluation_refuses_an_unfinished_one(tmp_path):
    from autospeed_rl.config import make_config
    from autospeed_rl.eval import evaluate_checkpoint

    rows, meta = demonstrations(lengths=(30, 30))
    data = write_demonstrations(rows, meta, tmp_path / "data")
    config = ROOT / "recipes" / "configs" / "metaworld_quick.yaml"
    base = [
        f"out_dir={tmp_path / 'out'}", f"data.dir={data}", "data.source=imported",
        "env.name=none", "method=vanilla", "train.steps=4", "train.batch_size=8",
        "train.checkpoint_every=2", "progress=false",
    ]  # fmt: skip

    def train(*overrides):
        return run_script(ROOT / "recipes" / "train.py", "--config", config, *base, *overrides)

    assert train().returncode == 0
    checkpoint = tmp_path / "out" / "vanilla" / "checkpoint.pt"
    refused = train("train.steps=6", "train.lr=0.5")
    assert refused.returncode == 1
    assert "resuming would change the run: train.lr: 0.0003 -> 0.5" in refused.stderr
    assert torch.load(checkpoint, weights_only=True)["step"] == 4
    assert train("train.steps=6", "train.log_every=1", "eval.episodes=1").returncode == 0
    assert torch.load(checkpoint, weights_only=True)["step"] == 6

    state = torch.load(checkpoint, weights_only=True)
    torch.save({**state, "step": 2}, checkpoint)  # as a run stopped at step 2 leaves it
    cfg = make_config(config, base)
    with pytest.raises(ValueError, match=r"at step 2 of its run's 6: finish the run"):
        evaluate_checkpoint(cfg, checkpoint)
    # a checkpoint of an older version: a message, not a traceback
    torch.save({"step": 2, "policy": state["policy"]}, checkpoint)
    old = train("train.steps=6")
    assert old.returncode == 1 and "Traceback" not in old.stderr
    assert "is not a checkpoint of this version" in old.stderr
