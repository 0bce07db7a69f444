"""The benchmark sweep: each method is a config of the online recipe and runs; the table and figure writers make
valid files; an interrupted sweep resumes without redoing finished runs; Ray workers run the same sweep."""

import dataclasses
import json
import warnings
from pathlib import Path
from types import SimpleNamespace

import kf_lab

import matplotlib.image
import numpy as np
import pytest
import torch

from kf_torchrl.runs import content_fingerprint

TASK = "tip_attachment"  # the shortest episodes


@pytest.fixture
def benchmark(recipe):
    return recipe("benchmark")


@pytest.fixture
def tiny_sweep(benchmark, recipe, tmp_path, toy_sizes):
    """Makes a sweep on the smoke budget with toy-sized demos, encoder and generators (no wrist encoder)."""

    def make(**kwargs):
        kwargs = {
            "tasks": (TASK,),
            "budget": "smoke",
            "workers": 1,
            "artefacts_dir": tmp_path / "artefacts",
            "output_dir": tmp_path / "benchmark",
            **kwargs,
        }
        return benchmark.Config(pipeline=recipe("pipeline").Config(**toy_sizes, wrist_pixels=0), **kwargs)

    return make


def write_finished_run(benchmark, config, success=0.7):
    """The records of a run that finished its budget at final success ``success``, as train_online writes them."""
    config.output_dir.mkdir(parents=True)
    (config.output_dir / "settings.json").write_text(json.dumps(benchmark.factories.settings(config)))
    (config.output_dir / "summary.json").write_text(
        json.dumps({"frames": config.frames, "final_success_rate": success})
    )
    (config.output_dir / "history.json").write_text(
        json.dumps([{"frames": 0, "eval/success_rate": 0.5}, {"frames": config.frames, "eval/success_rate": success}])
    )
    (config.output_dir / "episodes.json").write_text(
        json.dumps([{"seconds": 1.0, "success": 1, "intervention_rate": 0.1, "length": 50}])
    )


def write_manifest(path, image_crc=1):
    """A demo set's manifest of two episodes, as ``DemoWriter`` writes it (the arrays' checksums alone)."""
    keys = {'"image"': {"crc32": image_crc}, '"action"': {"crc32": 2}}
    episodes = [{"name": name, "length": 3, "keys": keys} for name in ("000000", "000001")]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"metadata": {"task": TASK, "seeds": [0, 1]}, "episodes": episodes}))


def test_each_method_is_a_config_of_the_one_online_recipe(benchmark, tmp_path):
    cfg = benchmark.Config(workers=1, output_dir=tmp_path)
    configs = {method: benchmark.run_config(cfg, TASK, method, 3) for method in benchmark.METHODS}
    assert {(c.reward, c.loss, c.targets, c.demo_fraction) for c in configs.values()} == {
        ("keyframe", "conrft", "keyframes", 0.5),
        ("keyframe", "conrft", "uniform", 0.5),
        ("sparse", "conrft", "keyframes", 0.5),
        ("sparse", "sac", "keyframes", 0.5),
        ("sparse", "bc", "keyframes", 1.0),
        ("keyframe_verified", "conrft", "keyframes", 0.5),
    }
    assert set(cfg.methods) == set(benchmark.METHODS) - {"ours_verified", "ours_default", "ours_default_wo_stage"}
    assert (configs["ours_default"].stage_rule, configs["ours_default"].stage_observation) == ("kf_torchrl", True)
    assert configs["ours_default"].episode_rule and not configs["ours"].episode_rule
    ablation = configs["ours_default_wo_stage"]
    assert (ablation.stage_rule, ablation.stage_observation, ablation.episode_rule) == ("kf_torchrl", False, True)
    shared = {
        "frames",
        "offline_updates",
        "seed",
        "intervener",
        "intervention",
        "condition",
        "human_budget",
        "human_until",
        "batch_size",
        "hidden",
        "pool",
        "final_eval_episodes",
        "run_dir",
    }
    for config in configs.values():  # same budget, seeds, interventions, networks and demos for every method
        assert {key: getattr(config, key) for key in shared} == {key: getattr(configs["ours"], key) for key in shared}
    assert len({config.output_dir for config in configs.values()}) == len(configs)
    assert benchmark.run_config(benchmark.Config(workers=1, q_weight=0.1), TASK, "ours", 0).q_weight == 0.1


@pytest.mark.parametrize(
    "kwargs",
    [
        {"tasks": ("nope",)},
        {"methods": ()},
        {"methods": ("dagger",)},
        {"budget": "huge"},
        {"workers": 0},
        {"seeds": (1, 1)},
    ],
)
def test_rejects_bad_selections(benchmark, kwargs):
    with pytest.raises(ValueError):
        benchmark.Config(**kwargs)


