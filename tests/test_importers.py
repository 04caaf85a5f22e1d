"""Importers: LeRobot v3.0 / v2.1 folders and ACT HDF5 episodes written here, then imported."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from launch import run_script

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
h5py = pytest.importorskip("h5py")

from autospeed_rl.data import load_demonstrations  # noqa: E402
from autospeed_rl.data.act_hdf5 import import_act_hdf5  # noqa: E402
from autospeed_rl.data.importing import ImportSettings  # noqa: E402
from autospeed_rl.data.lerobot import export_lerobot, import_lerobot  # noqa: E402
from autospeed_rl.data.robomimic_hdf5 import import_robomimic_hdf5  # noqa: E402
from autospeed_rl.data.video import resize_frames, write_video  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
QUICK_CONFIG = ROOT / "recipes/configs/metaworld_quick.yaml"
STATE, ENV_STATE, ACTION = 6, 3, 4
DECLARED = ImportSettings(action_kinds="absolute")


def make_episodes(lengths, seed=0):
    """Smooth random episodes: (state [L, 6], env state [L, 3], action [L, 4], task)."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i, length in enumerate(lengths):
        t = np.arange(length)[:, None]
        phase = rng.uniform(0, 2 * np.pi, size=(1, STATE + ENV_STATE + ACTION))
        signal = np.sin(2 * np.pi * t / 40 + phase).astype(np.float32)
        episodes.append((signal[:, :STATE], signal[:, STATE:-ACTION], signal[:, -ACTION:], i % 2))
    return episodes


def list_column(values):
    # HF datasets store a Sequence feature as a variable-size list column
    return pa.array(list(values.astype(np.float32)), type=pa.list_(pa.float32()))


def synthetic_frames(length, seed, size=(48, 64)):
    """Smooth frames ``[L, 3, h, w]`` uint8 whose brightness steps by 3 a frame (each frame
    its own), on a soft pattern of its episode."""
    y, x = np.mgrid[0 : size[0], 0 : size[1]]
    pattern = 15 * np.sin(2 * np.pi * (x / size[1] + y / size[0] + seed / 7))
    levels = 20 + 3 * np.arange(length)[:, None, None, None] + 10 * np.arange(3)[:, None, None]
    return np.clip(levels + pattern, 0, 255).round().astype(np.uint8)


def encode(path, frames, fps, codec="libsvtav1"):
    """Frames ``[T, 3, h, w]`` into a video, as LeRobot's encoder writes it (a key frame
    every 2 frames)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_video(path, frames, fps, codec=codec, options={"crf": "20", "g": "2"})


def write_lerobot_v3(root, episodes, *, files=2, fps=30, stats=True, videos=False):
    """A LeRobot v3.0 folder with the real layout, episodes spread over ``files`` data files;
    with ``videos``, the camera ``observation.images.top`` as one video per data file (its
    episodes' :func:`synthetic_frames`, one after the other)."""
    root.mkdir(parents=True)
    features = {
        "observation.state": {"dtype": "float32", "shape": [STATE], "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": [ENV_STATE]},
        "observation.images.top": {"dtype": "video", "shape": [48, 64, 3]},
        "action": {"dtype": "float32", "shape": [ACTION], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1]},
        "frame_index": {"dtype": "int64", "shape": [1]},
        "episode_index": {"dtype": "int64", "shape": [1]},
        "index": {"dtype": "int64", "shape": [1]},
        "task_index": {"dtype": "int64", "shape": [1]},
    }
    info = {
        "codebase_version": "v3.0",
        "robot_type": "test",
        "total_episodes": len(episodes),
        "total_frames": sum(len(e[2]) for e in episodes),
        "fps": fps,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    }
    (root / "meta").mkdir()
    (root / "meta/info.json").write_text(json.dumps(info))
    index, records = 0, []
    groups = np.array_split(np.arange(len(episodes)), files)
    for file_index, group in enumerate(groups):
        columns = {name: [] for name in ("state", "env", "action", "frame", "episode", "task")}
        in_file = 0  # frames of the video before this episode's
        for e in group:
            state, env, action, task = episodes[e]
            length = len(action)
            if videos:
                records_video = {
                    "videos/observation.images.top/chunk_index": 0,
                    "videos/observation.images.top/file_index": file_index,
                    "videos/observation.images.top/from_timestamp": in_file / fps,
                    "videos/observation.images.top/to_timestamp": (in_file + length) / fps,
                }
                in_file += length
            columns["state"].append(state)
            columns["env"].append(env)
            columns["action"].append(action)
            columns["frame"].append(np.arange(length))
            columns["episode"].append(np.full(length, e))
            columns["task"].append(np.full(length, task))
            records.append(
                {
                    "episode_index": int(e),
                    "tasks": [["pick the cube", "open the drawer"][task]],
                    "length": length,
                    "data/chunk_index": 0,
                    "data/file_index": file_index,
                    "dataset_from_index": index,
                    "dataset_to_index": index + length,
                    **(records_video if videos else {}),
                }
            )
            index += length
        joined = {k: np.concatenate(v) for k, v in columns.items()}
        # rows shuffled within the file: the importer must order frames itself
        order = np.random.default_rng(file_index).permutation(len(joined["frame"]))
        table = pa.table(
            {
                "observation.state": list_column(joined["state"][order]),
                "observation.environment_state": list_column(joined["env"][order]),
                "action": list_column(joined["action"][order]),
                "timestamp": pa.array(joined["frame"][order] / fps, pa.float32()),
                "frame_index": pa.array(joined["frame"][order]),
                "episode_index": pa.array(joined["episode"][order]),
                "task_index": pa.array(joined["task"][order]),
            }
        )
        path = root / f"data/chunk-000/file-{file_index:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        if videos:
            frames = np.concatenate([synthetic_frames(len(episodes[e][2]), e) for e in group])
            video = f"videos/observation.images.top/chunk-000/file-{file_index:03d}.mp4"
            encode(root / video, frames, fps)
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(records), root / "meta/episodes/chunk-000/file-000.parquet")
    # pandas keeps LeRobot's task strings as the table index: "__index_level_0__"
    pq.write_table(
        pa.table({"task_index": [1, 0], "__index_level_0__": ["open the drawer", "pick the cube"]}),
        root / "meta/tasks.parquet",
    )
    if stats:
        actions = np.concatenate([e[2] for e in episodes])
        stats_json = {"action": {"min": (actions.min(0) - 1).tolist(), "max": [5.0] * ACTION}}
        (root / "meta/stats.json").write_text(json.dumps(stats_json))
    return root


