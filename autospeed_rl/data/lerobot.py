"""LeRobot datasets from a local folder (v3.0, and v2.1), read with pyarrow: no hub, no lerobot.

A LeRobot v3.0 dataset is laid out as::

    meta/info.json                          codebase_version, fps, features {name: dtype, shape}
    meta/stats.json                         per-feature min / max / mean / std
    meta/tasks.parquet                      task strings and their task_index
    meta/episodes/chunk-*/file-*.parquet    episode_index, length, tasks, ...
    data/chunk-*/file-*.parquet             one row per frame: action, observation.state,
                                            episode_index, frame_index, task_index, ...
    videos/<camera>/chunk-*/file-*.mp4      camera streams: several episodes a file, each
                                            from its ``videos/<camera>/from_timestamp`` in
                                            the episode metadata

v2.1 differs in its metadata (``meta/episodes.jsonl``, ``meta/tasks.jsonl``) and keeps one
data file and one video per episode (``data/chunk-*/episode_*.parquet``, ``video_path`` in
``info.json``). Column names follow LeRobot's (``observation.state``,
``observation.images.<camera>``, ...); :func:`export_lerobot` writes v3.0 the same way.
Video features are decoded with PyAV (:mod:`autospeed_rl.data.video`), frame by frame at
the data's timestamps, into ``("pixels", <camera>)`` frames.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from autospeed_rl.data.importing import ImportSettings, RecordedEpisode, write_imported
from autospeed_rl.data.storage import load_demonstrations, read_json, staged
from autospeed_rl.data.video import FrameMismatchError, read_video_frames, write_video
from autospeed_rl.keys import PIXELS_KEY

__all__ = ["camera_name", "export_lerobot", "import_lerobot", "is_lerobot_dataset"]

_INDEX_COLUMNS = ("episode_index", "frame_index", "task_index")
_CAMERA_DTYPES = ("video", "image")
#: LeRobot's prefix of camera features: ``observation.images.top`` is camera ``top`` here.
_CAMERA_PREFIX = "observation.images."
#: The video encoding of :func:`export_lerobot`: LeRobot's defaults.
VIDEO_CODEC, VIDEO_OPTIONS = "libsvtav1", {"crf": "30", "g": "2"}


def camera_name(feature: str) -> str:
    """The camera of a LeRobot camera feature: ``observation.images.top`` -> ``top``."""
    return feature.removeprefix(_CAMERA_PREFIX)


def is_lerobot_dataset(path: Path) -> bool:
    """Whether ``path`` holds a LeRobot dataset's ``meta/info.json``."""
    return (Path(path) / "meta" / "info.json").is_file()