def test_running_average_and_steps_to_goal(benchmark):
    np.testing.assert_allclose(benchmark.running_average([1, 0, 1, 1], window=2), [1, 0.5, 0.5, 1])
    np.testing.assert_allclose(benchmark.running_average([0, 1, 1]), [0, 0.5, 2 / 3])
    history = [
        {"frames": 0, "eval/success_rate": 0.5},
        {"frames": 100, "train/x": 1},
        {"frames": 200, "eval/success_rate": 0.8},
        {"frames": 300, "eval/success_rate": 0.6},
        {"frames": 300, "eval/success_rate": 1.0},
    ]  # the last row is the final evaluation
    evaluations = benchmark.periodic_evaluations(history)
    assert evaluations == [(0, 0.5), (200, 0.8), (300, 0.6)]
    assert benchmark.steps_to_goal(evaluations) == 200
    assert benchmark.steps_to_goal(evaluations[:1]) is None

    # two seeds logged at other times: their mean and range on the minutes both cover
    minutes, mean, low, high = benchmark.seed_band(
        [(np.array([0.0, 2.0, 4.0]), np.array([0.0, 1.0, 1.0])), (np.array([1.0, 3.0]), np.array([0.0, 0.0]))], points=3
    )
    np.testing.assert_allclose(minutes, [1, 2, 3])
    np.testing.assert_allclose(mean, [0.25, 0.5, 0.5])
    np.testing.assert_allclose(low, [0, 0, 0])
    np.testing.assert_allclose(high, [0.5, 1, 1])


def test_table_gives_the_spread_over_seeds_of_the_mean_over_tasks(benchmark, tmp_path):
    tasks = ("petri_dish_delidding", "tip_attachment")
    cfg = benchmark.Config(tasks=tasks, methods=("ours",), seeds=(0, 1, 2), workers=1, output_dir=tmp_path)
    rates = {(tasks[0], 0): 1.0, (tasks[1], 0): 0.0, (tasks[0], 1): 0.6, (tasks[1], 1): 0.2, (tasks[0], 2): 0.9}
    results = {
        (task, "ours", seed): {
            "final_success_rate": rate,
            "evaluations": [[0, rate]],
            "steps_to_goal": None,
            "episodes": [],
        }
        for (task, seed), rate in rates.items()
    }
    text = benchmark.write_table(cfg, results).read_text()
    assert f"| {tasks[0]} | 0.83 ± 0.21 |" in text  # seeds 0, 1, 2
    assert "Return of the training episodes" not in text  # no run logged its episodes' returns
    assert f"| {tasks[1]} | 0.10 ± 0.14 (seeds 0, 1) |" in text
    # seed 2 has not finished tip attachment: the mean over tasks is over seeds 0 and 1 (0.5 and 0.4)
    assert "| **mean over tasks** | **0.45 ± 0.07 (seeds 0, 1)** |" in text


def test_table_gives_the_return_of_successful_and_failed_training_episodes(benchmark, tmp_path):
    cfg = benchmark.Config(
        tasks=(TASK,), methods=("ours", "hil_conrft", "hg_dagger"), seeds=(0, 1), workers=1, output_dir=tmp_path
    )
    episodes = {
        ("ours", 0): [(True, 8.0), (False, 5.0)],
        ("ours", 1): [(True, 6.0), (False, 2.0), (False, 2.0)],
        ("hil_conrft", 0): [(False, -6.0)],
    }
    results = {
        (TASK, method, seed): {
            "final_success_rate": 0.5,
            "evaluations": [[0, 0.5]],
            "steps_to_goal": None,
            "episodes": [{"success": success, "return": value} for success, value in rows],
        }
        for (method, seed), rows in episodes.items()
    }
    # HG-DAgger's seed 0 predates episodes logging their return; its seed 1 was resumed from such a run
    results[TASK, "hg_dagger", 0] = results[TASK, "ours", 0] | {"episodes": [{"success": True}]}
    resumed = [{"success": True}, *results[TASK, "ours", 0]["episodes"]]
    results[TASK, "hg_dagger", 1] = results[TASK, "ours", 0] | {"episodes": resumed}
    text = benchmark.write_table(cfg, results).read_text().split("Return of the training episodes")[1]
    # pooled over seeds: successes 8 and 6, failures 5, 2 and 2; no successful episode of the sparse reward, which
    # has seed 0 only
    assert f"| {TASK} | 7.00 / 3.00 | - / -6.00 (seed 0) | - |" in text


def test_table_gives_where_the_failed_final_episodes_stopped(benchmark, tmp_path):
    cfg = benchmark.Config(
        tasks=(TASK,), methods=("ours", "hil_conrft", "hg_dagger"), seeds=(0, 1), workers=1, output_dir=tmp_path
    )
    lift, grasp = {"stage": "Lift", "failure_modes": []}, {"stage": "Grasp", "failure_modes": ["missed_grasp"]}
    failed = {("ours", 0): [lift, grasp], ("ours", 1): [lift], ("hil_conrft", 0): [], ("hil_conrft", 1): [lift]}
    results = {
        (TASK, method, seed): {
            "final_success_rate": 0.5,
            "evaluations": [[0, 0.5]],
            "steps_to_goal": None,
            "episodes": [],
            "final_failed_episodes": episodes,
        }
        for (method, seed), episodes in failed.items()
    }
    results[TASK, "hg_dagger", 0] = results[TASK, "ours", 0] | {"final_failed_episodes": []}
    results[TASK, "hg_dagger", 1] = {
        key: value for key, value in results[TASK, "ours", 1].items() if key != "final_failed_episodes"
    }  # made before evaluations recorded them
    text = benchmark.write_table(cfg, results).read_text().split("Where the failed episodes")[1]
    assert (
        f"| {TASK} | Lift 2, Grasp 1; missed_grasp 1 | Lift 1; no failure mode flagged | none failed (seed 0) |" in text
    )
    # and runs that recorded none leave the table out
    for run in results.values():
        run.pop("final_failed_episodes", None)
    assert "Where the failed episodes" not in benchmark.write_table(cfg, results).read_text()


