"""benchmarks/render_tessellation.py renders the scene at the setting it names: MuJoCo's default against the
scene's own (``kf_lab.scene.QUALITY``) and the candidates."""

import importlib
from pathlib import Path

import kf_lab
import kf_lab.env

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def tessellation(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    monkeypatch.setattr(kf_lab.env, "scene_xml", kf_lab.env.scene_xml)  # undone after the test
    return importlib.import_module("render_tessellation")


def stacks() -> int:
    env = kf_lab.LabEnv("tip_attachment", obs_mode="state")
    count = int(env.model.vis.quality.numstacks)
    env.close()
    return count


def test_each_setting_reaches_the_model(tessellation):
    assert stacks() == 4  # the scene's own
    tessellation.with_quality(tessellation.DEFAULT_QUALITY)
    assert stacks() == 16  # MuJoCo's default
    tessellation.with_quality('<quality numslices="12" numstacks="1"/>')
    assert stacks() == 1
