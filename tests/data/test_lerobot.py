"""LeRobot datasets (codebase version v3.0): a demo set exports and imports back exactly, the files are laid out as
LeRobot writes them (checked field by field against LeRobot 0.4.4's own output when this was written: docs/lerobot.md),
datasets recorded by LeRobot import (other camera names, no reward, videos), and one that cannot be imported says
why."""

import json

import numpy as np
import pytest
import torch

import kf_torchrl.data.lerobot as lerobot_format
from kf_torchrl.data import (
    DemoWriter,
    LeRobotFormatError,
    export_lerobot,
    import_lerobot,
    lerobot_info,
    load_demos,
    make_episode,
)

pa = pytest.importorskip("pyarrow", reason="the lerobot extra")
pq = pytest.importorskip("pyarrow.parquet", reason="the lerobot extra")
pd = pytest.importorskip("pandas", reason="the lerobot extra")

INSTRUCTION = "remove the lid of the petri dish"
EPISODES = ((6, True), (9, False), (3, True))


def frames(rng, steps, shape, smooth):
    if not smooth:
        return [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(steps + 1)]
    # frames a lossy codec keeps close: a gradient that moves one pixel a step
    ramp = np.add.outer(np.arange(shape[0]), np.arange(shape[1])) * 4
    return [np.repeat(((ramp + 8 * t) % 256)[..., None], 3, axis=-1).astype(np.uint8) for t in range(steps + 1)]