def test_ours_is_paired_with_each_method_by_task_and_seed(benchmark, tmp_path):
    tasks = ("petri_dish_delidding", "tip_attachment")
    cfg = benchmark.Config(
        tasks=tasks, methods=("ours", "hil_conrft", "hg_dagger"), seeds=(0, 1), workers=1, output_dir=tmp_path
    )
    ours = {(tasks[0], 0): 0.9, (tasks[1], 0): 0.1, (tasks[0], 1): 0.5, (tasks[1], 1): 0.2}
    sparse = {(tasks[0], 0): 0.7, (tasks[1], 0): 0.1, (tasks[0], 1): 0.6}  # seed 1 of tip attachment unfinished
    results = {
        (task, method, seed): {
            "final_success_rate": rate,
            "evaluations": [[0, rate]],
            "steps_to_goal": None,
            "episodes": [],
        }
        for method, rates in (("ours", ours), ("hil_conrft", sparse))
        for (task, seed), rate in rates.items()
    }
    # three pairs: ahead (0.9 vs 0.7), level (0.1 vs 0.1), behind (0.5 vs 0.6); one untied pair of two ahead: p 3/4
    assert benchmark.paired_comparison(results, "hil_conrft") == pytest.approx((1, 1, 1, (0.2 - 0.1) / 3, 0.75))
    text = benchmark.write_table(cfg, results).read_text()
    assert "| HIL-ConRFT (sparse) | 3 | 0 | 1 / 1 / 1 | +0.033 | 0.750 |" in text  # no pair across builds
    assert "| HG-DAgger |" not in text.split("Ours against each method")[1]  # no run to pair with
    with pytest.raises(ValueError, match="no \\(task, seed\\)"):
        benchmark.paired_comparison(results, "hg_dagger")
    assert "kf_torchrl default) against" not in text  # a sweep without it pairs Ours alone
    # kf_torchrl's default rule, where the sweep runs it, is paired with each method too (Ours included)
    results |= {
        (task, "ours_default", seed): run | {"final_success_rate": 0.8}
        for (task, _, seed), run in results.items()
        if _ == "ours"
    }
    cfg.methods = ("ours", "ours_default", "hil_conrft")
    text = benchmark.write_table(cfg, results).read_text().split("Ours (kf_torchrl default) against each method")[1]
    assert "| Ours | 4 | 0 | 3 / 0 / 1 |" in text and "| HIL-ConRFT (sparse) | 3 | 0 | 3 / 0 / 0 |" in text
    # the sign test's tail: 8 ahead and 3 behind by chance has p = (165 + 55 + 11 + 1) / 2 ** 11
    rates = {("t", "ours", seed): {"final_success_rate": float(seed < 8)} for seed in range(12)}
    rates |= {("t", "x", seed): {"final_success_rate": 0.5 if seed < 11 else 0.0} for seed in range(12)}
    ahead, level, behind, _, p_value = benchmark.paired_comparison(rates, "x")
    assert (ahead, level, behind) == (8, 1, 3) and p_value == pytest.approx(232 / 2048)


def test_report_only_tabulates_the_finished_runs_and_starts_none(benchmark, tmp_path, monkeypatch, capsys):
    cfg = benchmark.Config(
        methods=("ours", "hil_conrft"), seeds=(0, 1), workers=2, output_dir=tmp_path, report_only=True
    )
    write_finished_run(benchmark, benchmark.run_config(cfg, TASK, "ours", 1))
    started = []
    monkeypatch.setattr(benchmark, "execute", lambda cfg, jobs, **_: started.extend(jobs) or ([], []))
    results = benchmark.main(cfg)
    assert not started  # neither a preparation nor a run
    assert list(results) == [(TASK, "ours", 1)]
    table = (tmp_path / "table.md").read_text()
    assert f"| {TASK} | 0.70 (seed 1) | - |" in table
    assert (tmp_path / "learning_curves.png").exists()
    # kept elsewhere (e.g. in the repository), the records alone rebuild the same table
    kept = tmp_path / "kept"
    benchmark.main(dataclasses.replace(cfg, keep_dir=kept))
    assert sorted(path.name for path in kept.rglob("*") if path.is_file()) == sorted(
        ["table.md", "table.json", "learning_curves.png", *benchmark.RUN_RECORDS]
    )
    benchmark.main(dataclasses.replace(cfg, output_dir=kept))
    assert (kept / "table.md").read_text() == table
    # and a sweep on a new machine (an empty output_dir) counts the kept run as finished: nothing is run again
    cfg = dataclasses.replace(
        cfg,
        tasks=(TASK,),
        methods=("ours",),
        seeds=(1,),
        output_dir=tmp_path / "new_machine",
        keep_dir=kept,
        report_only=False,
    )
    assert list(benchmark.main(cfg)) == [(TASK, "ours", 1)] and not started
    assert f"| {TASK} | 0.70 |" in (tmp_path / "new_machine" / "table.md").read_text()
    # a selection that leaves out a kept run (here hil_conrft's) tabulates in output_dir, not over the kept table
    whole = dataclasses.replace(cfg, methods=("ours", "hil_conrft"), output_dir=kept, keep_dir=None, report_only=True)
    write_finished_run(benchmark, benchmark.run_config(whole, TASK, "hil_conrft", 1), success=0.4)
    benchmark.main(whole)
    whole = (kept / "table.md").read_text()
    assert "0.40" in whole
    capsys.readouterr()
    benchmark.main(cfg)
    assert (kept / "table.md").read_text() == whole
    assert "stays as it was: 1 runs kept there are not in this selection" in capsys.readouterr().out
    with pytest.raises(ValueError, match="keep_dir must differ"):
        dataclasses.replace(cfg, keep_dir=cfg.output_dir)


