"""benchmarks/demo_reproducibility.py collects a draw's first demos as the pipeline does and compares them, and the
machine, with the records other machines kept."""

import importlib
import json
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def reproducibility(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    return importlib.import_module("demo_reproducibility")


def test_demos_made_again_match_this_machines_record_and_another_machines_show_where_they_differ(
    reproducibility, tmp_path, capsys
):
    cfg = reproducibility.Config(
        task="petri_dish_delidding", draw=0, demos=1, image_size=32, wrist_image_size=16, records_dir=tmp_path
    )
    assert reproducibility.main(reproducibility.Config(**{**vars(cfg), "keep": True})) == {}
    [kept] = tmp_path.glob("petri_dish_delidding_draw0_1demos_32px_16px/*.json")
    # a record from a machine whose renderer drew other images
    other = json.loads(kept.read_text())
    other["machine"]["mesa"] = "another version"
    other["manifest"]["episodes"][0]["keys"]['"image"']["crc32"] += 1
    (kept.parent / "other.json").write_text(json.dumps(other))
    capsys.readouterr()
    comparisons = reproducibility.main(cfg)  # collected again here: the same demos as this machine's record
    assert comparisons[kept.name] == [] and comparisons["other.json"] == [
        '"image": 1 of 1 episodes differ (first: 000000)'
    ]
    out = capsys.readouterr().out
    assert "other demos" in out and "mesa: another version ->" in out


def test_machine_differences_name_the_flags_each_side_lacks(reproducibility):
    kept = {"cpu_vector_flags": ["avx", "avx2"], "mesa": "1", "cores": 2}
    here = {"cpu_vector_flags": ["avx", "avx2", "avx512f"], "mesa": "1", "cores": 2}
    assert reproducibility.machine_differences(kept, here) == ["cpu_vector_flags: only kept [], only here ['avx512f']"]
    assert reproducibility.machine_differences(kept, kept) == []