def demo_set(path, sizes=((12, 16, 3), (8, 8, 3)), smooth=False, episodes=EPISODES):
    rng = np.random.default_rng(0)
    metadata = {"task": "toy", "instruction": INSTRUCTION, "control_hz": 10, "stages": ["Reach", "Grasp"]}
    metadata |= {"image_size": list(sizes[0][:2]), "wrist_image_size": sizes[1][0]}  # as collect_demos records them
    with DemoWriter(path, metadata=metadata) as writer:
        for steps, terminated in episodes:
            images, wrist = frames(rng, steps, sizes[0], smooth), frames(rng, steps, sizes[1], smooth)
            observations = [
                {
                    "image": images[t],
                    "wrist_image": wrist[t],
                    "proprio": rng.normal(size=7).astype(np.float32),
                    "object_state": rng.normal(size=3),  # float64: any other key keeps its dtype
                }
                for t in range(steps + 1)
            ]
            stages = np.minimum(np.arange(steps + 1) // 2, 3)
            writer.add_episode(
                make_episode(observations, rng.uniform(-1, 1, (steps, 7)), rng.normal(size=steps), terminated, stages)
            )
    return load_demos(path)


def assert_same_episodes(first, second, keys=None):
    assert first.lengths == second.lengths
    for a, b in zip(first, second):
        assert set(a.keys()) == set(b.keys())
        for key in keys or a.keys():
            assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key


def test_export_then_import_gives_the_demo_set_back_exactly(tmp_path, monkeypatch):
    monkeypatch.setattr(lerobot_format, "_DATA_FILES_MB", 1e-4)  # a new data file for every episode
    demos = demo_set(tmp_path / "demos")
    root = export_lerobot(demos, tmp_path / "lerobot")
    assert len(list((root / "data" / "chunk-000").glob("file-*.parquet"))) == 3
    back = import_lerobot(root, tmp_path / "back")
    assert_same_episodes(demos, back)  # arrays, dtypes, and is_first / is_last / is_terminal: the boundaries
    assert back.metadata == demos.metadata and back.metadata["instruction"] == INSTRUCTION
    assert [episode["is_terminal"][-1].item() for episode in back] == [True, False, True]
    with pytest.raises(FileExistsError):
        export_lerobot(demos, root)
    export_lerobot(demos, root, instruction="open it", overwrite=True)
    assert import_lerobot(root, tmp_path / "again").metadata["instruction"] == "open it"


def test_the_files_are_laid_out_as_lerobot_writes_them(tmp_path):
    demos = demo_set(tmp_path / "demos")
    root = export_lerobot(demos, tmp_path / "lerobot", robot_type="sim_arm")
    info = lerobot_info(root)
    assert set(info) == {
        *("codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks", "chunks_size"),
        *("data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path", "robot_type", "splits"),
    }
    assert (info["codebase_version"], info["fps"], info["total_episodes"], info["total_frames"]) == ("v3.0", 10, 3, 21)
    assert (info["total_tasks"], info["splits"], info["robot_type"], info["video_path"]) == (
        1,
        {"train": "0:3"},
        "sim_arm",
        None,
    )
    features = info["features"]
    assert list(features) == [
        *("observation.images.front", "observation.images.wrist", "observation.state", "action", "next.reward"),
        *("next.done", "is_terminal", "stage", "observation.object_state"),
        *("timestamp", "frame_index", "episode_index", "index", "task_index"),
    ]
    assert features["observation.images.front"] == {
        "dtype": "image",
        "shape": [12, 16, 3],
        "names": ["height", "width", "channels"],
    }
    assert features["observation.state"] == {"dtype": "float32", "shape": [7], "names": None}
    assert [features[name]["dtype"] for name in ("next.reward", "next.done", "stage", "observation.object_state")] == [
        "float32",
        "bool",
        "int64",
        "float64",
    ]
    data = pq.ParquetFile(root / "data" / "chunk-000" / "file-000.parquet")
    assert data.metadata.num_row_groups == 3  # one per episode
    schema = data.schema_arrow
    assert str(schema.field("observation.images.front").type) == "struct<bytes: binary, path: string>"
    assert str(schema.field("observation.state").type) == "fixed_size_list<element: float>[7]"
    hf = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["observation.images.front"] == {"_type": "Image"} and hf["action"]["_type"] == "List"
    table = data.read()
    assert table["index"].to_pylist() == list(range(21)) and set(table["task_index"].to_pylist()) == {0}
    np.testing.assert_array_equal(table["timestamp"].to_numpy()[:7], np.arange(7, dtype=np.float32) / 10)
    first = table["observation.images.front"][0].as_py()
    assert first["path"] == "frame-000000.png" and first["bytes"].startswith(b"\x89PNG")
    episodes = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert list(episodes[0])[:7] == [
        *("episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index"),
        "dataset_to_index",
    ]
    assert list(episodes[0])[-2:] == ["meta/episodes/chunk_index", "meta/episodes/file_index"]
    assert [(row["dataset_from_index"], row["dataset_to_index"], row["tasks"]) for row in episodes] == [
        (0, 7, [INSTRUCTION]),
        (7, 17, [INSTRUCTION]),
        (17, 21, [INSTRUCTION]),
    ]
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    assert tasks.index.name == "task" and tasks.loc[INSTRUCTION, "task_index"] == 0
    stats = json.loads((root / "meta" / "stats.json").read_text())
    state = torch.cat([episode["proprio"] for episode in demos]).double().numpy()
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0))
    np.testing.assert_allclose(stats["observation.state"]["q50"], np.quantile(state, 0.5, axis=0))
    pixels = torch.cat([episode["image"] for episode in demos]).reshape(-1, 3).double().numpy() / 255
    image = stats["observation.images.front"]
    np.testing.assert_allclose(np.array(image["std"]).reshape(3), pixels.std(0))
    np.testing.assert_allclose(np.array(image["q90"]).reshape(3), np.quantile(pixels, 0.9, axis=0))
    assert np.array(image["mean"]).shape == (3, 1, 1) and image["count"] == [21] and stats["next.done"]["max"] == [True]
    assert episodes[1]["stats/observation.state/count"] == [10]


def make_it_look_recorded_by_lerobot(root, drop):
    """What LeRobot's own recording gives: no sidecar of this project, fewer features, tasks in LeRobot 0.4's
    layout (an unnamed pandas index)."""
    (root / lerobot_format.SIDECAR).unlink()
    data = root / "data" / "chunk-000" / "file-000.parquet"
    pq.write_table(pq.read_table(data).drop_columns(drop), data)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"] = {name: spec for name, spec in info["features"].items() if name not in drop}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    pd.DataFrame({"task_index": [0]}, index=[INSTRUCTION]).to_parquet(root / "meta" / "tasks.parquet")


def test_a_dataset_recorded_by_lerobot_with_other_camera_names_imports(tmp_path):
    demos = demo_set(tmp_path / "demos")
    cameras = {"image": "observation.images.top", "wrist_image": "observation.images.hand"}
    root = export_lerobot(demos, tmp_path / "lerobot", cameras=cameras)
    make_it_look_recorded_by_lerobot(root, ["next.reward", "stage", "is_terminal", "observation.object_state"])
    with pytest.raises(LeRobotFormatError, match=r"lacks the features \['observation.images.front', 'observation"):
        import_lerobot(root, tmp_path / "refused")
    assert not (tmp_path / "refused").exists()
    back = import_lerobot(root, tmp_path / "back", cameras=cameras, terminated=False, metadata={"stages": ["A"]})
    for original, episode in zip(demos, back):
        assert set(episode.keys()) == set(original.keys()) - {"object_state"}
        for key in ("image", "wrist_image", "proprio", "action", "is_first", "is_last"):
            assert torch.equal(episode[key], original[key]), key
        assert not episode["reward"].any() and (episode["stage"] == -1).all() and not episode["is_terminal"].any()
    assert back.metadata == {
        "stages": ["A"],
        "control_hz": 10,
        "image_size": [12, 16],
        "wrist_image_size": 8,
        "instruction": INSTRUCTION,
    }