def write_lerobot_v21(root, episodes, fps=10, videos=False):
    """The v2.1 layout: JSON-lines metadata and one data file (and, with ``videos``, one
    video of the camera ``observation.images.top``) per episode."""
    (root / "meta").mkdir(parents=True)
    features = {
        "observation.state": {"dtype": "float32", "shape": [STATE]},
        "action": {"dtype": "float32", "shape": [ACTION]},
        "observation.images.top": {"dtype": "video", "shape": [48, 64, 3]},
    }
    info = {"codebase_version": "v2.1", "fps": fps, "features": features, "chunks_size": 1000}
    info["video_path"] = (
        "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    )
    (root / "meta/info.json").write_text(json.dumps(info))
    lines = []
    for e, (state, _, action, task) in enumerate(episodes):
        length = len(action)
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        table = pa.table(
            {
                "observation.state": list_column(state),
                "action": list_column(action),
                "frame_index": pa.array(np.arange(length)),
                "timestamp": pa.array(np.arange(length) / fps, pa.float32()),
                "episode_index": pa.array(np.full(length, e)),
                "task_index": pa.array(np.full(length, task)),
            }
        )
        pq.write_table(table, path)
        if videos:
            video = f"videos/chunk-000/observation.images.top/episode_{e:06d}.mp4"
            encode(root / video, synthetic_frames(length, e), fps)
        lines.append(json.dumps({"episode_index": e, "tasks": ["t"], "length": length}))
    (root / "meta/episodes.jsonl").write_text("\n".join(lines))
    tasks = [{"task_index": 0, "task": "pick the cube"}, {"task_index": 1, "task": "open"}]
    (root / "meta/tasks.jsonl").write_text("\n".join(json.dumps(t) for t in tasks))
    return root


def write_act_hdf5(root, episodes, *, images=True):
    root.mkdir(parents=True)
    for e, (state, env, action, _) in enumerate(episodes):
        with h5py.File(root / f"episode_{e}.hdf5", "w") as f:
            f.attrs["sim"] = True
            f["action"] = action
            f["observations/qpos"] = state
            f["observations/qvel"] = env
            if images:
                f["observations/images/top"] = np.zeros((len(action), 8, 8, 3), np.uint8)
    return root


def assert_rows_match(rows, episodes, observation, task_ids=None):
    for e, episode in enumerate(episodes):
        mask = rows["episode"] == e
        np.testing.assert_array_equal(rows["observation"][mask].numpy(), observation(episode))
        np.testing.assert_array_equal(rows["action"][mask].numpy(), episode[2])
        length = len(episode[2])
        assert rows["step"][mask].tolist() == list(range(length))
        done = rows["next", "done"][mask][:, 0]
        assert done[-1] and not done[:-1].any()
        if task_ids is not None:
            assert rows["task"][mask].unique().tolist() == [task_ids[episode[3]]]


def test_lerobot_v3_import(tmp_path):
    episodes = make_episodes([40, 37, 45, 52])
    src = write_lerobot_v3(tmp_path / "lerobot", episodes)
    with pytest.warns(UserWarning, match="assuming every one of the 4 action dims is 'absolute'"):
        out = import_lerobot(
            src,
            tmp_path / "data",
            observation_columns=["observation.state", "observation.environment_state"],
        )
    rows, meta = load_demonstrations(out)
    # task_index 0 is "pick the cube", whatever order tasks.parquet lists them in
    assert meta["tasks"] == ["pick the cube", "open the drawer"]
    assert_rows_match(
        rows, episodes, lambda e: np.concatenate([e[0], e[1]], axis=1), task_ids=[0, 1]
    )
    assert (meta["episodes"], meta["steps"], meta["fps"]) == (4, 174, 30)
    assert (meta["obs_dim"], meta["action_dim"]) == (9, 4)
    assert meta["action_kinds"] == ["absolute"] * 4 and meta["action_kinds_assumed"]
    assert meta["delta_dims"] == [] and meta["action_bounds_from"] == "stats"
    actions = np.concatenate([e[2] for e in episodes])
    np.testing.assert_allclose(meta["action_low"], actions.min(0) - 1, rtol=1e-6)
    assert meta["action_high"] == [5.0] * 4
    assert meta["skipped_features"] == ["observation.images.top"]


def test_lerobot_v21_import_declared_kinds_and_data_bounds(tmp_path):
    episodes = make_episodes([34, 37])
    src = write_lerobot_v21(tmp_path / "v21", episodes)
    settings = ImportSettings(action_kinds=("delta", "delta", "delta", "absolute"))
    rows, meta = load_demonstrations(import_lerobot(src, tmp_path / "data", settings))
    assert_rows_match(rows, episodes, lambda e: e[0], task_ids=[0, 1])
    assert meta["delta_dims"] == [0, 1, 2] and not meta["action_kinds_assumed"]
    assert meta["codebase_version"] == "v2.1" and meta["fps"] == 10
    actions = np.concatenate([e[2] for e in episodes])
    assert meta["action_bounds_from"] == "data"
    np.testing.assert_allclose(meta["action_low"], actions.min(0), rtol=1e-6)
    np.testing.assert_allclose(meta["action_high"], actions.max(0), rtol=1e-6)


def test_act_hdf5_import_in_episode_order(tmp_path):
    episodes = make_episodes([35] * 3 + [36] * 9)  # episode_10 and _11 sort after episode_9
    src = write_act_hdf5(tmp_path / "sim_transfer_cube", episodes)
    rows, meta = load_demonstrations(import_act_hdf5(src, tmp_path / "data", DECLARED))
    assert_rows_match(rows, episodes, lambda e: np.concatenate([e[0], e[1]], axis=1))
    assert meta["tasks"] == ["sim_transfer_cube"] and meta["fps"] == 50.0
    assert rows["task"].unique().tolist() == [0]
    assert [c["name"] for c in meta["observation_columns"]] == [
        "observations/qpos",
        "observations/qvel",
    ]


def robomimic_images(length, seed):
    """``[L, 8, 10, 3]`` uint8 images as robomimic stores them (channels last), each pixel
    its own value."""
    return (np.arange(length * 8 * 10 * 3).reshape(length, 8, 10, 3) * 7 + seed) % 251


def write_robomimic(path, episodes, *, instruction=None, demo_numbers=None):
    """A robomimic / LIBERO file: ``/data/demo_<i>`` with actions, obs/joint_states (the
    state), obs/gripper_states (the env state) and obs/agentview_rgb images."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if instruction is not None:  # LIBERO's problem_info: a JSON string
            data.attrs["problem_info"] = json.dumps({"language_instruction": instruction})
        for number, (state, env, action, _) in zip(
            demo_numbers or range(len(episodes)), episodes, strict=True
        ):
            demo = data.create_group(f"demo_{number}")
            demo["actions"] = action
            demo["obs/joint_states"] = state
            demo["obs/gripper_states"] = env
            demo["obs/agentview_rgb"] = robomimic_images(len(action), number).astype(np.uint8)
            demo["states"] = np.zeros((len(action), 5))
        f["mask/train"] = np.array([b"demo_0"])  # a filter key, not read
    return path


def test_robomimic_import_a_task_per_file_in_demo_order(tmp_path):
    first = [(*e[:3], 0) for e in make_episodes([35] * 3 + [36] * 9)]
    second = [(*e[:3], 1) for e in make_episodes([38, 39], seed=1)]
    # written out of order: demo_10 and demo_11 sort after demo_9, and demo_2 before them
    order = [10, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 11]
    write_robomimic(
        tmp_path / "libero/A_SCENE1_put_the_bowl_demo.hdf5",
        [first[i] for i in order],
        instruction="put the bowl on the plate",
        demo_numbers=order,
    )
    write_robomimic(tmp_path / "libero/B_SCENE2_open_the_drawer_demo.hdf5", second)
    settings = ImportSettings(action_kinds=("delta", "delta", "delta", "absolute"))
    out = import_robomimic_hdf5(
        tmp_path / "libero",
        tmp_path / "data",
        settings,
        observation_keys=["joint_states", "gripper_states"],
        cameras=["agentview_rgb"],
    )
    rows, meta = load_demonstrations(out)
    episodes = first + second
    assert_rows_match(
        rows, episodes, lambda e: np.concatenate([e[0], e[1]], axis=1), task_ids=[0, 1]
    )
    assert meta["tasks"] == ["put the bowl on the plate", "B_SCENE2_open_the_drawer"]
    assert meta["fps"] == 20.0 and meta["delta_dims"] == [0, 1, 2]
    assert [(c["name"], c["dim"]) for c in meta["observation_columns"]] == [
        ("obs/joint_states", STATE),
        ("obs/gripper_states", ENV_STATE),
    ]
    assert meta["cameras"] == {"agentview_rgb": [8, 10]}
    # the frames are the stored images, channels first, episode by episode in demo order
    numbers = list(range(12)) + [0, 1]
    for e, number in enumerate(numbers):
        frames = rows["pixels", "agentview_rgb"][rows["episode"] == e].numpy()
        stored = robomimic_images(len(episodes[e][2]), number).astype(np.uint8)
        np.testing.assert_array_equal(frames, stored.transpose(0, 3, 1, 2))


def test_robomimic_import_of_one_file_resized(tmp_path):
    episodes = make_episodes([40, 41])
    src = write_robomimic(tmp_path / "pick_place_demo.hdf5", episodes)
    out = import_robomimic_hdf5(
        src,
        tmp_path / "data",
        DECLARED,
        observation_keys=["gripper_states"],
        cameras=["agentview_rgb"],
        image_size=(4, 5),
        fps=10.0,
    )
    rows, meta = load_demonstrations(out)
    assert_rows_match(rows, episodes, lambda e: e[1])
    assert meta["tasks"] == ["pick_place"] and meta["fps"] == 10.0
    assert meta["cameras"] == {"agentview_rgb": [4, 5]}
    for e in range(2):  # the stored images, channels first, then resized (8 x 10 to 4 x 5)
        stored = robomimic_images(len(episodes[e][2]), e).astype(np.uint8)
        expected = resize_frames(stored.transpose(0, 3, 1, 2), (4, 5))
        frames = rows["pixels", "agentview_rgb"][rows["episode"] == e].numpy()
        np.testing.assert_array_equal(frames, expected)


def test_robomimic_tasks_are_named_by_the_files_attributes(tmp_path):
    episodes = make_episodes([40])
    libero = write_robomimic(tmp_path / "a/KITCHEN_SCENE1_x_demo.hdf5", episodes)
    robomimic = write_robomimic(tmp_path / "a/low_dim_v141.hdf5", episodes)
    with h5py.File(libero, "a") as f:  # attributes as bytes, as some writers store them
        f["data"].attrs["problem_info"] = json.dumps({"language_instruction": "open it"}).encode()
    with h5py.File(robomimic, "a") as f:
        f["data"].attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1})
    out = import_robomimic_hdf5(
        tmp_path / "a", tmp_path / "data", DECLARED, observation_keys=["joint_states"]
    )
    _, meta = load_demonstrations(out)
    assert meta["tasks"] == ["open it", "Lift"]
    assert meta["task_files"] == ["KITCHEN_SCENE1_x_demo.hdf5", "low_dim_v141.hdf5"]
    # robomimic's image file of the same demonstrations is the same task: refused
    write_robomimic(tmp_path / "a/image_v141.hdf5", episodes)
    with h5py.File(tmp_path / "a/image_v141.hdf5", "a") as f:
        f["data"].attrs["env_args"] = json.dumps({"env_name": "Lift"})
    with pytest.raises(ValueError, match=r"low_dim_v141.hdf5: its task 'Lift' is image_v141"):
        import_robomimic_hdf5(
            tmp_path / "a", tmp_path / "again", DECLARED, observation_keys=["joint_states"]
        )
    with h5py.File(libero, "a") as f:
        f["data"].attrs["problem_info"] = "not json"
    with pytest.raises(ValueError, match=r"_demo.hdf5: /data's problem_info is not a JSON object"):
        import_robomimic_hdf5(
            libero, tmp_path / "again", DECLARED, observation_keys=["joint_states"]
        )
    assert_nothing_written(tmp_path / "again")


def test_robomimic_errors_name_the_file_and_the_dataset(tmp_path):
    keys = ["joint_states", "gripper_states"]
    src = write_robomimic(tmp_path / "task_demo.hdf5", make_episodes([40, 40]))
    out = tmp_path / "data"
    with pytest.raises(ValueError, match=r"task_demo.hdf5: no /data/demo_0/obs/eef_pos dataset"):
        import_robomimic_hdf5(src, out, DECLARED, observation_keys=["eef_pos"])
    with pytest.raises(ValueError, match=r"observation_keys must name at least one"):
        import_robomimic_hdf5(src, out, DECLARED, observation_keys=[])
    with pytest.raises(ValueError, match=r"/data/demo_0/obs/states must be uint8 images"):
        with h5py.File(src, "a") as f:
            f["data/demo_0/obs/states"] = np.zeros((40, 8, 8, 3), np.float32)
        import_robomimic_hdf5(src, out, DECLARED, observation_keys=keys, cameras=["states"])
    with h5py.File(src, "a") as f:
        del f["data/demo_1/obs/gripper_states"]
        f["data/demo_1/obs/gripper_states"] = np.zeros((37, 3))
    with pytest.raises(ValueError, match=r"/data/demo_1/actions has 40 steps but "):
        import_robomimic_hdf5(src, out, DECLARED, observation_keys=keys)
    with h5py.File(src, "a") as f:
        del f["data/demo_1/obs/gripper_states"]
        f["data/demo_1/obs/gripper_states"] = np.zeros((40, 3))
        f["data/demo_1/obs/gripper_states"][5, 1] = np.inf
    with pytest.raises(
        ValueError, match=r"/data/demo_1/obs/gripper_states holds 1 non-finite value.* step 5"
    ):
        import_robomimic_hdf5(src, out, DECLARED, observation_keys=keys)
    with pytest.raises(
        ValueError, match=r"no /data/demo_0/obs/wrist_rgb dataset \(/data/demo_0/obs"
    ):
        import_robomimic_hdf5(src, out, DECLARED, observation_keys=keys, cameras=["wrist_rgb"])
    with h5py.File(src, "a") as f:
        f["data/demo_0/obs/short_rgb"] = np.zeros((39, 8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match=r"/data/demo_0/obs/short_rgb has 39 frames for 40"):
        import_robomimic_hdf5(src, out, DECLARED, observation_keys=keys, cameras=["short_rgb"])
    for options, message in [
        (dict(observation_keys=keys, cameras=["joint_states"]), "named in both"),
        (dict(observation_keys=["joint_states", "joint_states"]), "must name distinct"),
        (dict(observation_keys="joint_states"), "must be a sequence of obs/ dataset names"),
        (dict(observation_keys=keys, image_size=(4, 4)), "no cameras to resize"),
    ]:
        with pytest.raises(ValueError, match=message):
            import_robomimic_hdf5(src, out, DECLARED, **options)
    empty = tmp_path / "empty.hdf5"
    with h5py.File(empty, "w") as f:
        f.create_group("data")
    with pytest.raises(ValueError, match=r"empty.hdf5: /data holds no demo_<i> group"):
        import_robomimic_hdf5(empty, out, DECLARED, observation_keys=keys)
    with pytest.raises(FileNotFoundError, match=r"no .hdf5 file"):
        import_robomimic_hdf5(tmp_path / "nothing", out, DECLARED, observation_keys=keys)
    assert_nothing_written(out)


def test_import_recipe_reads_robomimic_files(tmp_path):
    src = write_robomimic(tmp_path / "libero/task_demo.hdf5", make_episodes([40, 40]))
    command = [ROOT / "recipes/import_data.py", "--format", "robomimic_hdf5", "--src", src]
    result = run_script(
        *command,
        f"out_dir={tmp_path / 'data'}",
        "observation_keys=[joint_states,gripper_states]",
        "cameras=[agentview_rgb]",
        "action_kinds=absolute",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "2 episodes, 80 steps at 20.0 Hz" in result.stdout
    assert "observation 9 dims" in result.stdout and "agentview_rgb" in result.stdout
    bad = run_script(*command, f"out_dir={tmp_path / 'none'}")
    assert bad.returncode != 0 and "needs observation_keys" in bad.stderr
    # a key another format reads is refused, not ignored
    act = write_act_hdf5(tmp_path / "act", make_episodes([40]), images=False)
    unread = run_script(
        ROOT / "recipes/import_data.py", "--format", "act_hdf5", "--src", act,
        f"out_dir={tmp_path / 'act_data'}", "cameras=[top]",
    )  # fmt: skip
    assert unread.returncode != 0 and "act_hdf5 does not read ['cameras']" in unread.stderr


def test_oversampled_import_halves_the_period(tmp_path):
    episodes = make_episodes([40, 44])
    src = write_act_hdf5(tmp_path / "act", episodes, images=False)
    settings = ImportSettings(action_kinds=("delta", "delta", "absolute", "absolute"), oversample=2)
    rows, meta = load_demonstrations(import_act_hdf5(src, tmp_path / "data", settings, fps=50))
    assert meta["fps"] == 100 and meta["oversample"] == 2 and meta["steps"] == 2 * 84
    first = rows[rows["episode"] == 0]
    state, _, action, _ = episodes[0]
    # absolute dims and observations pass through the recorded samples at even steps
    np.testing.assert_allclose(first["observation"][::2, :STATE].numpy(), state, atol=1e-5)
    np.testing.assert_allclose(first["action"][::2, 2:].numpy(), action[:, 2:], atol=1e-5)
    # delta dims: each recorded displacement split over its two half steps
    pairs = first["action"][:, :2].reshape(40, 2, 2).sum(1)
    np.testing.assert_allclose(pairs.numpy(), action[:, :2], atol=1e-5)


def train_py(data_dir, out_dir, *overrides):
    """recipes/train.py on imported data with the quick config; the finished process."""
    settings = [f"data.dir={data_dir}", f"out_dir={out_dir}", "data.source=imported"]
    settings += ["env.name=none", "progress=false", *overrides]
    return run_script(ROOT / "recipes/train.py", "--config", QUICK_CONFIG, *settings)


def test_train_autospeed_on_imported_data(tmp_path):
    episodes = make_episodes([60, 64, 70, 58])
    src = write_lerobot_v3(tmp_path / "lerobot", episodes)
    import_lerobot(src, tmp_path / "data", DECLARED)
    overrides = ["train.steps=6", "train.batch_size=32", "train.checkpoint_every=3"]
    result = train_py(tmp_path / "data", tmp_path / "run", "method=autospeed", *overrides)
    assert result.returncode == 0, result.stderr[-3000:]
    state = torch.load(tmp_path / "run/autospeed/checkpoint.pt", weights_only=True)
    assert state["step"] == 6 and state["meta"]["tasks"] == ["pick the cube", "open the drawer"]
    logged = (tmp_path / "run/autospeed/logs").rglob("loss_policy.csv")
    values = [float(line.split(",")[1]) for line in next(logged).read_text().splitlines()]
    assert values and all(np.isfinite(values))


def test_metaworld_round_trip_through_lerobot(tmp_path):
    pytest.importorskip("metaworld")
    from autospeed_rl.data import DemoSettings, collect_metaworld

    collected = collect_metaworld(
        DemoSettings(("reach-v3", "drawer-close-v3"), 2, "contact", 0.4),
        tmp_path / "collected",
        progress=False,
    )
    exported = export_lerobot(collected, tmp_path / "lerobot", episodes_per_file=3)
    assert len(list((exported / "data").rglob("file-*.parquet"))) == 2
    settings = ImportSettings(action_kinds=("delta", "delta", "delta", "absolute"))
    imported = import_lerobot(exported, tmp_path / "imported", settings)
    before, meta_before = load_demonstrations(collected)
    after, meta_after = load_demonstrations(imported)
    for key in ("observation", "action", "task", "episode", "step", ("next", "done")):
        torch.testing.assert_close(after[key], before[key], rtol=0, atol=0)
    for key in ("tasks", "fps", "delta_dims", "episodes", "steps", "obs_dim"):
        assert meta_after[key] == meta_before[key], key


# ---- camera streams -------------------------------------------------------------------------


def assert_frames_match(imported, expected):
    """Within the codec's error, and frame-accurate: each imported frame nearest its own."""
    imported, expected = imported.astype(np.float64), expected.astype(np.float64)
    error = np.abs(imported - expected).mean((1, 2, 3))
    assert error.max() < 3.0, error.max()  # of 255
    distance = np.abs(imported[:, None] - expected[None]).mean((2, 3, 4))
    assert (distance.argmin(1) == np.arange(len(expected))).all()


def test_lerobot_v3_video_import_decodes_each_step_frame(tmp_path):
    pytest.importorskip("av")
    episodes = make_episodes([40, 37, 45])
    src = write_lerobot_v3(tmp_path / "lerobot", episodes, videos=True)
    out = import_lerobot(src, tmp_path / "data", DECLARED, cameras=["observation.images.top"])
    rows, meta = load_demonstrations(out)
    assert meta["cameras"] == {"top": [48, 64]} and meta["skipped_features"] == []
    assert meta["video_features"] == {"top": "observation.images.top"}
    assert_rows_match(rows, episodes, lambda e: e[0], task_ids=[0, 1])
    for e in range(3):  # the second data file's video starts with episode 2
        assert_frames_match(
            rows["pixels", "top"][rows["episode"] == e].numpy(),
            synthetic_frames(len(episodes[e][2]), e),
        )
    small, _ = load_demonstrations(
        import_lerobot(
            src,
            tmp_path / "small",
            DECLARED,
            cameras=["observation.images.top"],
            image_size=(24, 32),
        )
    )
    expected = resize_frames(synthetic_frames(40, 0), (24, 32))
    assert small["pixels", "top"].shape == (122, 3, 24, 32)
    assert_frames_match(small["pixels", "top"][small["episode"] == 0].numpy(), expected)


def test_lerobot_v21_videos_are_one_per_episode(tmp_path):
    pytest.importorskip("av")
    episodes = make_episodes([36, 40])
    src = write_lerobot_v21(tmp_path / "v21", episodes, videos=True)
    rows, meta = load_demonstrations(
        import_lerobot(src, tmp_path / "data", DECLARED, cameras=["observation.images.top"])
    )
    assert meta["cameras"] == {"top": [48, 64]}
    for e in range(2):
        frames = rows["pixels", "top"][rows["episode"] == e].numpy()
        assert_frames_match(frames, synthetic_frames(len(episodes[e][2]), e))


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="Linux's scheduling policies")
def test_encoding_leaves_the_threads_scheduling_as_it_was(tmp_path):
    # SVT-AV1 opened as root turns the opening thread real-time (SCHED_FIFO, priority 99)
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    write_video(tmp_path / "v.mp4", synthetic_frames(4, seed=0), 10)
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before