def test_a_stop_file_drains_the_sweep_the_running_run_finishes_and_no_other_starts(
    benchmark, tmp_path, monkeypatch, capsys
):
    stop, kept = tmp_path / "stop", tmp_path / "kept"
    cfg = benchmark.Config(
        tasks=(TASK,),
        methods=("ours", "hil_conrft", "hg_dagger"),
        workers=1,
        output_dir=tmp_path / "sweep",
        keep_dir=kept,
        artefacts_dir=tmp_path / "artefacts",
        stop_file=stop,
    )
    write_manifest(benchmark.demos_manifest(cfg, TASK, 0))
    prepared, started, kept_when_started = [], [], []
    monkeypatch.setattr(benchmark, "prepare_task", lambda cfg, task, seed: prepared.append(task))
    monkeypatch.setattr(benchmark.factories, "input_fingerprints", lambda config: {})

    def run(name, settings, config_file):  # each run finishes; the sweep is drained while the first one runs
        method = Path(settings["output_dir"]).parent.name
        started.append(method)
        kept_when_started.append(sorted(path.parent.parent.name for path in kept.rglob("summary.json")))
        write_finished_run(benchmark, benchmark.run_config(cfg, TASK, method, 0))
        if len(started) == 1:
            stop.touch()

    monkeypatch.setattr(benchmark, "run_recipe", run)
    results = benchmark.main(cfg)
    assert started == ["ours"] and list(results) == [(TASK, "ours", 0)]
    assert f"{stop} exists, so these did not start" in capsys.readouterr().out
    assert "| 0.70 | - | - |" in (kept / "table.md").read_text()
    # while the file is there, a new invocation prepares nothing and starts nothing
    assert list(benchmark.main(cfg)) == [(TASK, "ours", 0)] and prepared == [TASK] and started == ["ours"]
    stop.unlink()  # and once it is gone, the next one runs what is left
    assert len(benchmark.main(cfg)) == 3 and started == ["ours", "hil_conrft", "hg_dagger"]
    # each run is kept as it ends, not when its invocation does: a machine lost mid-sweep keeps the finished ones
    assert kept_when_started == [[], ["ours"], ["hil_conrft", "ours"]]
    # with the demos' manifest of the artefacts they read
    made = benchmark.demos_manifest(cfg, TASK, 0)
    kept_manifest = benchmark.kept_manifest(cfg, TASK, 0, content_fingerprint(made))
    assert kept_manifest.read_text() == made.read_text()


def test_demos_made_again_are_compared_with_those_the_kept_runs_read(benchmark, tmp_path, capsys):
    cfg = benchmark.Config(tasks=(TASK,), workers=1, keep_dir=tmp_path / "kept", artefacts_dir=tmp_path / "made")
    made = benchmark.demos_manifest(cfg, TASK, 0)
    write_manifest(made)
    write_manifest(benchmark.kept_manifest(cfg, TASK, 0, content_fingerprint(made)))
    benchmark.report_other_demos(cfg, [(TASK, 0)])
    assert capsys.readouterr().out == ""  # the same demos
    write_manifest(made, image_crc=7)  # rendered otherwise, same physics
    benchmark.report_other_demos(cfg, [(TASK, 0)])
    out = capsys.readouterr().out
    assert f"the demos of {TASK}, seed 0, differ from those of its kept runs" in out
    assert '"image": 2 of 2 episodes differ (first: 000000)' in out and "action" not in out
    # a second build of the draw kept beside the first (protocol 2.2): demos that are one of them are not reported
    write_manifest(benchmark.kept_manifest(cfg, TASK, 0, content_fingerprint(made)), image_crc=7)
    benchmark.report_other_demos(cfg, [(TASK, 0)])
    assert capsys.readouterr().out == ""