def import_lerobot(
    src: str | Path,
    out_dir: str | Path,
    settings: ImportSettings | None = None,
    *,
    observation_columns: Sequence[str] = ("observation.state",),
    cameras: Sequence[str] = (),
    image_size: Sequence[int] | None = None,
    tolerance_s: float = 1e-4,
) -> Path:
    """Imports the LeRobot dataset in folder ``src`` into ``out_dir`` (see the module doc).

    ``observation_columns`` are concatenated, in order, into ``"observation"``. The video
    features named in ``cameras`` (``"observation.images.top"``, ...) are decoded into
    ``("pixels", "top")`` uint8 ``[3, h, w]`` frames, resized to ``image_size`` (None: as
    recorded): each step takes the frame at its ``timestamp`` (plus its episode's
    ``from_timestamp`` in a v3.0 video file), within ``tolerance_s`` (LeRobot's default).
    The frames are decoded into memory before they are written. The other camera
    features (dtype ``video`` or ``image``) are listed in ``meta.json``'s
    ``skipped_features``. Actions default to absolute (LeRobot's robots record joint or
    end-effector positions). Bounds come from ``meta/stats.json`` unless ``settings``
    gives them. Returns ``out_dir``.

    Raises:
        FileNotFoundError, ValueError: a missing or malformed ``info.json``, a data file
            without a needed column, episode lengths that disagree with the episode
            metadata, non-finite actions, a step whose timestamp no video frame matches,
            ...: the message names the file and the field (or the frame).
    """
    import pyarrow.parquet as pq

    settings = settings or ImportSettings()
    src = Path(src)
    info = _read_info(src)
    features = info["features"]
    columns = ["action", *observation_columns]
    for name in columns:
        if name not in features:
            raise ValueError(
                f"{src / 'meta/info.json'}: features has no {name!r}; it has {sorted(features)}."
            )
        if features[name].get("dtype") in _CAMERA_DTYPES:
            raise ValueError(f"{name!r} is a camera stream; observation_columns must be numeric.")
    for name in cameras:
        dtype = features.get(name, {}).get("dtype")
        if dtype != "video":
            raise ValueError(
                f"{src / 'meta/info.json'}: cameras must name video features, but {name!r} is "
                f"{'absent' if dtype is None else dtype} (image features, stored in the "
                "parquet files, are not decoded)."
            )
    if len({camera_name(name) for name in cameras}) != len(cameras):
        raise ValueError(f"cameras must name distinct cameras, got {list(cameras)}.")
    v3 = info["codebase_version"].startswith("v3")
    files = sorted((src / "data").glob("chunk-*/file-*.parquet" if v3 else "chunk-*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{src / 'data'}: no parquet data file.")
    indices = (*_INDEX_COLUMNS, "timestamp") if cameras else _INDEX_COLUMNS
    columns_by_name = {name: [] for name in (*columns, *indices, "file")}
    for file_number, path in enumerate(files):
        table = pq.read_table(path)
        for name in (*columns, *indices):
            if name not in table.column_names:
                raise ValueError(f"{path}: no {name!r} column (it has {table.column_names}).")
            width = _width(features[name]) if name in columns else None
            columns_by_name[name].append(_column(table, name, width, path))
        columns_by_name["file"].append(np.full(table.num_rows, file_number))
    columns_by_name = {name: np.concatenate(parts) for name, parts in columns_by_name.items()}
    task_names = _read_tasks(src, v3)
    records = _read_episode_records(src, v3)
    lengths = {index: int(record["length"]) for index, record in records.items()}
    task_ids = {index: position for position, index in enumerate(sorted(task_names))}

    episodes = []
    order = np.lexsort((columns_by_name["frame_index"], columns_by_name["episode_index"]))
    episode_ids, starts = np.unique(columns_by_name["episode_index"][order], return_index=True)
    for episode_id, rows in zip(episode_ids, np.split(order, starts[1:]), strict=True):
        where = f"{files[columns_by_name['file'][rows[0]]]}: episode {int(episode_id)}"
        frame_index = columns_by_name["frame_index"][rows]
        if not np.array_equal(frame_index, np.arange(len(rows))):
            raise ValueError(f"{where}: frame_index is not 0 .. {len(rows) - 1} in order.")
        if int(episode_id) in lengths and lengths[int(episode_id)] != len(rows):
            raise ValueError(
                f"{where}: the episode metadata says length {lengths[int(episode_id)]} but "
                f"the data files hold {len(rows)} frames."
            )
        tasks = np.unique(columns_by_name["task_index"][rows])
        if len(tasks) != 1 or int(tasks[0]) not in task_ids:
            raise ValueError(f"{where}: task_index {tasks.tolist()} is not one known task.")
        episodes.append(
            RecordedEpisode(
                source=where,
                observation=np.concatenate(
                    [columns_by_name[name][rows] for name in observation_columns], axis=1
                ),
                action=columns_by_name["action"][rows],
                task=task_ids[int(tasks[0])],
            )
        )
    missing = sorted(set(lengths) - {int(e) for e in episode_ids})
    if missing:
        raise ValueError(f"{src}: episodes {missing} are in the metadata but not in the data.")
    steps = (
        [columns_by_name["timestamp"][rows] for rows in np.split(order, starts[1:])]
        if cameras
        else []
    )
    for name in cameras:
        videos = _video_requests(
            src, info, v3, name, episode_ids, steps, records, tolerance_s=tolerance_s
        )
        for path, requests in videos.items():
            times = np.concatenate([t for _, t in requests])
            try:
                decoded = read_video_frames(path, times, size=image_size, tolerance_s=tolerance_s)
            except FrameMismatchError as error:  # the episode and step, not the request
                ends = np.cumsum([len(t) for _, t in requests])
                number = int(np.searchsorted(ends, error.position, side="right"))
                step = error.position - (ends[number - 1] if number else 0)
                episode = int(episode_ids[requests[number][0]])
                raise ValueError(f"{name}, episode {episode}, step {step}: {error}") from None
            bounds = np.cumsum([0] + [len(t) for _, t in requests])
            for (position, _), first, last in zip(requests, bounds[:-1], bounds[1:], strict=True):
                episodes[position].frames[camera_name(name)] = decoded[first:last]
    meta = {
        "source": "lerobot",
        "src": str(src),
        "codebase_version": info["codebase_version"],
        "fps": info["fps"],
        "tasks": [task_names[index] for index in sorted(task_names)],
        "observation_columns": [
            {"name": name, "dim": _width(features[name])} for name in observation_columns
        ],
        "skipped_features": sorted(
            name
            for name, f in features.items()
            if f.get("dtype") in _CAMERA_DTYPES and name not in cameras
        ),
        "video_features": {camera_name(name): name for name in cameras},
    }
    return write_imported(
        episodes,
        meta,
        out_dir,
        settings,
        default_kind="absolute",
        stats_bounds=_stats_bounds(src, _width(features["action"])),
    )


def export_lerobot(
    data_dir: str | Path,
    dst: str | Path,
    *,
    episodes_per_file: int = 1000,
    robot_type: str = "unknown",
    video_codec: str = VIDEO_CODEC,
    video_options: dict[str, str] | None = None,
) -> Path:
    """Writes demonstrations of :mod:`autospeed_rl.data.storage` as a LeRobot v3.0 dataset.

    ``observation`` becomes ``observation.state``, ``task`` the ``task_index`` into
    ``meta.json``'s task names; ``episodes_per_file`` episodes go into each data file, and
    each camera's frames into a video of the same episodes
    (``videos/observation.images.<camera>/chunk-000/file-*.mp4``, encoded with
    ``video_codec`` and ``video_options``: LeRobot's SVT-AV1 at crf 30 with a key frame
    every 2 frames by default).
    Written to a staging folder renamed into place; an existing ``dst`` is replaced only if
    it is a LeRobot dataset (``meta/info.json``), never ``data_dir`` or a folder above it.
    Returns ``dst``.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows, meta = load_demonstrations(data_dir)
    dst = Path(dst)
    done = rows["next", "done"][:, 0].numpy()
    ends = np.flatnonzero(done) + 1
    starts = np.concatenate([[0], ends[:-1]])
    fps = meta["fps"]
    arrays = {
        "observation.state": rows["observation"].numpy(),
        "action": rows["action"].numpy(),
        "task_index": rows["task"][:, 0].numpy().astype(np.int64),
    }
    cameras = meta.get("cameras", {})
    options = dict(VIDEO_OPTIONS if video_options is None else video_options)
    camera_stats = {camera: _ChannelStats() for camera in cameras}
    with staged(dst, replaceable=is_lerobot_dataset, sources=[data_dir]) as staging:
        episode_rows, index_columns = [], {}
        for file_index, first in enumerate(range(0, len(starts), episodes_per_file)):
            chosen = range(first, min(first + episodes_per_file, len(starts)))
            index = np.concatenate([np.arange(starts[e], ends[e]) for e in chosen])
            for camera in cameras:
                video = staging / (
                    f"videos/{_CAMERA_PREFIX}{camera}/chunk-000/file-{file_index:03d}.mp4"
                )
                video.parent.mkdir(parents=True, exist_ok=True)
                frames = rows[PIXELS_KEY, camera]
                episode_frames = _episode_frames(frames, starts, ends, chosen, camera_stats[camera])
                write_video(video, episode_frames, fps, codec=video_codec, options=options)
            frame = np.concatenate([np.arange(ends[e] - starts[e]) for e in chosen])
            episode = np.concatenate([np.full(ends[e] - starts[e], e) for e in chosen])
            columns = {
                "timestamp": (frame / fps).astype(np.float32),
                "frame_index": frame,
                "episode_index": episode,
                "index": index,
                "task_index": arrays["task_index"][index],
            }
            for name, values in columns.items():
                index_columns.setdefault(name, []).append(values)
            table = pa.table(
                {
                    "observation.state": _list_array(arrays["observation.state"][index]),
                    "action": _list_array(arrays["action"][index]),
                    **{name: pa.array(values) for name, values in columns.items()},
                }
            )
            path = staging / f"data/chunk-000/file-{file_index:03d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, path)
            for e in chosen:
                record = {
                    "episode_index": e,
                    "tasks": [meta["tasks"][int(arrays["task_index"][starts[e]])]],
                    "length": int(ends[e] - starts[e]),
                    "data/chunk_index": 0,
                    "data/file_index": file_index,
                    "dataset_from_index": int(starts[e]),
                    "dataset_to_index": int(ends[e]),
                }
                offset = int(starts[e] - starts[chosen[0]])  # frames before it in the file
                for camera in cameras:
                    prefix = f"videos/{_CAMERA_PREFIX}{camera}"
                    record[f"{prefix}/chunk_index"] = 0
                    record[f"{prefix}/file_index"] = file_index
                    record[f"{prefix}/from_timestamp"] = offset / fps
                    record[f"{prefix}/to_timestamp"] = (offset + ends[e] - starts[e]) / fps
                episode_rows.append(record)
        (staging / "meta/episodes/chunk-000").mkdir(parents=True)
        pq.write_table(
            pa.Table.from_pylist(episode_rows), staging / "meta/episodes/chunk-000/file-000.parquet"
        )
        pq.write_table(
            pa.table({"task_index": range(len(meta["tasks"])), "task": meta["tasks"]}),
            staging / "meta/tasks.parquet",
        )
        features = {
            name: {"dtype": "float32", "shape": [values.shape[1]], "names": None}
            for name, values in (
                ("observation.state", arrays["observation.state"]),
                ("action", arrays["action"]),
            )
        }
        codec = _codec_name(video_codec) if cameras else None
        for camera, (height, width) in cameras.items():
            features[f"{_CAMERA_PREFIX}{camera}"] = {
                "dtype": "video",
                "shape": [height, width, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": height,
                    "video.width": width,
                    "video.codec": codec,
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "video.fps": fps,
                    "video.channels": 3,
                    "has_audio": False,
                },
            }
        for name, dtype in (("timestamp", "float32"),) + tuple(
            (column, "int64") for column in ("frame_index", "episode_index", "index", "task_index")
        ):
            features[name] = {"dtype": dtype, "shape": [1], "names": None}
        info = {
            "codebase_version": "v3.0",
            "robot_type": robot_type,
            "total_episodes": len(starts),
            "total_frames": int(rows.shape[0]),
            "total_tasks": len(meta["tasks"]),
            "chunks_size": 1000,
            "fps": fps,
            "splits": {"train": f"0:{len(starts)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": _V3_VIDEO_PATH if cameras else None,
            "features": features,
        }
        (staging / "meta/info.json").write_text(json.dumps(info, indent=2))
        # LeRobot's meta/stats.json: per dim for the vectors and the index columns, per
        # channel ([3, 1, 1], of frames scaled to [0, 1]) for the cameras, whose normalisation
        # a LeRobot policy reads from there
        vectors = {
            "observation.state": arrays["observation.state"],
            "action": arrays["action"],
            **{name: np.concatenate(parts)[:, None] for name, parts in index_columns.items()},
        }
        stats = {name: _vector_stats(values) for name, values in vectors.items()}
        for camera, accumulated in camera_stats.items():
            stats[f"{_CAMERA_PREFIX}{camera}"] = accumulated.result()
        (staging / "meta/stats.json").write_text(json.dumps(stats, indent=2))
    return dst


def _vector_stats(values: np.ndarray) -> dict[str, list]:
    """LeRobot's statistics of a feature ``[N, d]``, per dim (``std`` without Bessel's
    correction, as LeRobot's)."""
    values = values.astype(np.float64)
    return {
        "min": values.min(0).tolist(),
        "max": values.max(0).tolist(),
        "mean": values.mean(0).tolist(),
        "std": values.std(0).tolist(),
        "count": [len(values)],
    }


def _episode_frames(frames, starts, ends, episodes, stats: _ChannelStats):
    """Each episode's frames ``[L, 3, h, w]`` of a memory-mapped camera, read one episode at
    a time and added to ``stats`` as they pass to the video encoder."""
    for e in episodes:
        episode = frames[int(starts[e]) : int(ends[e])].numpy()
        stats.update(episode)
        yield episode


class _ChannelStats:
    """LeRobot's statistics of a camera, per channel over every pixel of every frame, of
    frames scaled to ``[0, 1]``, each ``[3, 1, 1]``; gathered an episode at a time."""

    def __init__(self) -> None:
        self.frames, self.pixels = 0, 0
        self.sum, self.sum_of_squares = np.zeros(3), np.zeros(3)
        self.min, self.max = np.full(3, np.inf), np.full(3, -np.inf)

    def update(self, frames: np.ndarray) -> None:
        """Adds uint8 frames ``[L, 3, h, w]``."""
        channels = frames.transpose(1, 0, 2, 3).reshape(3, -1).astype(np.float64) / 255.0
        self.frames += len(frames)
        self.pixels += channels.shape[1]
        self.sum += channels.sum(1)
        self.sum_of_squares += np.square(channels).sum(1)
        self.min = np.minimum(self.min, channels.min(1))
        self.max = np.maximum(self.max, channels.max(1))

    def result(self) -> dict[str, list]:
        mean = self.sum / self.pixels
        std = np.sqrt(np.maximum(self.sum_of_squares / self.pixels - mean**2, 0.0))
        values = {"min": self.min, "max": self.max, "mean": mean, "std": std}
        return {name: v.reshape(3, 1, 1).tolist() for name, v in values.items()} | {
            "count": [self.frames]
        }


_V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
_V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"


def _codec_name(encoder: str) -> str:
    """The codec an FFmpeg encoder writes (``libsvtav1`` -> ``av1``), as LeRobot records it."""
    import av

    return av.codec.Codec(encoder, "w").canonical_name


def _video_requests(
    src: Path,
    info: dict,
    v3: bool,
    feature: str,
    episode_ids: np.ndarray,
    steps: list[np.ndarray],
    records: dict,
    *,
    tolerance_s: float,
) -> dict[Path, list[tuple[int, np.ndarray]]]:
    """``{video file: [(episode position, [L] seconds in the file)]}``: where each episode's
    frames of ``feature`` lie, its steps' ``timestamp`` shifted by its ``from_timestamp`` in
    a v3.0 file (several episodes a file) or as they are in a v2.1 one (one a file).

    In a v3.0 file an episode's ``[from_timestamp, to_timestamp)`` must last its ``L``
    steps at the dataset's fps and hold every step's time (within ``tolerance_s``): with
    several episodes a file, a ``from_timestamp`` a whole number of frames off would match
    a neighbour's frames and pass the frame-by-frame check. Both ends off by the same
    whole number of frames cannot be told from the truth.
    """
    template = info.get("video_path") or (_V3_VIDEO_PATH if v3 else _V21_VIDEO_PATH)
    requests: dict[Path, list] = {}
    for position, (episode_id, times) in enumerate(zip(episode_ids, steps, strict=True)):
        record = records.get(int(episode_id), {})
        times = np.asarray(times, np.float64)
        if v3:
            where = f"{src / 'meta/episodes'}: episode {int(episode_id)}"
            prefix = f"videos/{feature}"
            keys = [
                f"{prefix}/{k}"
                for k in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
            ]
            if any(key not in record for key in keys):
                raise ValueError(
                    f"{where} lacks {keys}: where its {feature} frames are is unknown."
                )
            chunk, file, start, end = (record[key] for key in keys)
            for key, value in ((keys[2], start), (keys[3], end)):
                if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                    raise ValueError(f"{where}'s {key} must be finite seconds >= 0, got {value!r}.")
            duration = len(times) / float(info["fps"])
            if abs((end - start) - duration) > tolerance_s:
                raise ValueError(
                    f"{where}: {keys[2]} {start} to {keys[3]} {end} is {end - start:.6f} s, but "
                    f"its {len(times)} steps at {info['fps']} fps last {duration:.6f} s."
                )
            if times.min() < -tolerance_s or start + times.max() >= end + tolerance_s:
                raise ValueError(
                    f"{where}: its timestamps {times.min():.6f} to {times.max():.6f} s fall "
                    f"outside its {feature} frames' [{keys[2]}, {keys[3]}) = [{start}, {end})."
                )
            path = src / template.format(
                video_key=feature, chunk_index=int(chunk), file_index=int(file)
            )
        else:
            chunk, start = int(episode_id) // int(info.get("chunks_size", 1000)), 0.0
            path = src / template.format(
                video_key=feature, episode_chunk=chunk, episode_index=int(episode_id)
            )
        requests.setdefault(path, []).append((position, times + start))
    return requests


def _read_info(src: Path) -> dict:
    path = src / "meta" / "info.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: not found; is {src} a LeRobot dataset?")
    info = read_json(path)
    if not isinstance(info, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(info).__name__}.")
    for field, kind in (("codebase_version", str), ("fps", (int, float)), ("features", dict)):
        if not isinstance(info.get(field), kind):
            raise ValueError(
                f"{path}: field {field!r} is missing or malformed: {info.get(field)!r}."
            )
    if not (math.isfinite(info["fps"]) and info["fps"] > 0):
        raise ValueError(f"{path}: fps must be finite and > 0, got {info['fps']}.")
    if not info["codebase_version"].startswith(("v3", "v2.1")):
        raise ValueError(
            f"{path}: codebase_version {info['codebase_version']!r} is neither v3.x nor v2.1."
        )
    if info["fps"] <= 0:
        raise ValueError(f"{path}: fps must be positive, got {info['fps']}.")
    return info


