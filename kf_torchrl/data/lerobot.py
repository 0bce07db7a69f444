"""Demo sets as LeRobot datasets and back: ``export_lerobot`` writes one, ``import_lerobot`` reads one into a demo set.

Written and read: LeRobot's dataset format at codebase version **v3.0** (``CODEBASE_VERSION``), the format that
LeRobot 0.4 and later write and read, laid out as LeRobot lays it out::

    meta/info.json                  codebase_version, fps, features (dtype, shape, names), totals, path templates
    meta/tasks.parquet              one row per task string (the pandas index ``task``) with its ``task_index``
    meta/episodes/chunk-000/file-000.parquet
                                    per episode: episode_index, tasks, length, data/chunk_index, data/file_index,
                                    dataset_from_index, dataset_to_index, stats/<feature>/<stat>, meta/episodes/...
    meta/stats.json                 per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
    meta/kf_torchrl.json            the demo set's own metadata and key names (LeRobot reads no such file)
    data/chunk-000/file-000.parquet one row per frame, one row group per episode, a new file past 100 MB

How a demo episode (``kf_torchrl.data.demos``) maps to LeRobot features:

=====================  ==============================  ============================================================
demo key               LeRobot feature                 how
=====================  ==============================  ============================================================
``image``              ``observation.images.front``    dtype ``image``: PNG bytes inside the parquet (lossless)
``wrist_image``        ``observation.images.wrist``    dtype ``image``
``proprio``            ``observation.state``           its dtype and width
``action``             ``action``
``reward``             ``next.reward``                 shape (1,)
``is_last``            ``next.done``                   shape (1,): the episode's last frame
``is_terminal``        ``is_terminal``                 shape (1,): set on the last frame of a terminated episode
``stage``              ``stage``                       shape (1,)
``is_first``           ``frame_index == 0``
any other key ``k``    ``observation.k``
the ``instruction``    the task of every frame         ``task_index`` into ``meta/tasks.parquet``
=====================  ==============================  ============================================================

Every row of a demo episode is a frame, the final observation (its action zero) included, at ``fps`` frames per
second (the demo set's ``control_hz``, 10 for the lab tasks), so export then import gives the demo set back
exactly: the same keys, dtypes, values, episode boundaries and metadata. Images are stored as LeRobot's ``image``
features (PNG, lossless) rather than its default MP4 video, which is lossy. Import also reads datasets that LeRobot
recorded: ``video`` features are decoded with PyAV (``av``) into the frames LeRobot's decoder returns, a dataset
without ``next.reward`` gets zero rewards (the online recipe relabels demo rewards anyway), without ``stage`` the
stage ``-1`` (unknown), and the last frame's action is kept as recorded (the demo format uses no action of a last
row).

The ``lerobot`` package itself is not used because it does not install beside this project's pinned torch 2.13
(CPU) on Python 3.11: lerobot 0.5 and later require Python 3.12, 0.4.x caps torch below 2.11 (pip would replace
the CPU torch with a multi-GB CUDA build) and 0.3.x needs gymnasium < 1.0. TorchRL's
``LeRobotExperienceReplay`` reads LeRobot datasets from the Hugging Face Hub only and does not write them. So the
files are written with pyarrow, pandas (for ``meta/tasks.parquet``, as LeRobot writes it) and Pillow, the same
libraries LeRobot writes them with (the ``lerobot`` extra: ``pip install .[lerobot]``), and were checked against
LeRobot 0.4.4's own ``LeRobotDataset`` (docs/lerobot.md).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from .demos import FORMAT, VERSION, DemoFormatError, DemoSet, DemoWriter, load_demos

CODEBASE_VERSION = "v3.0"
CAMERAS = {"image": "observation.images.front", "wrist_image": "observation.images.wrist"}
"""The demo set's cameras and the LeRobot features they become (``cameras=`` maps others)."""
STATE = "observation.state"
_FEATURES = {"proprio": STATE, "action": "action", "reward": "next.reward", "is_last": "next.done"}
_FEATURES |= {"is_terminal": "is_terminal", "stage": "stage"}
# LeRobot's own per-frame columns (lerobot.utils.constants.DEFAULT_FEATURES), after the dataset's features.
_DEFAULT_FEATURES = {
    name: {"dtype": dtype, "shape": [1], "names": None}
    for name, dtype in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    )
}
_CHUNKS_SIZE, _DATA_FILES_MB, _VIDEO_FILES_MB = 1000, 100, 200  # LeRobot's defaults for a new dataset
_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
SIDECAR = "meta/kf_torchrl.json"
_PNG_LEVEL = 6  # LeRobot's PNG compression for ``image`` features