def test_runs_of_one_task_that_read_other_inputs_are_an_error_not_a_table(benchmark, tmp_path):
    same = {"demos": "d1", "encoder": "e1", "generator_keyframes": "g1"}
    benchmark.check_same_inputs(
        {
            (TASK, "ours", 0): same,
            (TASK, "ours_wo_ke", 0): {**same, "generator_uniform": "u1"},
            ("other_task", "ours", 0): {**same, "encoder": "e2"},
        }
    )  # other tasks, own artefacts
    with pytest.raises(ValueError, match=f"{TASK}/ours/1 read another encoder than {TASK}/ours/0"):
        benchmark.check_same_inputs({(TASK, "ours", 0): same, (TASK, "ours", 1): {**same, "encoder": "e2"}})
    # and the sweep checks the runs it tabulates: two finished runs whose encoders differ
    cfg = benchmark.Config(methods=("ours",), seeds=(0, 1), workers=1, output_dir=tmp_path, report_only=True)
    for seed, encoder in ((0, "e1"), (1, "e2")):
        config = benchmark.run_config(cfg, TASK, "ours", seed)
        config.output_dir.mkdir(parents=True)
        recorded = benchmark.factories.settings(config) | {"inputs": {**same, "encoder": encoder}}
        (config.output_dir / "settings.json").write_text(json.dumps(recorded))
        (config.output_dir / "summary.json").write_text(json.dumps({"frames": config.frames}))
    with pytest.raises(ValueError, match="read another encoder"):
        benchmark.main(cfg)


def test_with_allow_rebuilt_draws_a_draw_built_again_joins_the_table_and_is_named(benchmark, capsys):
    """Protocol 2.2: runs of one task and seed that read another build of their draw make a table that names the
    builds and counts the pairs across them; inputs only one run reads (w/o KE's uniform generator) are no build."""
    first, again = {"demos": "d1aaaaaaaa", "encoder": "e1"}, {"demos": "d2bbbbbbbb", "encoder": "e2"}
    inputs = {
        (TASK, "ours", 1): first,
        (TASK, "hil_conrft", 1): first,
        (TASK, "ours_wo_ke", 1): {**first, "generator_uniform": "u1"},
        (TASK, "hg_dagger", 1): again,
        (TASK, "ours", 2): again,
        (TASK, "hil_conrft", 2): again,
    }
    with pytest.raises(ValueError, match="--allow-rebuilt-draws"):
        benchmark.check_same_inputs(inputs, per_seed=True)
    benchmark.check_same_inputs(inputs, per_seed=True, allow_rebuilt=True)
    line = f"{TASK}, seed 1: demos d2bbbbbb (hg_dagger); demos d1aaaaaa (hil_conrft, ours, ours_wo_ke)"
    assert capsys.readouterr().out == f"runs reading different builds of one draw: {line}\n"
    assert benchmark.mixed_builds(inputs, per_seed=True) == [line]  # seed 2 reads one build
    assert benchmark.same_build(first, {**first, "generator_uniform": "u1"}) and not benchmark.same_build(first, again)

    cfg = benchmark.Config(methods=("ours", "hil_conrft", "hg_dagger"), seeds=(1, 2), artefacts_per_seed=True)
    results = {
        key: {"final_success_rate": rate, "inputs": inputs[key]}
        for key, rate in {
            (TASK, "ours", 1): 0.5,
            (TASK, "hil_conrft", 1): 0.3,
            (TASK, "hg_dagger", 1): 0.1,
            (TASK, "ours", 2): 0.4,
            (TASK, "hil_conrft", 2): 0.2,
        }.items()
    }
    rows = {row[0]: row for row in benchmark.paired_rows(cfg, results)}
    assert rows["HIL-ConRFT (sparse)"][1:3] == [2, 0] and rows["HG-DAgger"][1:3] == [1, 1]


def test_with_artefacts_per_seed_each_seed_reads_and_prepares_its_own_draw(benchmark, tmp_path, monkeypatch):
    cfg = benchmark.Config(workers=1, seeds=(0, 1), artefacts_dir=tmp_path, artefacts_per_seed=True)
    assert benchmark.run_config(cfg, TASK, "ours", 1).run_dir == tmp_path / "seed1" / TASK
    assert benchmark.run_config(benchmark.Config(workers=1), TASK, "ours", 1).run_dir.name == TASK  # shared
    prepared = []
    monkeypatch.setattr(benchmark, "prepare", lambda pipeline: prepared.append((pipeline.output_dir, pipeline.seed)))
    benchmark.prepare_task(cfg, TASK, 1)
    assert prepared == [(tmp_path / "seed1" / TASK, 1)]
    # one seed's runs share their inputs; two seeds' differ, as their artefacts are drawn apart
    same = {"demos": "d1", "encoder": "e1"}
    drawn = {(TASK, "ours", 0): same, (TASK, "hil_conrft", 0): same, (TASK, "ours", 1): {**same, "demos": "d2"}}
    benchmark.check_same_inputs(drawn, per_seed=True)
    with pytest.raises(ValueError, match="read another demos"):
        benchmark.check_same_inputs(drawn)
    with pytest.raises(ValueError, match="of one task and seed"):
        benchmark.check_same_inputs({**drawn, (TASK, "hg_dagger", 1): same}, per_seed=True)


def test_the_artefacts_draw_seeds_every_stage_and_a_folder_of_another_draw_is_refused(recipe, tmp_path, monkeypatch):
    artefacts = recipe("artefacts")
    started = {}
    monkeypatch.setattr(artefacts, "run_recipe", lambda name, settings, _: started.setdefault(name, settings))
    encoder = SimpleNamespace(config=artefacts.VQConfig())
    monkeypatch.setattr(artefacts, "load_checkpoint", lambda path, return_extra: (encoder, {"steps": 600}))
    folder = tmp_path / TASK
    cfg = artefacts.ArtefactsConfig(task=TASK, seed=2, output_dir=folder)
    # the stub's encoder records no draw: draw 0's
    with pytest.raises(ValueError, match="seed 0, time-contrastive weight 0.0, not the"):
        artefacts.prepare(cfg)
    assert started["collect_demos"]["seed"] == 2000 and started["train_encoder"]["seed"] == 2
    assert "seed" not in artefacts.seeded(artefacts.ArtefactsConfig(), 0)  # draw 0: the records as they were
    (folder / "commands").mkdir(parents=True)
    (folder / "commands" / "collect_demos.json").write_text(json.dumps({"task": TASK}))  # draw 0's demos
    with pytest.raises(ValueError, match="not draw 2's"):
        artefacts.prepare(cfg)