def _width(feature: dict) -> int:
    return int(np.prod(feature.get("shape") or [1]))


def _column(table, name: str, width: int | None, path: Path) -> np.ndarray:
    """A column as ``[frames, width]`` (list columns) or ``[frames]`` (scalars)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    column = table.column(name).combine_chunks()
    if column.null_count:
        raise ValueError(f"{path}: column {name!r} holds {column.null_count} null value(s).")
    if (
        width is None
        or not pa.types.is_list(column.type)
        and not pa.types.is_fixed_size_list(column.type)
    ):
        values = column.to_numpy(zero_copy_only=False)
        return values.reshape(-1, 1).astype(np.float64) if width is not None else values
    sizes = pc.list_value_length(column).to_numpy(zero_copy_only=False)
    if len(sizes) and (sizes != width).any():
        first = int(np.flatnonzero(sizes != width)[0])
        raise ValueError(
            f"{path}: column {name!r} row {first} holds {sizes[first]} values, but info.json "
            f"declares {width}."
        )
    return column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), width)


def _read_tasks(src: Path, v3: bool) -> dict[int, str]:
    import pyarrow.parquet as pq

    path = src / "meta" / ("tasks.parquet" if v3 else "tasks.jsonl")
    if not path.exists():
        raise FileNotFoundError(f"{path}: not found.")
    if v3:
        records = pq.read_table(path).to_pylist()
    else:
        records = _read_jsonl(path)
    tasks = {}
    for record in records:
        # pandas writes the task string, LeRobot's table index, as "__index_level_0__"
        text = record.get("task", record.get("__index_level_0__"))
        if not isinstance(text, str) or "task_index" not in record:
            raise ValueError(f"{path}: a row lacks its task string or task_index: {record}.")
        tasks[int(record["task_index"])] = text
    return tasks


def _read_episode_records(src: Path, v3: bool) -> dict[int, dict]:
    """``{episode_index: record}`` of the episode metadata, each with its ``length``."""
    import pyarrow.parquet as pq

    meta = src / "meta"
    if v3:
        files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise FileNotFoundError(f"{meta / 'episodes'}: no episode metadata parquet.")
        records = [record for path in files for record in pq.read_table(path).to_pylist()]
    else:
        path = meta / "episodes.jsonl"
        if not path.exists():
            raise FileNotFoundError(f"{path}: not found.")
        records = _read_jsonl(path)
    by_index = {}
    for record in records:
        if "episode_index" not in record or "length" not in record:
            raise ValueError(
                f"{meta}: an episode record lacks episode_index or length: {sorted(record)}."
            )
        by_index[int(record["episode_index"])] = record
    return by_index


def _stats_bounds(src: Path, action_dim: int) -> tuple[list[float], list[float]] | None:
    path = src / "meta" / "stats.json"
    if not path.exists():
        return None
    stats = read_json(path)
    action = stats.get("action", {}) if isinstance(stats, dict) else {}
    if "min" not in action or "max" not in action:
        return None
    low, high = np.ravel(action["min"]).tolist(), np.ravel(action["max"]).tolist()
    if len(low) != action_dim or len(high) != action_dim:
        raise ValueError(
            f"{path}: action min/max hold {len(low)}/{len(high)} values for {action_dim} dims."
        )
    return low, high


def _list_array(values: np.ndarray):
    import pyarrow as pa

    return pa.FixedSizeListArray.from_arrays(
        pa.array(values.astype(np.float32).ravel()), values.shape[1]
    )


def _read_jsonl(path: Path) -> list:
    """The records of a JSON-lines file; a line that does not parse names the file and line."""
    records = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip():
            try:
                records.append(json.loads(line))
            except ValueError as error:
                raise ValueError(f"{path}, line {number}: not valid JSON ({error}).") from None
    return records