class LeRobotFormatError(DemoFormatError):
    """A LeRobot dataset that cannot be imported: not v3.0, a required feature missing, files missing or corrupt.

    Examples:
        >>> import json, os, tempfile
        >>> root = tempfile.mkdtemp()
        >>> os.makedirs(f"{root}/meta")
        >>> info = {"codebase_version": "v3.0", "fps": 10, "features": {"action": {"dtype": "float32",
        ...         "shape": [7], "names": None}}}
        >>> _ = open(f"{root}/meta/info.json", "w").write(json.dumps(info))
        >>> import_lerobot(root, f"{root}/demos")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        kf_torchrl.data.lerobot.LeRobotFormatError: ...lacks the features ['observation.images.front', ...
        >>> issubclass(LeRobotFormatError, DemoFormatError)
        True
    """


def _libraries():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
        from PIL import Image
    except ImportError as error:
        raise ImportError(
            f"LeRobot datasets need pyarrow and Pillow ({error}); install them with pip install 'kf_torchrl[lerobot]'"
        ) from None
    return pa, pq, Image


def _numpy_dtype(dtype: torch.dtype) -> str:
    return str(torch.empty(0, dtype=dtype).numpy().dtype)


def _feature_names(episode: TensorDict, cameras: dict) -> dict:
    """Demo key -> LeRobot feature name and spec, in LeRobot's order (cameras first, LeRobot's columns last)."""
    keys = list(episode.keys(include_nested=True, leaves_only=True))
    nested = [key for key in keys if not isinstance(key, str)]
    dotted = [key for key in keys if isinstance(key, str) and ("." in key or "/" in key)]
    if nested or dotted:
        raise ValueError(f"LeRobot feature names come from flat demo keys without '.' or '/'; got {nested + dotted}")
    order = [*cameras, *_FEATURES]
    keys = [key for key in order if key in keys] + sorted(key for key in keys if key not in order and key != "is_first")
    features = {}
    for key in keys:
        value = episode.get(key)
        if key in cameras:
            if value.dtype != torch.uint8 or value.ndim != 4 or value.shape[-1] != 3:
                raise ValueError(f"camera {key!r} must be uint8 frames of shape (T, H, W, 3), got {value.shape}")
            spec = {"dtype": "image", "shape": list(value.shape[1:]), "names": ["height", "width", "channels"]}
        elif value.ndim > 2:
            raise ValueError(f"{key!r} has shape {tuple(value.shape)}: only cameras may have more than one axis")
        else:
            spec = {"dtype": _numpy_dtype(value.dtype), "shape": list(value.shape[1:]) or [1], "names": None}
        features[key] = (cameras.get(key) or _FEATURES.get(key) or f"observation.{key}", spec)
    return features