def test_video_frames_are_read_at_timestamps_in_any_order(tmp_path):
    pytest.importorskip("av")
    from autospeed_rl.data.video import read_video_frames

    frames = synthetic_frames(12, 3)
    encode(tmp_path / "v.mp4", frames, 10)
    each = read_video_frames(tmp_path / "v.mp4", np.arange(12) / 10)
    assert_frames_match(each, frames)
    asked = np.array([0.7, 0.0, 0.7, 0.3, 1.1])  # out of order, one twice, the last frame
    got = read_video_frames(tmp_path / "v.mp4", asked)
    np.testing.assert_array_equal(got, each[[7, 0, 7, 3, 11]])
    # a tolerance wider than the frame period still takes the nearest frame
    wide = read_video_frames(tmp_path / "v.mp4", [0.32, 0.68], tolerance_s=0.2)
    np.testing.assert_array_equal(wide, each[[3, 7]])
    with pytest.raises(ValueError, match="tolerance_s must be finite"):
        read_video_frames(tmp_path / "v.mp4", [0.0], tolerance_s=float("nan"))
    with pytest.raises(ValueError, match=r"position 1 of 2; nearest frame at 1.1"):
        read_video_frames(tmp_path / "v.mp4", [0.0, 1.5])


def test_video_and_data_out_of_step_is_an_error_naming_the_frame(tmp_path):
    pytest.importorskip("av")
    src = write_lerobot_v3(tmp_path / "lerobot", make_episodes([40, 37]), videos=True)
    path = src / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path).to_pylist()
    for end in ("from", "to"):  # the episode's frames half a frame late
        table[1][f"videos/observation.images.top/{end}_timestamp"] += 0.5 / 30
    pq.write_table(pa.Table.from_pylist(table), path)
    with pytest.raises(ValueError, match=r"episode 1, step 0: .*file-001.mp4: no frame within"):
        import_lerobot(src, tmp_path / "data", DECLARED, cameras=["observation.images.top"])
    assert_nothing_written(tmp_path / "data")
    with pytest.raises(
        ValueError, match="cameras must name video features, but 'observation.state'"
    ):
        import_lerobot(src, tmp_path / "data", DECLARED, cameras=["observation.state"])