def test_the_demo_count_is_the_tasks_own_unless_given_and_a_folder_of_another_count_is_refused(
    recipe, tmp_path, monkeypatch
):
    artefacts = recipe("artefacts")
    started = {}
    monkeypatch.setattr(artefacts, "run_recipe", lambda name, settings, _: started.setdefault(name, settings))
    monkeypatch.setattr(artefacts.kf_lab.TASKS[TASK], "demos", 7)
    cfg = artefacts.ArtefactsConfig(task=TASK, output_dir=tmp_path / TASK)
    assert cfg.demo_count == 7 and artefacts.ArtefactsConfig(task=TASK, demos=3).demo_count == 3
    with pytest.raises(FileNotFoundError):  # the stub made nothing for the encoder to read
        artefacts.prepare(cfg)
    assert started["collect_demos"]["demos"] == 7
    (tmp_path / TASK / "commands").mkdir(parents=True)
    (tmp_path / TASK / "commands" / "collect_demos.json").write_text(json.dumps({"task": TASK, "demos": 20}))
    with pytest.raises(ValueError, match="are 20, not the 7 asked for"):
        artefacts.prepare(cfg)


def test_demos_made_at_another_difficulty_of_the_task_are_refused(recipe, tmp_path, monkeypatch):
    artefacts, collect = recipe("artefacts"), recipe("collect_demos")
    monkeypatch.setattr(artefacts, "run_recipe", lambda *args: None)
    folder = tmp_path / "liquid_transfer_wide_tube"
    (folder / "demos").mkdir(parents=True)
    metadata = collect.task_metadata(collect.Config(task="liquid_transfer_wide_tube"))
    assert metadata["difficulty"]["opening_radius"] == 0.010 and metadata["max_episode_steps"] == 160
    metadata["difficulty"]["opening_radius"] = 0.007  # the variant's setting when these demos were made
    (folder / "demos" / "manifest.json").write_text(json.dumps({"metadata": metadata}))
    with pytest.raises(ValueError, match="not at its"):
        artefacts.prepare(artefacts.ArtefactsConfig(task="liquid_transfer_wide_tube", output_dir=folder))