def test_datasets_that_cannot_be_imported_say_why(tmp_path):
    root = export_lerobot(demo_set(tmp_path / "demos"), tmp_path / "lerobot")
    info_file = root / "meta" / "info.json"
    info = json.loads(info_file.read_text())
    with pytest.raises(LeRobotFormatError, match="not a LeRobot dataset"):
        import_lerobot(tmp_path / "demos", tmp_path / "out")
    info_file.write_text(json.dumps({**info, "features": {k: v for k, v in info["features"].items() if k != "action"}}))
    with pytest.raises(LeRobotFormatError, match=r"lacks the features \['action'\] that a demo set needs .*'action'"):
        import_lerobot(root, tmp_path / "out")
    info_file.write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(LeRobotFormatError, match="codebase version v2.1; this reads v3.0.*convert_dataset_v21_to_v30"):
        import_lerobot(root, tmp_path / "out")
    info_file.write_text(json.dumps(info))
    (root / "data" / "chunk-000" / "file-000.parquet").unlink()
    with pytest.raises(LeRobotFormatError, match=r"file-000\.parquet: missing"):
        import_lerobot(root, tmp_path / "out")
    assert not (tmp_path / "out").exists()  # nothing half-written


def encode_videos(av, root, demos):
    """Turns the exported cameras into LeRobot's video features: one MP4 per camera, the episodes back to back,
    and per episode the file and the time span it takes there."""
    info = json.loads((root / "meta" / "info.json").read_text())
    episodes_file = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    episodes = pq.read_table(episodes_file)
    lengths = demos.lengths
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]) / 10
    for key, name in lerobot_format.CAMERAS.items():
        path = root / "videos" / name / "chunk-000" / "file-000.mp4"
        path.parent.mkdir(parents=True)
        with av.open(str(path), "w") as container:
            stream = container.add_stream("mpeg4", rate=10)
            stream.width, stream.height = demos[0][key].shape[2], demos[0][key].shape[1]
            stream.pix_fmt, stream.bit_rate = "yuv420p", 8_000_000
            for episode in demos:
                for frame in episode[key].numpy():
                    container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
            container.mux(stream.encode())
        info["features"][name]["dtype"] = "video"
        for column, values in (("chunk_index", [0] * len(lengths)), ("file_index", [0] * len(lengths))):
            episodes = episodes.append_column(f"videos/{name}/{column}", pa.array(values))
        episodes = episodes.append_column(f"videos/{name}/from_timestamp", pa.array(starts))
        episodes = episodes.append_column(f"videos/{name}/to_timestamp", pa.array(starts + np.array(lengths) / 10))
    info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    pq.write_table(episodes, episodes_file)
    data = root / "data" / "chunk-000" / "file-000.parquet"
    pq.write_table(pq.read_table(data).drop_columns(list(lerobot_format.CAMERAS.values())), data)


def test_video_features_import_frame_by_frame(tmp_path):
    av = pytest.importorskip("av", reason="the lerobot extra")
    demos = demo_set(tmp_path / "demos", sizes=((32, 48, 3), (16, 16, 3)), smooth=True)
    root = export_lerobot(demos, tmp_path / "lerobot")
    encode_videos(av, root, demos)
    back = import_lerobot(root, tmp_path / "back")
    for original, episode in zip(demos, back):
        for key in ("proprio", "action", "reward", "stage", "is_first", "is_last", "is_terminal", "object_state"):
            assert torch.equal(episode[key], original[key]), key
        for key in lerobot_format.CAMERAS:
            decoded, frames_ = episode[key].double(), original[key].double()
            assert decoded.shape == frames_.shape
            distance = ((decoded[:, None] - frames_[None]) ** 2).mean(dim=(2, 3, 4))
            assert torch.equal(distance.argmin(dim=1), torch.arange(len(frames_))), "each frame at its own time"
            assert (decoded - frames_).abs().mean() < 8  # lossy, unlike image features