def test_video_span_of_an_episode_must_match_its_steps(tmp_path):
    """In a file of several episodes a whole number of frames off passes the frame-by-frame
    match (a neighbour's frame lies there), so each episode's [from_timestamp,
    to_timestamp) must last its steps."""
    pytest.importorskip("av")
    src = write_lerobot_v3(tmp_path / "lerobot", make_episodes([40, 37]), files=1, videos=True)
    path = src / "meta/episodes/chunk-000/file-000.parquet"
    original = pq.read_table(path).to_pylist()
    key = "videos/observation.images.top/{}_timestamp"
    for end, frames in (("from", 2), ("to", -2)):  # a span of 35 frames for 37 steps
        table = [dict(row) for row in original]
        table[1][key.format(end)] += frames / 30
        pq.write_table(pa.Table.from_pylist(table), path)
        with pytest.raises(ValueError, match=r"episode 1: .* but its 37 steps at 30 fps last"):
            import_lerobot(src, tmp_path / "data", DECLARED, cameras=["observation.images.top"])
        assert_nothing_written(tmp_path / "data")
    table = [{k: v for k, v in row.items() if k != key.format("to")} for row in original]
    pq.write_table(pa.Table.from_pylist(table), path)
    with pytest.raises(ValueError, match=r"episode 0 lacks .*to_timestamp"):
        import_lerobot(src, tmp_path / "data", DECLARED, cameras=["observation.images.top"])


