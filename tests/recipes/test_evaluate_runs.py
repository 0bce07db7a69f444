"""Evaluating finished runs again: a run's final evaluation is reproduced from its checkpoint before the failed
episodes are added to its summary; one that does not reproduce records nothing."""

import json

import pytest
import torch

TASK = "tip_attachment"  # the shortest episodes


@pytest.mark.slow
def test_a_run_without_the_record_gets_the_failed_episodes_its_final_evaluation_had(
    recipe, tmp_path, toy_sizes, monkeypatch
):
    benchmark, pipeline, evaluate_runs = recipe("benchmark"), recipe("pipeline"), recipe("evaluate_runs")
    methods = ("ours", "hil_serl")  # EMA weights, and SAC's own
    sweep = benchmark.Config(
        tasks=(TASK,),
        methods=methods,
        budget="smoke",
        workers=1,
        threads=2,
        artefacts_dir=tmp_path / "artefacts",
        output_dir=tmp_path / "benchmark",
        pipeline=pipeline.Config(**toy_sizes, wrist_pixels=0),
    )
    benchmark.main(sweep)
    paths = {method: benchmark.run_config(sweep, TASK, method, 0).output_dir / "summary.json" for method in methods}
    made = {method: json.loads(path.read_text()) for method, path in paths.items()}
    assert any(summary["final_failed_episodes"] for summary in made.values())  # toy policies fail
    for method, path in paths.items():  # as the runs made before the record was kept
        path.write_text(
            json.dumps({key: value for key, value in made[method].items() if key != "final_failed_episodes"})
        )

    # Each run's settings come from its settings.json: none is given again.
    cfg = evaluate_runs.Config(tasks=(TASK,), methods=(*methods, "hg_dagger"), output_dir=sweep.output_dir)
    threads, evaluated_with = torch.get_num_threads(), []
    final_evaluation = evaluate_runs.factories.final_evaluation

    def recording_threads(*args, **kwargs):
        evaluated_with.append(torch.get_num_threads())
        return final_evaluation(*args, **kwargs)

    monkeypatch.setattr(evaluate_runs.factories, "final_evaluation", recording_threads)
    torch.set_num_threads(1)  # the caller's count: each run is evaluated with its own (2), then this one is back
    try:
        recorded = evaluate_runs.main(cfg)  # HG-DAgger never ran here: skipped
        assert evaluated_with == [2, 2] and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
    assert recorded == {(TASK, method, 0): made[method]["final_failed_episodes"] for method in methods}
    assert {method: json.loads(path.read_text()) for method, path in paths.items()} == made
    assert evaluate_runs.main(cfg) == {}  # recorded already: nothing evaluated again

    # A run whose evaluation does not give what it recorded (other weights, another machine) gets no record.
    broken = {key: value for key, value in made["ours"].items() if key != "final_failed_episodes"}
    paths["ours"].write_text(json.dumps(broken | {"final_episode_length": broken["final_episode_length"] + 1}))
    with pytest.raises(RuntimeError, match="nothing recorded"):
        evaluate_runs.main(cfg)
    assert "final_failed_episodes" not in json.loads(paths["ours"].read_text())


def test_rejects_bad_selections(recipe):
    evaluate_runs = recipe("evaluate_runs")
    with pytest.raises(ValueError, match="unknown method"):
        evaluate_runs.Config(methods=("ours_best",))
    with pytest.raises(ValueError, match="unknown task"):
        evaluate_runs.Config(tasks=("pipetting",))