def test_demos_of_another_expert_version_are_refused_and_unrecorded_ones_warned_of(recipe, tmp_path, monkeypatch):
    artefacts, collect = recipe("artefacts"), recipe("collect_demos")
    monkeypatch.setattr(artefacts, "run_recipe", lambda *args: None)
    folder = tmp_path / TASK
    (folder / "demos").mkdir(parents=True)
    metadata = collect.task_metadata(collect.Config(task=TASK))
    cfg = artefacts.ArtefactsConfig(task=TASK, output_dir=folder)
    manifest = folder / "demos" / "manifest.json"
    older = pytest.raises(ValueError, match="expert version")
    unrecorded = pytest.warns(UserWarning, match="do not record their scripted expert's version")
    for version, expected in ((kf_lab.EXPERT_VERSION - 1, older), (None, unrecorded)):
        manifest.write_text(json.dumps({"metadata": metadata | {"expert_version": version}}))
        with expected:
            artefacts.check_demos(cfg, folder, None)
    manifest.write_text(json.dumps({"metadata": metadata | {"expert_version": kf_lab.EXPERT_VERSION}}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        artefacts.check_demos(cfg, folder, None)  # the current expert's: neither refused nor warned of


def test_every_run_has_the_sweeps_condition_and_another_condition_is_refused_in_its_folder(benchmark, tmp_path):
    cfg = benchmark.Config(workers=1, output_dir=tmp_path, condition="budgeted")
    assert {benchmark.run_config(cfg, TASK, method, 0).condition for method in benchmark.METHODS} == {"budgeted"}
    assert benchmark.run_config(benchmark.Config(workers=1), TASK, "ours", 0).condition == "assisted"
    config = benchmark.run_config(cfg, TASK, "hg_dagger", 0)
    config.output_dir.mkdir(parents=True)
    (config.output_dir / "settings.json").write_text(json.dumps(benchmark.factories.settings(config)))
    (config.output_dir / "summary.json").write_text(json.dumps({"frames": config.frames}))
    assumed = benchmark.run_config(dataclasses.replace(cfg, condition="assisted"), TASK, "hg_dagger", 0)
    with pytest.raises(ValueError, match=r"condition: 'budgeted' there, 'assisted' now.*another --output-dir"):
        benchmark.finished(assumed)
    # the offline start: paper's offline stage and final evaluation, no online step
    start = benchmark.run_config(benchmark.Config(workers=1, budget="bc_start"), TASK, "ours", 0)
    paper = benchmark.run_config(benchmark.Config(workers=1, budget="paper"), TASK, "ours", 0)
    assert start.frames == 0 and (start.offline_updates, start.final_eval_episodes) == (
        paper.offline_updates,
        paper.final_eval_episodes,
    )


def test_table_gives_the_env_steps_driven_by_the_simulated_human_where_runs_recorded_them(benchmark, tmp_path):
    cfg = benchmark.Config(
        tasks=(TASK,), methods=("ours", "hg_dagger"), seeds=(0, 1), workers=1, output_dir=tmp_path, condition="budgeted"
    )
    base = {"final_success_rate": 0.5, "evaluations": [[0, 0.5]], "steps_to_goal": None, "episodes": []}
    human = {"condition": "budgeted", "human_budget": 8, "human_until": 40}
    results = {
        (TASK, "ours", 0): base | human | {"human_steps": 3},
        (TASK, "ours", 1): base | human | {"human_steps": 6},
        (TASK, "hg_dagger", 0): base,  # made before summaries recorded the human
    }
    text = benchmark.write_table(cfg, results).read_text()
    assert "with the simulated human in the budgeted condition" in text.split("\n")[0]
    assert f"| {TASK} | 4 of 8 before step 40 | - |" in text.split("Env steps driven by the simulated human")[1]
    assert json.loads((tmp_path / "table.json").read_text())["condition"] == "budgeted"
    for run in results.values():
        run.pop("human_steps", None)
    assert "Env steps driven by the simulated human" not in benchmark.write_table(cfg, results).read_text()


def test_a_finished_run_made_with_other_settings_is_an_error_not_a_result(benchmark, tmp_path):
    config = benchmark.run_config(benchmark.Config(workers=1, output_dir=tmp_path, q_weight=0.1), TASK, "ours", 0)
    assert not benchmark.finished(config)
    config.output_dir.mkdir(parents=True)
    (config.output_dir / "summary.json").write_text(json.dumps({"frames": config.frames}))
    with pytest.raises(ValueError, match="no settings.json"):  # nothing shows how it was made
        benchmark.finished(config)
    (config.output_dir / "settings.json").write_text(json.dumps(benchmark.factories.settings(config)))
    assert benchmark.finished(config)
    (config.output_dir / "summary.json").write_text(json.dumps({"frames": config.frames - 1}))
    assert not benchmark.finished(config)  # interrupted: resumed from its checkpoint
    (config.output_dir / "summary.json").write_text(json.dumps({"frames": config.frames + 1}))
    with pytest.raises(ValueError, match="more than this budget's"):  # a longer run is not this budget's result
        benchmark.finished(config)
    (config.output_dir / "summary.json").write_text(json.dumps({"frames": config.frames}))
    # every setting is checked, the intervener's rules too
    other = dataclasses.replace(config, intervention=benchmark.factories.InterventionConfig(tool_patience=2))
    (config.output_dir / "settings.json").write_text(json.dumps(benchmark.factories.settings(other)))
    with pytest.raises(ValueError, match="intervention"):
        benchmark.finished(config)
    other = dataclasses.replace(config, q_weight=1.0)
    (config.output_dir / "settings.json").write_text(json.dumps(benchmark.factories.settings(other)))
    with pytest.raises(ValueError, match=r"q_weight: 1.0 there, 0.1 now.*another --output-dir"):
        benchmark.finished(config)


@pytest.mark.slow
def test_sweep_runs_every_method_writes_table_and_figure_and_resumes_only_what_is_unfinished(
    benchmark, recipe, tiny_sweep, tmp_path, monkeypatch
):
    cfg = tiny_sweep()
    calls, real_run = [], benchmark.run_recipe

    def interrupted_run(name, settings, config_file):  # the HG-DAgger run fails (its command exits non-zero) in
        calls.append(Path(settings["output_dir"]))  # the first invocation
        if "hg_dagger" in settings["output_dir"] and len(calls) <= len(cfg.methods):
            raise RuntimeError("recipe train_online failed (exit code 1)")
        return real_run(name, settings, config_file)

    monkeypatch.setattr(benchmark, "run_recipe", interrupted_run)
    with pytest.raises(RuntimeError, match="1 runs failed"):
        benchmark.main(cfg)
    assert len(calls) == len(cfg.methods)
    table = json.loads((cfg.output_dir / "table.json").read_text())
    assert sorted(run["method"] for run in table["runs"]) == sorted(set(cfg.methods) - {"hg_dagger"})
    finished = {path: (path / "summary.json").stat().st_mtime_ns for path in calls if "hg_dagger" not in str(path)}

    results = benchmark.main(cfg)  # the second invocation runs the interrupted one only
    assert len(calls) == len(cfg.methods) + 1 and "hg_dagger" in str(calls[-1])
    assert all((path / "summary.json").stat().st_mtime_ns == mtime for path, mtime in finished.items())
    assert {key[1] for key in results} == set(cfg.methods)
    for (task, method, seed), run in results.items():
        assert run["frames"] == benchmark.BUDGETS["smoke"]["frames"] and 0 <= run["final_success_rate"] <= 1
        assert run["loss"] == {"hil_serl": "sac", "hg_dagger": "bc"}.get(method, "conrft")
    # pipeline --prepare-only on the sweep's artefacts skips every stage (all on disk) and returns what the runs
    # recorded: how artefacts made again are compared with a kept sweep's before it is continued
    pipeline = recipe("pipeline")
    fingerprints = pipeline.main(
        dataclasses.replace(
            cfg.pipeline,
            task=TASK,
            output_dir=cfg.artefacts_dir / TASK,
            generators=("keyframes", "uniform"),
            prepare_only=True,
        )
    )
    assert not (cfg.artefacts_dir / TASK / "online").exists()
    for method in ("ours", "ours_wo_ke"):
        settings = benchmark.run_config(cfg, TASK, method, 0).output_dir / "settings.json"
        assert json.loads(settings.read_text())["inputs"].items() <= fingerprints.items()
    # Ours w/o KE differs from Ours in the reward's targets only: its actor reads the keyframe generator's task
    # vector, not the uniform generator's own (different) embedding of the same instruction.
    inputs = {
        method: benchmark.factories.load_inputs(benchmark.run_config(cfg, TASK, method, 0))
        for method in ("ours", "ours_wo_ke")
    }
    (_, _, extra, _, task_vector), (_, uniform, _, _, ablation_vector) = inputs["ours"], inputs["ours_wo_ke"]
    assert torch.equal(task_vector, ablation_vector)
    with torch.no_grad():
        assert not torch.equal(uniform.instruction_encoder([extra["instruction"]])[0], task_vector)

    text = (cfg.output_dir / "table.md").read_text()
    for label, _ in map(benchmark.METHODS.get, cfg.methods):
        assert label in text
    assert f"| {TASK} |" in text and "**mean over tasks**" in text and "Periodic evaluations" in text
    table = json.loads((cfg.output_dir / "table.json").read_text())
    assert len(table["runs"]) == len(cfg.methods) and table["budget"] == "smoke"
    image = matplotlib.image.imread(cfg.output_dir / "learning_curves.png")
    assert image.ndim == 3 and image.shape[0] > 100 and image.std() > 0


@pytest.mark.slow
def test_ray_workers_run_the_sweep(benchmark, recipe, tiny_sweep, tmp_path):
    pytest.importorskip("ray")
    stop = tmp_path / "stop"
    stop.touch()  # a drained sweep: the workers start no job, not even the preparation
    cfg = tiny_sweep(methods=("ours", "hil_serl"), workers=2, stop_file=stop)
    assert benchmark.main(cfg) == {} and not (cfg.artefacts_dir / TASK).exists()
    stop.unlink()
    results = benchmark.main(cfg)
    assert sorted(key[1] for key in results) == ["hil_serl", "ours"]
    assert all(
        (cfg.output_dir / "runs" / TASK / method / "seed0" / "summary.json").exists() for method in ("ours", "hil_serl")
    )


@pytest.mark.slow
def test_a_budgeted_sweep_and_the_offline_start_run_end_to_end(benchmark, recipe, run_dir, tmp_path, monkeypatch):
    """The budgeted condition keeps each run within its human budget, which the table reports; a budget of no
    online step (a toy bc_start) gives each run's final evaluation of its offline start, its table and figure.
    On the toy artefacts (nothing to prepare), each run in this process (no interpreter to start)."""
    online = recipe("train_online")
    monkeypatch.setattr(benchmark, "prepare_task", lambda cfg, task, seed: None)
    monkeypatch.setattr(
        benchmark,
        "run_recipe",
        lambda name, settings, _: online.main(recipe("commands").config_from_json(benchmark.OnlineConfig, settings)),
    )
    kwargs = {"tasks": (TASK,), "workers": 1, "threads": 1, "artefacts_dir": run_dir.parent}
    cfg = benchmark.Config(
        **kwargs, methods=("hg_dagger",), budget="smoke", condition="budgeted", output_dir=tmp_path / "budgeted"
    )
    ((_, run),) = benchmark.main(cfg).items()
    assert run["condition"] == "budgeted" and run["frames"] == benchmark.BUDGETS["smoke"]["frames"]
    assert run["human_budget"] is not None and 0 <= run["human_steps"] <= run["human_budget"]
    text = (cfg.output_dir / "table.md").read_text()
    assert "in the budgeted condition" in text and "Env steps driven by the simulated human" in text
    assert json.loads((cfg.output_dir / "table.json").read_text())["condition"] == "budgeted"

    monkeypatch.setitem(benchmark.BUDGETS, "bc_start", benchmark.BUDGETS["smoke"] | {"frames": 0})
    cfg = benchmark.Config(
        **kwargs, methods=("hg_dagger", "hil_serl"), budget="bc_start", output_dir=tmp_path / "start"
    )
    for (_, method, _), run in benchmark.main(cfg).items():
        assert run["frames"] == 0 and run["human_steps"] == 0 and not run["episodes"]
        assert 0 <= run["final_success_rate"] <= 1 and run["final_eval_episodes"] == 1
        # HG-DAgger's offline stage is evaluated; HIL-SERL has none (SAC from scratch)
        assert [frames for frames, _ in run["evaluations"]] == ([] if method == "hil_serl" else [0])
    assert "after 0 online env steps" in (cfg.output_dir / "table.md").read_text()
    image = matplotlib.image.imread(cfg.output_dir / "learning_curves.png")
    assert image.ndim == 3 and image.std() > 0
