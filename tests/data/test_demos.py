import json

import numpy as np
import pytest
import torch
from tensordict import MemoryMappedTensor

from kf_torchrl.data import DemoFormatError, DemoWriter, load_demos, make_episode


def episode(steps=6, seed=0, terminated=True):
    rng = np.random.default_rng(seed)
    observations = [
        {
            "image": rng.integers(0, 255, (8, 8, 3), dtype=np.uint8),
            "wrist_image": rng.integers(0, 255, (4, 4, 3), dtype=np.uint8),
            "proprio": rng.normal(size=7).astype(np.float32),
        }
        for _ in range(steps + 1)
    ]
    return make_episode(
        observations,
        rng.uniform(-1, 1, (steps, 7)),
        rng.normal(size=steps),
        terminated,
        stages=np.minimum(np.arange(steps + 1) // 2, 3),
    )


def write(path, episodes, **kwargs):
    with DemoWriter(path, metadata={"task": "toy", "stages": ["A", "B"]}, **kwargs) as writer:
        for e in episodes:
            writer.add_episode(e)


def test_roundtrip_is_exact_and_memory_mapped(tmp_path):
    episodes = [episode(6, 0), episode(9, 1, terminated=False)]
    write(tmp_path / "demos", episodes)
    demos = load_demos(tmp_path / "demos")
    assert len(demos) == 2 and demos.lengths == [7, 10] and demos.metadata["stages"] == ["A", "B"]
    for saved, loaded in zip(episodes, demos):
        assert set(saved.keys()) == set(loaded.keys())
        for key in saved.keys():
            assert loaded[key].dtype == saved[key].dtype
            torch.testing.assert_close(loaded[key], saved[key], rtol=0, atol=0)
        assert isinstance(loaded["image"], MemoryMappedTensor), "images stay on disk"
    assert demos[1]["is_terminal"].sum() == 0 and demos[0]["is_terminal"][-1]


def test_truncated_corrupt_missing_and_empty_files_name_file_and_episode(tmp_path):
    write(tmp_path / "demos", [episode(6, 0), episode(6, 1)])
    image = tmp_path / "demos" / "episodes" / "000001" / "image.memmap"
    data = image.read_bytes()
    image.write_bytes(data[: len(data) // 2])
    with pytest.raises(DemoFormatError, match=r"image\.memmap: truncated.*episode 1"):
        load_demos(tmp_path / "demos")
    image.write_bytes(bytes([data[0] ^ 1]) + data[1:])
    with pytest.raises(DemoFormatError, match=r"image\.memmap: corrupt.*episode 1"):
        load_demos(tmp_path / "demos")
    load_demos(tmp_path / "demos", verify="size")  # same size: only the checksum can tell
    image.unlink()
    with pytest.raises(DemoFormatError, match=r"image\.memmap: missing.*episode 1"):
        load_demos(tmp_path / "demos")
    manifest = tmp_path / "demos" / "manifest.json"
    manifest.write_text("{not json")
    with pytest.raises(DemoFormatError, match="corrupt manifest"):
        load_demos(tmp_path / "demos")
    manifest.write_text(json.dumps({"format": "kf_torchrl.demos", "version": 1, "metadata": {}, "episodes": []}))
    with pytest.raises(DemoFormatError, match="empty"):
        load_demos(tmp_path / "demos")
    with pytest.raises(DemoFormatError, match="not a demo set"):
        load_demos(tmp_path / "nowhere")


def test_demo_shorter_than_the_keyframe_budget(tmp_path):
    write(tmp_path / "demos", [episode(12, 0), episode(5, 1)])
    with pytest.raises(DemoFormatError, match=r"000001: 6 rows, fewer than the 8 required \(episode 1"):
        load_demos(tmp_path / "demos", min_length=8)


def test_a_failed_run_overwrites_nothing(tmp_path):
    write(tmp_path / "demos", [episode(6, 0)])
    with pytest.raises(FileExistsError):
        DemoWriter(tmp_path / "demos")
    with pytest.raises(RuntimeError, match="crashed"):
        with DemoWriter(tmp_path / "demos", overwrite=True) as writer:
            writer.add_episode(episode(9, 1))
            raise RuntimeError("recording crashed")
    demos = load_demos(tmp_path / "demos")
    assert demos.lengths == [7]
    assert [p.name for p in tmp_path.iterdir()] == ["demos"], "the partial directory is cleaned up"
    write(tmp_path / "demos", [episode(9, 1)], overwrite=True)
    assert load_demos(tmp_path / "demos").lengths == [10]


def test_bad_episodes_are_refused(tmp_path):
    with pytest.raises(ValueError, match="T \\+ 1"):
        make_episode([{"proprio": np.zeros(7)}] * 3, np.zeros((3, 7)), np.zeros(3), True)
    bad = episode(4)
    bad["is_last"][1] = True
    writer = DemoWriter(tmp_path / "demos")
    with pytest.raises(ValueError, match="is_last"):
        writer.add_episode(bad)
    with pytest.raises(ValueError, match="missing the keys"):
        writer.add_episode(episode(4).exclude("reward"))
    with pytest.raises(DemoFormatError, match="no episode"):
        writer.close()
    assert not (tmp_path / "demos").exists()
    with pytest.raises(TypeError):
        DemoWriter(tmp_path / "other", metadata={"bad": object()})