def test_frames_round_trip_through_lerobot_video_and_train(tmp_path):
    pytest.importorskip("av")
    from tensordict import TensorDict

    from autospeed_rl.data import write_demonstrations

    lengths = [40, 44, 38]
    frames = np.concatenate([synthetic_frames(n, e, size=(32, 32)) for e, n in enumerate(lengths)])
    episode = np.concatenate([np.full(n, e) for e, n in enumerate(lengths)])
    done = np.zeros((sum(lengths), 1), dtype=bool)
    done[np.cumsum(lengths) - 1] = True
    state = np.concatenate([e[0] for e in make_episodes(lengths)])
    action = np.concatenate([e[2] for e in make_episodes(lengths)])
    rows = TensorDict(
        {
            "observation": torch.as_tensor(state),
            "action": torch.as_tensor(action),
            "task": torch.zeros(len(episode), 1, dtype=torch.long),
            "episode": torch.as_tensor(episode),
            "step": torch.as_tensor(np.concatenate([np.arange(n) for n in lengths])),
            ("next", "done"): torch.as_tensor(done),
            ("pixels", "top"): torch.as_tensor(frames),
        },
        batch_size=[len(episode)],
    )
    meta = {"source": "test", "fps": 20, "tasks": ["t"], "action_kinds": ["absolute"] * 4}
    meta |= {"action_low": [-1.0] * 4, "action_high": [1.0] * 4}
    write_demonstrations(rows, meta, tmp_path / "collected")
    exported = export_lerobot(
        tmp_path / "collected",
        tmp_path / "lerobot",
        episodes_per_file=2,
        video_options={"crf": "20"},
    )
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["features"]["observation.images.top"]["shape"] == [32, 32, 3]
    # LeRobot's stats: per channel of frames in [0, 1], [3, 1, 1]; the index columns too
    stats = json.loads((exported / "meta/stats.json").read_text())
    scaled = frames.astype(np.float64) / 255.0
    for name, reference in (
        ("mean", scaled.mean((0, 2, 3))),
        ("std", scaled.std((0, 2, 3))),
        ("min", scaled.min((0, 2, 3))),
        ("max", scaled.max((0, 2, 3))),
    ):
        value = np.asarray(stats["observation.images.top"][name])
        assert value.shape == (3, 1, 1), name
        np.testing.assert_allclose(value.ravel(), reference, rtol=0, atol=1e-9, err_msg=name)
    assert stats["observation.images.top"]["count"] == [len(frames)]
    assert stats["frame_index"]["max"] == [max(lengths) - 1]
    assert stats["episode_index"]["mean"] == [np.mean(episode)]
    assert stats["index"]["count"] == [len(frames)]
    np.testing.assert_allclose(stats["action"]["std"], action.std(0), rtol=1e-6)
    assert info["features"]["observation.images.top"]["info"]["video.codec"] == "av1"
    assert len(list((exported / "videos").rglob("file-*.mp4"))) == 2
    imported = import_lerobot(
        exported, tmp_path / "data", DECLARED, cameras=["observation.images.top"]
    )
    after, _ = load_demonstrations(imported)
    assert_frames_match(after["pixels", "top"].numpy(), frames)

    overrides = ["train.steps=4", "train.batch_size=16", "train.checkpoint_every=2"]
    overrides += ["model.horizon=8", "model.image.features=8", "model.image.shift=2"]
    overrides += ["model.image.cameras=[top]"]
    result = train_py(imported, tmp_path / "run", "method=autospeed", *overrides)
    assert result.returncode == 0, result.stderr[-3000:]
    state = torch.load(tmp_path / "run/autospeed/checkpoint.pt", weights_only=True)
    assert "camera_encoder.backbone.project.0.weight" in state["policy"]
    torch.testing.assert_close(
        state["policy"]["camera_encoder.image_loc"][0],
        torch.as_tensor(frames / 255.0).mean((0, 2, 3)).float(),
        atol=0.01,
        rtol=0,
    )