def _arrow_type(pa, spec: dict):
    if spec["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    scalar = pa.from_numpy_dtype(np.dtype(spec["dtype"]))
    return scalar if spec["shape"] == [1] else pa.list_(pa.field("element", scalar), spec["shape"][0])


def _hf_feature(spec: dict) -> dict:
    """The feature as Hugging Face ``datasets`` records it in a parquet schema (what LeRobot's files carry)."""
    if spec["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": spec["dtype"], "_type": "Value"}
    return value if spec["shape"] == [1] else {"feature": value, "length": spec["shape"][0], "_type": "List"}


def _png(image: np.ndarray, Image) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG", compress_level=_PNG_LEVEL)
    return buffer.getvalue()


def _episode_table(pa, Image, episode, index: int, start: int, task: int, features: dict, schema, fps: int):
    """One episode's frames as an arrow table of ``schema``: images as PNG bytes, LeRobot's own columns added."""
    frames = int(episode.batch_size[0])
    columns = {}
    for key, (name, spec) in features.items():
        values = episode.get(key).numpy()
        if spec["dtype"] == "image":
            data = [_png(frame, Image) for frame in values]
            paths = [f"frame-{t:06d}.png" for t in range(frames)]  # LeRobot keeps the file name it embedded
            columns[name] = pa.StructArray.from_arrays(
                [pa.array(data, pa.binary()), pa.array(paths, pa.string())], fields=list(schema.field(name).type)
            )
        elif spec["shape"] == [1]:
            columns[name] = pa.array(values.reshape(frames), schema.field(name).type)
        else:
            flat = pa.array(values.reshape(-1), schema.field(name).type.value_type)
            columns[name] = pa.FixedSizeListArray.from_arrays(flat, type=schema.field(name).type)
    steps = np.arange(frames)
    columns["timestamp"] = pa.array((steps / fps).astype(np.float32))
    columns["frame_index"] = pa.array(steps)
    columns["episode_index"] = pa.array(np.full(frames, index))
    columns["index"] = pa.array(start + steps)
    columns["task_index"] = pa.array(np.full(frames, task))
    return pa.Table.from_pydict(columns, schema=schema)


def _numeric_stats(values: np.ndarray) -> dict:
    """LeRobot's per-feature statistics over frames (axis 0), kept as arrays of the feature's shape."""
    values = values.reshape(len(values), -1)
    real = values.astype(np.float64)
    stats = {
        "min": values.min(axis=0),
        "max": values.max(axis=0),
        "mean": real.mean(axis=0),
        "std": real.std(axis=0),
        "count": np.array([len(values)]),
    }
    for q, level in zip(_QUANTILES, np.quantile(real, _QUANTILES, axis=0)):
        stats[f"q{round(q * 100):02d}"] = level
    return stats


def _histogram(frames: np.ndarray) -> np.ndarray:
    """Per-channel counts of the 256 pixel values of uint8 frames (T, H, W, C): exact image stats, cheaply."""
    channels = frames.reshape(-1, frames.shape[-1])
    return np.stack([np.bincount(channels[:, c], minlength=256) for c in range(channels.shape[1])])


def _image_stats(histogram: np.ndarray, images: int) -> dict:
    """LeRobot's image statistics: per channel, of pixels scaled to [0, 1], shaped (C, 1, 1); count in images."""
    levels = np.arange(256) / 255.0
    total = histogram.sum(axis=1)
    mean = histogram @ levels / total
    cumulative = np.cumsum(histogram, axis=1)

    def quantile(q):  # numpy's linear interpolation between the two ranks either side of q (n - 1)
        rank = q * (total - 1)
        low = np.array([np.searchsorted(c, r, side="right") for c, r in zip(cumulative, np.floor(rank))])
        high = np.array([np.searchsorted(c, r, side="right") for c, r in zip(cumulative, np.ceil(rank))])
        return (levels[low] + (levels[high] - levels[low]) * (rank - np.floor(rank))).reshape(-1, 1, 1)

    stats = {
        "min": levels[np.argmax(histogram > 0, axis=1)].reshape(-1, 1, 1),
        "max": levels[255 - np.argmax(histogram[:, ::-1] > 0, axis=1)].reshape(-1, 1, 1),
        "mean": mean.reshape(-1, 1, 1),
        "std": np.sqrt(np.maximum(histogram @ levels**2 / total - mean**2, 0.0)).reshape(-1, 1, 1),
        "count": np.array([images]),
    }
    return stats | {f"q{round(q * 100):02d}": quantile(q) for q in _QUANTILES}


def _columns_stats(columns: dict, specs: dict) -> dict:
    """Stats of every feature from its column (arrays, or ``(histogram, images)`` for cameras)."""
    return {
        name: _image_stats(*columns[name]) if specs[name]["dtype"] == "image" else _numeric_stats(columns[name])
        for name in specs
    }


def _stats_columns(episode, index: int, start: int, task: int, features: dict, fps: int) -> dict:
    frames = int(episode.batch_size[0])
    columns = {
        name: (_histogram(episode.get(key).numpy()), frames) if spec["dtype"] == "image" else episode.get(key).numpy()
        for key, (name, spec) in features.items()
    }
    steps = np.arange(frames)
    columns |= {"timestamp": (steps / fps).astype(np.float32), "frame_index": steps}
    columns |= {"episode_index": np.full(frames, index), "index": start + steps, "task_index": np.full(frames, task)}
    return columns


def _merge_columns(total: dict | None, columns: dict) -> dict:
    if total is None:
        return columns
    return {
        name: (value[0] + columns[name][0], value[1] + columns[name][1])
        if isinstance(value, tuple)
        else np.concatenate([value, columns[name]])
        for name, value in total.items()
    }


def _tasks(demos: DemoSet, instruction: str | None) -> list[str]:
    """Each episode's task string: ``instruction``, else the metadata's per-episode ``instructions`` (a set imported
    from several tasks) or its ``instruction``."""
    if instruction is not None:
        return [instruction] * len(demos)
    per_episode = demos.metadata.get("instructions")
    if per_episode is not None:
        if len(per_episode) != len(demos):
            raise ValueError(f"the metadata's instructions name {len(per_episode)} episodes, the set has {len(demos)}")
        return list(per_episode)
    if "instruction" not in demos.metadata:
        raise ValueError(f"the demos at {demos.path} record no instruction (LeRobot's task); pass instruction=")
    return [demos.metadata["instruction"]] * len(demos)


def _info(features: dict, fps: int, frames: int, episodes: int, tasks: int, robot_type: str | None) -> dict:
    """``meta/info.json`` with the fields, in the order, of LeRobot's ``DatasetInfo.to_dict``."""
    return {
        "codebase_version": CODEBASE_VERSION,
        "fps": fps,
        "features": {name: spec for name, spec in features.values()} | _DEFAULT_FEATURES,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": tasks,
        "chunks_size": _CHUNKS_SIZE,
        "data_files_size_in_mb": _DATA_FILES_MB,
        "video_files_size_in_mb": _VIDEO_FILES_MB,
        "data_path": _DATA_PATH,
        "video_path": None,
        "robot_type": robot_type,
        "splits": {"train": f"0:{episodes}"},
    }


def _flatten_stats(stats: dict) -> dict:
    return {f"stats/{name}/{stat}": value.tolist() for name, values in stats.items() for stat, value in values.items()}


class _DataFiles:
    """LeRobot's data files: one ParquetWriter at a time, one row group per episode, a new file (then a new chunk
    of ``_CHUNKS_SIZE`` files) once the next episode would take the file past ``_DATA_FILES_MB``."""

    def __init__(self, pq, root: Path, schema):
        self.pq, self.root, self.schema = pq, root, schema
        self.chunk, self.file, self.writer, self.frames = 0, 0, None, 0

    def write(self, table) -> tuple[int, int]:
        if self.writer is not None:
            size = Path(self.writer.where).stat().st_size / 2**20
            if size + size / self.frames * table.num_rows >= _DATA_FILES_MB:
                self.close()
                self.chunk, self.file = (
                    (self.chunk + 1, 0) if self.file == _CHUNKS_SIZE - 1 else (self.chunk, self.file + 1)
                )
        if self.writer is None:
            path = self.root / _DATA_PATH.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = self.pq.ParquetWriter(path, schema=self.schema, compression="snappy", use_dictionary=True)
            self.frames = 0
        self.writer.write_table(table)
        self.frames += table.num_rows
        return self.chunk, self.file

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def export_lerobot(
    demos: DemoSet | str | Path,
    root: str | Path,
    *,
    cameras: dict[str, str] | None = None,
    fps: int | None = None,
    instruction: str | None = None,
    robot_type: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Writes a demo set as a LeRobot dataset (codebase version v3.0, images as lossless ``image`` features).

    Args:
        demos: a loaded demo set, or the path of one.
        root: the dataset directory to create; it is complete or absent (written beside it, then moved in place).
        cameras: demo key -> LeRobot feature for the cameras (default ``CAMERAS``: ``image`` and ``wrist_image`` to
            ``observation.images.front`` and ``observation.images.wrist``).
        fps: frames per second (default the demo set's ``control_hz``, else 10).
        instruction: the task string of every episode (default the demo set's ``instruction``).
        robot_type: LeRobot's ``robot_type`` field.
        overwrite: replace a dataset at ``root`` once the new one is complete.

    Returns:
        ``root``.

    Examples:
        >>> import numpy as np, tempfile
        >>> from kf_torchrl.data import DemoWriter, make_episode
        >>> folder = tempfile.mkdtemp()
        >>> obs = [{"image": np.zeros((4, 4, 3), np.uint8), "wrist_image": np.ones((2, 2, 3), np.uint8),
        ...         "proprio": np.zeros(7, np.float32)} for _ in range(3)]
        >>> with DemoWriter(f"{folder}/demos", metadata={"instruction": "open the dish"}) as writer:
        ...     writer.add_episode(make_episode(obs, np.ones((2, 7)), np.zeros(2), terminated=True))
        >>> root = export_lerobot(f"{folder}/demos", f"{folder}/lerobot")
        >>> info = lerobot_info(root)
        >>> info["codebase_version"], info["fps"], info["total_frames"]
        ('v3.0', 10, 3)
        >>> info["features"]["observation.state"]
        {'dtype': 'float32', 'shape': [7], 'names': None}
    """
    pa, pq, Image = _libraries()
    try:
        import pandas as pd  # meta/tasks.parquet, as LeRobot writes it
    except ImportError as error:
        raise ImportError(f"{error}; install it with pip install 'kf_torchrl[lerobot]'") from None

    demos = demos if isinstance(demos, DemoSet) else load_demos(demos)
    root, cameras = Path(root), CAMERAS if cameras is None else cameras
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} already exists; pass overwrite=True to replace it once the new one is complete")
    fps = int(fps or demos.metadata.get("control_hz", 10))
    features, tasks = _feature_names(demos[0], cameras), _tasks(demos, instruction)
    unique = list(dict.fromkeys(tasks))
    specs = {name: spec for name, spec in features.values()} | _DEFAULT_FEATURES
    hf = {"info": {"features": {name: _hf_feature(spec) for name, spec in specs.items()}}}
    schema = pa.schema([(name, _arrow_type(pa, spec)) for name, spec in specs.items()]).with_metadata(
        {"huggingface": json.dumps(hf)}
    )
    partial = root.with_name(f".{root.name}.partial-{uuid.uuid4().hex[:8]}")
    try:
        (partial / "meta").mkdir(parents=True)
        rows, total, start = _write_data(pa, pq, Image, partial, demos, cameras, features, tasks, schema, fps)
        _write_meta(pa, pq, pd, partial, rows, unique, _columns_stats(total, specs))
        (partial / "meta" / "info.json").write_text(
            json.dumps(_info(features, fps, start, len(demos), len(unique), robot_type), indent=4, ensure_ascii=False)
        )
        sidecar = {"format": FORMAT, "version": VERSION, "metadata": demos.metadata}
        sidecar["keys"] = {name: key for key, (name, _) in features.items()}
        (partial / SIDECAR).write_text(json.dumps(sidecar, indent=1))
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return _replace(partial, root)


def _write_data(pa, pq, Image, root: Path, demos: DemoSet, cameras: dict, features: dict, tasks: list, schema, fps):
    """The data files, episode by episode; returns the episodes table's rows, every frame's stats columns and the
    number of frames."""
    specs = {name: spec for name, spec in features.values()} | _DEFAULT_FEATURES
    unique = list(dict.fromkeys(tasks))
    data, rows, total, start = _DataFiles(pq, root, schema), [], None, 0
    try:
        for index, episode in enumerate(demos):
            if _feature_names(episode, cameras) != features:
                raise ValueError(f"episode {index} of {demos.path} has other keys, shapes or dtypes than episode 0")
            task = unique.index(tasks[index])
            chunk, file = data.write(_episode_table(pa, Image, episode, index, start, task, features, schema, fps))
            columns = _stats_columns(episode, index, start, task, features, fps)
            total = _merge_columns(total, columns)
            frames = int(episode.batch_size[0])
            rows.append(
                {"episode_index": index, "tasks": [tasks[index]], "length": frames, "data/chunk_index": chunk}
                | {"data/file_index": file, "dataset_from_index": start, "dataset_to_index": start + frames}
                | _flatten_stats(_columns_stats(columns, specs))
                | {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            )
            start += frames
    finally:
        data.close()
    return rows, total, start


def _write_meta(pa, pq, pd, root: Path, rows: list, tasks: list, stats: dict) -> None:
    """The episodes table (row groups of 10 episodes, as LeRobot buffers them), the tasks table and the stats."""
    path = root / _EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True)
    table = pa.Table.from_pydict({name: [row[name] for row in rows] for name in rows[0]})
    pq.write_table(table, path, compression="snappy", use_dictionary=True, row_group_size=10)
    frame = pd.DataFrame({"task_index": range(len(tasks))}, index=pd.Index(tasks, name="task"))
    frame.to_parquet(root / "meta" / "tasks.parquet")
    serialised = {name: {stat: value.tolist() for stat, value in values.items()} for name, values in stats.items()}
    (root / "meta" / "stats.json").write_text(json.dumps(serialised, indent=4))


def _replace(partial: Path, root: Path) -> Path:
    old = None
    if root.exists():
        old = root.with_name(f".{root.name}.old-{uuid.uuid4().hex[:8]}")
        os.replace(root, old)
    os.replace(partial, root)
    if old is not None:
        shutil.rmtree(old)
    return root


def lerobot_info(root: str | Path) -> dict:
    """A LeRobot dataset's ``meta/info.json``, checked: codebase version v3.x, fps and features present.

    Raises:
        LeRobotFormatError: naming the file, for a missing or corrupt ``info.json`` or another codebase version.

    Examples:
        >>> import tempfile
        >>> lerobot_info(tempfile.mkdtemp())  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        kf_torchrl.data.lerobot.LeRobotFormatError: .../meta/info.json: not found; ... is not a LeRobot dataset
    """
    path = Path(root) / "meta" / "info.json"
    if not path.is_file():
        raise LeRobotFormatError(f"{path}: not found; {root} is not a LeRobot dataset")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise LeRobotFormatError(f"{path}: corrupt ({error})") from None
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        hint = " (LeRobot converts v2.1 datasets: python -m lerobot.scripts.convert_dataset_v21_to_v30)"
        raise LeRobotFormatError(
            f"{path}: codebase version {version or 'missing'}; this reads {CODEBASE_VERSION}"
            + hint * (version == "v2.1")
        )
    missing = [field for field in ("fps", "features") if field not in info]
    if missing:
        raise LeRobotFormatError(f"{path}: no {missing}")
    return info


def _import_keys(info: dict, cameras: dict | None, sidecar: dict, root: Path) -> dict:
    """LeRobot feature -> demo key, for what is imported; the required features checked first."""
    features = info["features"]
    exported = sidecar.get("keys", {})
    if cameras is None:
        cameras = {
            key: name for name, key in exported.items() if features.get(name, {}).get("dtype") in ("image", "video")
        }
        cameras = cameras or CAMERAS
    required = {name: key for key, name in cameras.items()} | {STATE: "proprio", "action": "action"}
    missing = [name for name in required if name not in features]
    if missing:
        raise LeRobotFormatError(
            f"{root}: the dataset lacks the features {missing} that a demo set needs (as "
            f"{[required[name] for name in missing]}); it has {sorted(features)}. Other camera names map with "
            "cameras={'image': 'observation.images.<front camera>', 'wrist_image': 'observation.images.<wrist>'}"
        )
    keys = dict(required)
    known = {name: key for key, name in _FEATURES.items() if key not in ("is_last",)}
    for name, spec in features.items():
        if name in keys or name in _DEFAULT_FEATURES or spec["dtype"] in ("string", "language"):
            continue
        if name in exported:
            keys[name] = exported[name]
        elif name in known:
            keys[name] = known[name]
        elif name.startswith("observation."):
            keys[name] = name.removeprefix("observation.").replace(".", "_")
    return keys


def _read_table(pq, path: Path, columns: list | None = None):
    if not path.is_file():
        raise LeRobotFormatError(f"{path}: missing")
    try:
        return pq.read_table(path, columns=columns)
    except Exception as error:  # pyarrow raises several kinds for a damaged file; all mean the same here
        raise LeRobotFormatError(f"{path}: cannot be read ({error})") from None


def _read_episodes(pq, root: Path) -> list[dict]:
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise LeRobotFormatError(f"{root / 'meta' / 'episodes'}: no episode metadata (chunk-*/file-*.parquet)")
    rows = []
    for file in files:
        table = _read_table(pq, file)
        names = [name for name in table.column_names if not name.startswith("stats/")]
        rows += table.select(names).to_pylist()
    return sorted(rows, key=lambda row: row["episode_index"])


def _read_tasks(pq, root: Path) -> dict[int, str]:
    """task_index -> task: the task is the pandas index, named ``task`` (LeRobot 0.5 on) or unnamed (0.4)."""
    table = _read_table(pq, root / "meta" / "tasks.parquet")
    name = next((n for n in ("task", "__index_level_0__") if n in table.column_names), None)
    if name is None or "task_index" not in table.column_names:
        raise LeRobotFormatError(f"{root / 'meta' / 'tasks.parquet'}: no task and task_index columns")
    return dict(zip(table["task_index"].to_pylist(), table[name].to_pylist()))


def _column_array(pa, column, spec: dict, Image, where: str) -> np.ndarray:
    """A parquet column of one episode as a numpy array of frames: images decoded, lists reshaped."""
    if spec["dtype"] == "image":
        frames = []
        for item in column.to_pylist():
            if not item or item.get("bytes") is None:
                raise LeRobotFormatError(f"{where}: an image without its bytes (images must be embedded)")
            frames.append(np.asarray(Image.open(io.BytesIO(item["bytes"])).convert("RGB")))
        return np.stack(frames)
    column = column.combine_chunks()
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type):
        values = column.flatten().to_numpy(zero_copy_only=False)
        return values.reshape(len(column), *spec["shape"]).astype(spec["dtype"], copy=False)
    return column.to_numpy(zero_copy_only=False).astype(spec["dtype"], copy=False)


def _video_frames(root: Path, info: dict, row: dict, name: str, frames: int) -> np.ndarray:
    """An episode's frames of video feature ``name``: those of its file from ``from_timestamp`` on, one per
    1 / fps, found the way LeRobot's decoder finds them (the nearest decoded frame to each timestamp)."""
    try:
        import av
    except ImportError:
        raise ImportError("video features need PyAV; install it with pip install 'kf_torchrl[lerobot]'") from None
    chunk, file = row[f"videos/{name}/chunk_index"], row[f"videos/{name}/file_index"]
    path = root / info["video_path"].format(video_key=name, chunk_index=chunk, file_index=file)
    if not path.is_file():
        raise LeRobotFormatError(f"{path}: missing (video of {name!r}, episode {row['episode_index']})")
    start, fps = float(row[f"videos/{name}/from_timestamp"]), info["fps"]
    wanted = start + np.arange(frames) / fps
    decoded, times = [], []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        container.seek(max(int(start / stream.time_base) - 1, 0), stream=stream, backward=True)
        for frame in container.decode(stream):
            if frame.time > wanted[-1] + 0.5 / fps:
                break
            if frame.time >= start - 0.5 / fps:
                decoded.append(frame.to_ndarray(format="rgb24"))
                times.append(frame.time)
    if not decoded:
        raise LeRobotFormatError(f"{path}: no frames from {start:.3f} s (episode {row['episode_index']})")
    nearest = np.abs(np.asarray(times)[None, :] - wanted[:, None]).argmin(axis=1)
    if np.abs(np.asarray(times)[nearest] - wanted).max() > 0.5 / fps:
        raise LeRobotFormatError(f"{path}: fewer than the {frames} frames of episode {row['episode_index']}")
    return np.stack([decoded[i] for i in nearest])


def _episode(pa, Image, root: Path, info: dict, table, row: dict, keys: dict, terminated: bool) -> TensorDict:
    """One LeRobot episode as a demo episode: its frames as rows, boundaries from the episode, flags filled in."""
    import pyarrow.compute as pc

    where = f"{root}, episode {row['episode_index']}"
    rows = table.filter(pc.equal(table["episode_index"], row["episode_index"])).sort_by("frame_index")
    frames = rows.num_rows
    if frames != row["length"] or frames < 2:
        raise LeRobotFormatError(f"{where}: {frames} frames in the data, {row['length']} in the episode metadata")
    data = {}
    for name, key in keys.items():
        spec = info["features"][name]
        if spec["dtype"] == "video":
            data[key] = _video_frames(root, info, row, name, frames)
        else:
            data[key] = _column_array(pa, rows[name], spec, Image, where)
    episode = TensorDict({key: torch.from_numpy(np.require(v, requirements="CW")) for key, v in data.items()}, [frames])
    last = torch.zeros(frames, dtype=torch.bool)
    last[-1] = True
    episode["is_first"], episode["is_last"] = last.flip(0), last
    if "reward" not in episode.keys():
        episode["reward"] = torch.zeros(frames)
    if "stage" not in episode.keys():
        episode["stage"] = torch.full((frames,), -1)
    episode["is_terminal"] = episode["is_terminal"].bool() if "is_terminal" in episode.keys() else last & terminated
    return episode


def _import_metadata(info: dict, keys: dict, sidecar: dict, tasks: list[str], defaults: dict | None) -> dict:
    """``defaults``, under the exported set's own metadata, under what the dataset itself says (its fps, camera
    sizes and tasks)."""
    metadata = dict(defaults or {}) | dict(sidecar.get("metadata", {}))
    metadata["control_hz"] = info["fps"]
    for name, key in keys.items():
        if key in CAMERAS:
            spec = info["features"][name]
            names = spec.get("names") or ["height", "width", "channels"]
            height, width = (spec["shape"][names.index(axis)] for axis in ("height", "width"))
            metadata[f"{key}_size"] = height if height == width else [height, width]
    if len(set(tasks)) == 1:
        metadata["instruction"] = tasks[0]
        metadata.pop("instructions", None)
    else:
        metadata["instructions"] = tasks  # several tasks: no one instruction (what the generator is trained on)
        metadata.pop("instruction", None)
    return metadata


def import_lerobot(
    root: str | Path,
    output: str | Path,
    *,
    cameras: dict[str, str] | None = None,
    metadata: dict | None = None,
    instruction: str | None = None,
    terminated: bool = True,
    overwrite: bool = False,
) -> DemoSet:
    """Reads a LeRobot dataset (codebase version v3.0) into a demo set at ``output`` and returns it loaded.

    A dataset that ``export_lerobot`` wrote comes back exactly (keys, dtypes, values, boundaries, metadata).

    Args:
        root: the LeRobot dataset directory (``meta/info.json``, ``meta/episodes/``, ``data/``...).
        output: the demo set directory to write (``DemoWriter``: complete or untouched).
        cameras: demo key -> LeRobot feature for the cameras (default: what the dataset was exported from, else
            ``CAMERAS``); ``image`` and ``wrist_image`` are what the recipes read.
        metadata: metadata for what the dataset does not record (e.g. the lab task's stage names); the exported
            set's own metadata, the dataset's fps (``control_hz``), camera sizes and task are written over it.
        instruction: the instruction of every episode, instead of the dataset's tasks.
        terminated: whether an episode without an ``is_terminal`` feature ended by termination (LeRobot records
            end at a success or where a person stops them) rather than by truncation.
        overwrite: replace a demo set at ``output`` once the new one is complete.

    Raises:
        LeRobotFormatError: for another codebase version, a required feature missing (``observation.state``,
            ``action`` and the two cameras), or a missing or damaged file, naming it.

    Examples:
        >>> import numpy as np, tempfile, torch
        >>> from kf_torchrl.data import DemoWriter, make_episode
        >>> folder = tempfile.mkdtemp()
        >>> rng = np.random.default_rng(0)
        >>> obs = [{"image": rng.integers(0, 255, (4, 4, 3), np.uint8), "wrist_image": np.ones((2, 2, 3), np.uint8),
        ...         "proprio": rng.normal(size=7).astype(np.float32)} for _ in range(3)]
        >>> with DemoWriter(f"{folder}/demos", metadata={"instruction": "open the dish"}) as writer:
        ...     writer.add_episode(make_episode(obs, np.ones((2, 7)), np.zeros(2), terminated=True))
        >>> demos = import_lerobot(export_lerobot(f"{folder}/demos", f"{folder}/lerobot"), f"{folder}/back")
        >>> demos.metadata["instruction"], len(demos[0]), torch.equal(demos[0]["image"], load_demos(
        ...     f"{folder}/demos")[0]["image"])
        ('open the dish', 3, True)
    """
    pa, pq, Image = _libraries()
    root = Path(root)
    info = lerobot_info(root)
    sidecar_file = root / SIDECAR
    sidecar = json.loads(sidecar_file.read_text()) if sidecar_file.is_file() else {}
    keys = _import_keys(info, cameras, sidecar, root)
    for name in keys:
        if keys[name] in CAMERAS and info["features"][name]["dtype"] not in ("image", "video"):
            raise LeRobotFormatError(f"{root}: feature {name!r} ({keys[name]}) is not an image or a video")
    task_names, episodes = _read_tasks(pq, root), _read_episodes(pq, root)
    tasks = [instruction or (row["tasks"] or [task_names.get(0, "")])[0] for row in episodes]
    files: dict[tuple, list] = {}
    for row in episodes:
        files.setdefault((row["data/chunk_index"], row["data/file_index"]), []).append(row)
    columns = [name for name in keys if info["features"][name]["dtype"] != "video"] + ["episode_index", "frame_index"]
    with DemoWriter(output, _import_metadata(info, keys, sidecar, tasks, metadata), overwrite=overwrite) as writer:
        for (chunk, file), rows in files.items():
            path = root / info.get("data_path", _DATA_PATH).format(chunk_index=chunk, file_index=file)
            table = _read_table(pq, path, columns)
            for row in rows:
                writer.add_episode(_episode(pa, Image, root, info, table, row, keys, terminated))
    return load_demos(output)