# ---- bad input -------------------------------------------------------------------------------


def assert_nothing_written(out):
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}-")]


def test_missing_or_malformed_info_json(tmp_path):
    src, out = tmp_path / "lerobot", tmp_path / "data"
    (src / "meta").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"meta/info.json: not found"):
        import_lerobot(src, out, DECLARED)
    (src / "meta/info.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"info.json: not valid JSON"):
        import_lerobot(src, out, DECLARED)
    (src / "meta/info.json").write_text(json.dumps({"codebase_version": "v3.0", "features": {}}))
    with pytest.raises(ValueError, match=r"info.json: field 'fps' is missing or malformed"):
        import_lerobot(src, out, DECLARED)
    assert_nothing_written(out)


def test_parquet_without_action_column(tmp_path):
    src = write_lerobot_v3(tmp_path / "lerobot", make_episodes([40, 40]), files=1)
    path = src / "data/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(path).drop_columns(["action"]), path)
    with pytest.raises(ValueError, match=r"file-000.parquet: no 'action' column"):
        import_lerobot(src, tmp_path / "data", DECLARED)
    assert_nothing_written(tmp_path / "data")


def test_episode_shorter_than_the_window(tmp_path):
    src = write_lerobot_v3(tmp_path / "lerobot", make_episodes([40, 20]), files=1)
    settings = ImportSettings(action_kinds="absolute", min_length=34)
    with pytest.raises(ValueError, match=r"file-000.parquet: episode 1: 20 steps, shorter than"):
        import_lerobot(src, tmp_path / "data", settings)
    assert_nothing_written(tmp_path / "data")


def test_nan_in_actions(tmp_path):
    episodes = make_episodes([40, 40])
    episodes[1][2][7, 2] = np.nan
    src = write_act_hdf5(tmp_path / "act", episodes)
    with pytest.raises(ValueError, match=r"episode_1.hdf5: /action holds 1 non-finite .* step 7"):
        import_act_hdf5(src, tmp_path / "data", DECLARED)
    assert_nothing_written(tmp_path / "data")


def test_mismatched_lengths(tmp_path):
    episodes = make_episodes([40, 40])
    src = write_act_hdf5(tmp_path / "act", episodes)
    with h5py.File(src / "episode_1.hdf5", "a") as f:
        del f["observations/qpos"]
        f["observations/qpos"] = episodes[1][0][:-3]
    with pytest.raises(ValueError, match=r"episode_1.hdf5: /action has 40 steps but "):
        import_act_hdf5(src, tmp_path / "data", DECLARED)
    src = write_lerobot_v3(tmp_path / "lerobot", make_episodes([40, 40]))
    episodes_file = src / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(episodes_file)
    lengths = table.column("length").to_pylist()
    table = table.set_column(
        table.column_names.index("length"), "length", pa.array([lengths[0], lengths[1] + 5])
    )
    pq.write_table(table, episodes_file)
    with pytest.raises(ValueError, match=r"episode 1: the episode metadata says length 45"):
        import_lerobot(src, tmp_path / "data", DECLARED)
    assert_nothing_written(tmp_path / "data")


def test_declarations_are_checked(tmp_path):
    src = write_act_hdf5(tmp_path / "act", make_episodes([40]))
    with pytest.raises(ValueError, match=r"action_kinds names 3 dims but the actions have 4"):
        import_act_hdf5(src, tmp_path / "data", ImportSettings(action_kinds=("delta",) * 3))
    with pytest.raises(ValueError, match=r"action_kinds must be among"):
        import_act_hdf5(src, tmp_path / "data", ImportSettings(action_kinds="velocity"))
    with pytest.raises(ValueError, match=r"give both action_low and action_high"):
        import_act_hdf5(
            src, tmp_path / "data", ImportSettings(action_kinds="absolute", action_low=(0,) * 4)
        )
    with pytest.raises(ValueError, match=r"no /observations/qvel dataset"):
        write_act_hdf5(tmp_path / "noqvel", [])
        with h5py.File(tmp_path / "noqvel/episode_0.hdf5", "w") as f:
            f["action"] = np.zeros((40, 4))
            f["observations/qpos"] = np.zeros((40, 6))
        import_act_hdf5(tmp_path / "noqvel", tmp_path / "data", DECLARED)
    assert_nothing_written(tmp_path / "data")


def test_import_recipe(tmp_path):
    src = write_lerobot_v3(tmp_path / "lerobot", make_episodes([40, 40, 40]))
    command = [ROOT / "recipes/import_data.py", "--format", "lerobot", "--src", src]
    result = run_script(*command, f"out_dir={tmp_path / 'data'}", "oversample=2")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "assumed: no action kinds declared" in result.stdout
    assert "3 episodes, 240 steps at 60 Hz (oversample 2)" in result.stdout
    bad = run_script(*command, f"out_dir={tmp_path / 'short'}", "min_length=41")
    assert bad.returncode != 0 and "shorter than the 41 steps" in bad.stderr


# ---- oversampling ----------------------------------------------------------------------------


def dct_interpolant(signal, times):
    """x(t) from scipy's unnormalised DCT-II coefficients, a cosine sum per sample time."""
    from scipy.fft import dct

    n = signal.shape[0]
    coefficients = dct(signal, type=2, axis=0)
    k = np.arange(1, n)[:, None]
    out = []
    for t in times:
        cosines = np.cos(np.pi * k * (2 * t + 1) / (2 * n))
        out.append((coefficients[0] + 2 * (coefficients[1:] * cosines).sum(0)) / (2 * n))
    return np.stack(out)


def test_oversample_against_the_dct_interpolant():
    from tensordict import TensorDict

    from autospeed_rl.data.oversample import oversample

    rng = np.random.default_rng(3)
    length, factor = 11, 3
    observation = rng.normal(size=(length, 5))
    action = rng.normal(size=(length, 3))
    stage = torch.as_tensor(rng.integers(0, 2, size=length))
    success = torch.zeros(length, 1, dtype=torch.bool)
    success[-1] = True
    episode = TensorDict(
        {
            "observation": torch.as_tensor(observation),
            "action": torch.as_tensor(action),
            "stage": stage,
            "step": torch.arange(length),
            ("next", "success"): success,
        },
        batch_size=[length],
    )
    fine = oversample(episode, factor, delta_dims=[0, 2])
    times = np.arange(factor * length) / factor
    np.testing.assert_allclose(
        fine["observation"].numpy(),
        dct_interpolant(observation, np.minimum(times, length - 1)),
        atol=1e-10,
    )
    np.testing.assert_allclose(
        fine["action"][:, 1].numpy(),
        dct_interpolant(action[:, 1:2], np.minimum(times, length - 1))[:, 0],
        atol=1e-10,
    )
    path = np.concatenate([np.zeros((1, 3)), action.cumsum(0)])
    moves = dct_interpolant(path, times + 1 / factor) - dct_interpolant(path, times)
    np.testing.assert_allclose(fine["action"][:, [0, 2]].numpy(), moves[:, [0, 2]], atol=1e-10)
    assert fine["stage"].tolist() == np.repeat(stage.numpy(), factor).tolist()
    assert fine["step"].tolist() == list(range(factor * length))
    flags = fine["next", "success"][:, 0]
    assert flags[-1] and flags.sum() == 1
    with pytest.raises(ValueError, match=r"\('next', 'reward'\) is not a bool flag"):
        oversample(episode.set(("next", "reward"), torch.ones(length, 1)), 2)
    with pytest.raises(ValueError, match="factor must be an integer >= 1"):
        oversample(episode, 1.5)


def test_init_from_fine_tunes_another_runs_policy(tmp_path):
    episodes = make_episodes([60, 64])
    src = write_act_hdf5(tmp_path / "act", episodes, images=False)
    data = import_act_hdf5(src, tmp_path / "data", DECLARED)
    tiny = ["train.steps=2", "train.batch_size=16"]
    assert train_py(data, tmp_path / "run", "method=vanilla", *tiny).returncode == 0
    vanilla = tmp_path / "run/vanilla/checkpoint.pt"
    # lr 0: one step leaves the copied weights as they were
    tuned = [f"train.init_from={vanilla}", "train.steps=1", "train.lr=0.0", "method=autospeed"]
    result = train_py(data, tmp_path / "run", "train.batch_size=16", *tuned)
    assert result.returncode == 0, result.stderr[-3000:]
    before = torch.load(vanilla, weights_only=True)
    after = torch.load(tmp_path / "run/autospeed/checkpoint.pt", weights_only=True)
    assert before["ratio_head"] is None and after["ratio_head"]  # a fresh ratio head
    assert after["spec"]["ratios"] != before["spec"]["ratios"] == [1.0]
    assert before["policy"].keys() == after["policy"].keys()
    for key, value in before["policy"].items():
        torch.testing.assert_close(after["policy"][key], value, rtol=0, atol=0)
    wider = train_py(data, tmp_path / "wider", "model.hidden=64", *tuned)
    assert wider.returncode == 1 and "its policy does not match this config's" in wider.stderr
    assert not (tmp_path / "wider/autospeed/checkpoint.pt").exists()


def test_fps_must_be_finite_and_positive(tmp_path):
    src = write_act_hdf5(tmp_path / "act", make_episodes([40]))
    for fps in (0, -5, float("nan")):
        with pytest.raises(ValueError, match=f"fps must be finite and > 0, got {fps}"):
            import_act_hdf5(src, tmp_path / "data", DECLARED, fps=fps)
        assert_nothing_written(tmp_path / "data")
    lerobot = write_lerobot_v3(tmp_path / "lerobot", make_episodes([40, 40]), files=1)
    info_path = lerobot / "meta/info.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "fps": float("nan")}))  # json writes NaN
    with pytest.raises(ValueError, match=r"info.json: fps must be finite and > 0, got nan"):
        import_lerobot(lerobot, tmp_path / "data", DECLARED)


def test_the_default_min_length_is_the_default_training_window(tmp_path):
    src = write_lerobot_v3(tmp_path / "lerobot", make_episodes([40, 33]), files=1)
    assert ImportSettings().min_length == 34  # horizon 16, ratios up to 2.2: docs/own_data.md
    with pytest.raises(ValueError, match="33 steps, shorter than the 34 steps"):
        import_lerobot(src, tmp_path / "data", DECLARED)
    with pytest.raises(ValueError, match="min_length must be an integer >= 1, got 0"):
        ImportSettings(min_length=0)


def test_a_garbage_file_is_named(tmp_path):
    src = write_act_hdf5(tmp_path / "act", make_episodes([40, 40]))
    (src / "episode_1.hdf5").write_bytes(b"not an hdf5 file")
    with pytest.raises(ValueError, match=r"episode_1.hdf5: not a readable HDF5 file"):
        import_act_hdf5(src, tmp_path / "data", DECLARED)
    lerobot = write_lerobot_v3(tmp_path / "lerobot", make_episodes([40, 40]), files=1)
    (lerobot / "meta/stats.json").write_text("{ not json")
    with pytest.raises(ValueError, match=r"stats.json: not valid JSON"):
        import_lerobot(lerobot, tmp_path / "data", DECLARED)
    (lerobot / "meta/stats.json").unlink()
    data = import_lerobot(lerobot, tmp_path / "data", DECLARED)
    (data / "meta.json").write_text("garbage")
    with pytest.raises(ValueError, match=r"data/meta.json: not valid JSON"):
        load_demonstrations(data)
    from autospeed_rl.checkpoint import read_checkpoint

    (tmp_path / "checkpoint.pt").write_bytes(b"\x00garbage")
    with pytest.raises(ValueError, match=r"checkpoint.pt: not a readable checkpoint"):
        read_checkpoint(tmp_path / "checkpoint.pt")
