"""Crash-safe online runs and the pluggable learner: a run killed outright (a real SIGKILL) resumes losing at most
one collector batch; a budgeted run keeps to its human budget across a kill; the checkpoint folder is replaced
atomically; a learner factory runs TorchRL's TD3BCLoss through the online recipe; the options are typed choices;
``--config`` repeats a run's settings exactly."""

import dataclasses
import importlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.checkpoint import Checkpoint
from torchrl.objectives import TD3BCLoss

from kf_recipes import commands, factories
from kf_torchrl.checkpoints import recover_directory, replace_directory
from kf_torchrl.data import BatchJournal, DemoOnlineReplay
from kf_torchrl.encoders import LatentEncoder, VQAutoencoder, VQConfig

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
TASK = "tip_attachment"  # the shortest episodes
FACTORY = "td3bc_learner:make_td3bc"  # tests/recipes/td3bc_learner.py


def toy(run_dir: Path, output_dir: Path, **changes) -> factories.OnlineConfig:
    sizes = dict(frames_per_batch=20, offline_updates=0, batch_size=16, hidden=(16, 16), online_capacity=1000)
    reports = dict(eval_every=10_000, eval_episodes=1, final_eval_episodes=1, video=False, wandb=False, threads=1)
    return factories.OnlineConfig(
        task=TASK, run_dir=run_dir, output_dir=output_dir, **{**sizes, **reports, "checkpoint_every": 100, **changes}
    )


def online_rows(output_dir: Path, count: int) -> TensorDict:
    """The first ``count`` rows of the online buffer in a run's checkpoint."""
    meta = json.loads(next((output_dir / "checkpoint").rglob("demo_online_replay.json")).read_text())
    replay = DemoOnlineReplay(meta["config"]["demo_capacity"], meta["config"]["online_capacity"])
    Checkpoint(replay=replay).load(output_dir / "checkpoint", components=["replay"])
    assert replay.num_online == count
    return replay._online[:count]  # the online buffer's rows in the order written (it never wrapped here)


def start_recipe(cfg: factories.OnlineConfig, folder: Path) -> subprocess.Popen:
    """The online recipe as a command, from a config file (what ``--config`` reads)."""
    config = folder / "config.json"
    config.write_text(json.dumps(commands.config_to_json(cfg)))
    env = os.environ | {"MUJOCO_GL": "egl", "WANDB_MODE": "offline"}
    log = (folder / "recipe.log").open("w")
    command = [sys.executable, "-m", "kf_recipes.train_online", "--config", str(config)]
    return subprocess.Popen(command, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)


def kill_past_the_checkpoint(process: subprocess.Popen, journal: Path, first: int, folder: Path) -> None:
    """SIGKILL once the batch after the checkpoint at env step ``first`` is on disk (its journal file is written
    after that checkpoint, and the next checkpoint is several batches later)."""
    deadline = time.monotonic() + 120
    while not list(journal.glob(f"{first:012d}-*.pt")):
        assert process.poll() is None, (folder / "recipe.log").read_text()[-3000:]
        assert time.monotonic() < deadline, "the recipe made no batch past its checkpoint in 120 s"
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    assert process.wait(timeout=30) == -signal.SIGKILL


@pytest.mark.slow
def test_a_run_killed_outright_resumes_with_every_persisted_batch(run_dir, recipe, tmp_path):
    """A real SIGKILL of the running recipe past its checkpoint at 40 env steps: the resumed run keeps every batch
    the journal holds (the same rows, not collected again), makes their updates from the checkpoint's learner, and
    finishes the budget with one row per batch, nothing counted twice."""
    cfg = toy(run_dir, tmp_path / "out", frames=160, checkpoint_every=40)  # mid-episode: episodes last <= 60 steps
    kill_past_the_checkpoint(start_recipe(cfg, tmp_path), cfg.output_dir / "journal", 40, tmp_path)

    checkpoint = recover_directory(cfg.output_dir / "checkpoint")  # as the recipe does first
    saved = Checkpoint.read_component(checkpoint, "progress")
    entries = list(BatchJournal(cfg.output_dir / "journal").entries(since=saved["frames"]))
    persisted = entries[-1].frames_after
    assert saved["frames"] >= 40 and persisted > saved["frames"] and persisted < cfg.frames
    assert saved["updates"] == saved["frames"]  # updates_per_frame 1, no offline stage
    kept = torch.cat([entry.rows.select(*factories.STORED) for entry in entries])
    # --config with the run's settings.json gives back exactly the settings it recorded (and was started with)
    recorded = json.loads((cfg.output_dir / "settings.json").read_text())
    again = commands.parse(factories.OnlineConfig, ["--config", str(cfg.output_dir / "settings.json")])
    assert factories.settings(again) == recorded == factories.settings(cfg)

    summary = recipe("train_online").main(dataclasses.replace(cfg, resume=True))
    assert summary["frames"] == cfg.frames and summary["updates"] == cfg.frames
    rows = online_rows(cfg.output_dir, cfg.frames)  # every step once: none lost, none collected twice
    for key in factories.STORED:  # the batches after the checkpoint are the ones collected before the kill
        assert torch.equal(rows[saved["frames"] : persisted][key], kept[key]), key
    history = json.loads((cfg.output_dir / "history.json").read_text())
    assert [row["frames"] for row in history] == list(range(20, cfg.frames + 1, 20)) + [cfg.frames]
    # each episode as the rows show it, whole across the checkpoint; the one the kill cut is not finished (the
    # resumed collector starts a new episode at the first step it collects)
    expected, start = [], 0
    for step, done in enumerate(rows["next", "done"].reshape(-1).tolist()):
        start = step if step == persisted else start
        if done:
            expected, start = [*expected, (step + 1, step + 1 - start)], step + 1
    episodes = json.loads((cfg.output_dir / "episodes.json").read_text())
    assert expected and [(row["frames"], row["length"]) for row in episodes] == expected
    assert json.loads((cfg.output_dir / "progress.json").read_text())["episodes"] == len(expected)
    assert len(BatchJournal(cfg.output_dir / "journal")) == 0  # the final checkpoint holds everything


class Killed(BaseException):
    """Stands in for a SIGKILL in-process: the run saves nothing on the way out (see the test below)."""


@pytest.mark.slow
def test_a_budgeted_run_keeps_to_its_human_budget_across_a_kill_and_a_resume(run_dir, recipe, tmp_path, monkeypatch):
    """The budgeted condition at toy size, with rules that would have the expert drive most steps: the human drives
    at most human_budget of the online steps and none in the second half, also when the run is killed past its
    checkpoint and resumed: the budget spent comes back from the checkpoint's counts and the intervened flags of
    the journal's batches, not from the killed process."""
    online = recipe("train_online")
    rules = factories.InterventionConfig(stall_steps=1, stall_factor=1e-6, max_takeovers=100)
    cfg = toy(run_dir, tmp_path / "out", frames=200, checkpoint_every=40, condition="budgeted", human_budget=0.25)
    cfg = dataclasses.replace(cfg, intervention=rules)
    budget = factories.intervention_budget(cfg)
    assert (budget.total_steps, budget.until_step) == (50, 100)
    # killed at 60 env steps, after the batch 40-60 is journalled: no save on the way out, as after a SIGKILL
    save, q_weight_at, killed = online.Run.save, factories.q_weight_at, []

    def kill_at_60(frames, config):  # the recipe calls it once per batch, after counting the batch
        if frames >= 60:
            killed.append(frames)
            raise Killed
        return q_weight_at(frames, config)

    monkeypatch.setattr(online.Run, "save", lambda run: None if killed else save(run))
    monkeypatch.setattr(factories, "q_weight_at", kill_at_60)
    with pytest.raises(Killed):
        online.main(cfg)
    monkeypatch.undo()
    saved = Checkpoint.read_component(cfg.output_dir / "checkpoint", "progress")
    (entry,) = BatchJournal(cfg.output_dir / "journal").entries(since=saved["frames"])
    journalled = int(entry.rows["intervened"].sum())
    assert (saved["frames"], entry.frames_after) == (40, 60) and saved["human_steps"] > 0 and journalled > 0

    summary = online.main(dataclasses.replace(cfg, resume=True))
    human = online_rows(cfg.output_dir, cfg.frames)["intervened"].reshape(-1)  # row i: online step i
    assert summary["condition"] == "budgeted" and (summary["human_budget"], summary["human_until"]) == (50, 100)
    # the budget binds (the rules ask for more) and is kept to: every human step in the first half
    assert summary["human_steps"] == int(human.sum()) == 50 and not human[100:].any()
    assert int(human[:60].sum()) == saved["human_steps"] + journalled  # the recovered batch, as collected
    assert json.loads((cfg.output_dir / "progress.json").read_text())["human_steps"] == 50
    history = json.loads((cfg.output_dir / "history.json").read_text())
    assert [row["train/human_steps"] for row in history if "train/human_steps" in row][-1] == 50
    episodes = json.loads((cfg.output_dir / "episodes.json").read_text())
    assert 0 < sum(row["human_steps"] for row in episodes) <= 50
    assert "| budgeted | 50 | 50 before step 100 |" in (cfg.output_dir / "summary.md").read_text()


def test_a_kill_while_the_checkpoint_is_written_leaves_the_previous_one(tmp_path):
    """A real SIGKILL in the middle of writing a checkpoint folder, and one between the two renames that swap it
    in: the previous folder is what is found (and kept) afterwards."""
    folder = tmp_path / "checkpoint"
    replace_directory(folder, lambda stage: stage.mkdir() or (stage / "step").write_text("1"))
    script = textwrap.dedent(f"""
        import time
        from pathlib import Path
        from kf_torchrl.checkpoints import replace_directory

        def write(stage):
            stage.mkdir()
            (stage / "step").write_text("2")
            Path({str(tmp_path / "writing")!r}).touch()
            time.sleep(60)

        replace_directory(Path({str(folder)!r}), write)
    """)
    process = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.monotonic() + 60
    while not (tmp_path / "writing").exists():
        assert process.poll() is None and time.monotonic() < deadline
        time.sleep(0.02)
    process.kill()
    process.wait(timeout=30)
    assert (folder / "step").read_text() == "1" and (tmp_path / "checkpoint.partial").exists()
    assert (recover_directory(folder) / "step").read_text() == "1"
    assert sorted(path.name for path in tmp_path.iterdir()) == ["checkpoint", "writing"]

    folder.rename(tmp_path / "checkpoint.previous")  # killed between the renames: no checkpoint, the previous aside
    assert (recover_directory(folder) / "step").read_text() == "1"
    replace_directory(folder, lambda stage: stage.mkdir() or (stage / "step").write_text("3"))
    assert (folder / "step").read_text() == "3" and not (tmp_path / "checkpoint.previous").exists()


def test_the_journal_refuses_batches_that_do_not_continue_the_checkpoint(tmp_path):
    journal = BatchJournal(tmp_path / "journal")
    batch = TensorDict({"obs": torch.arange(10.0).reshape(5, 2), "next": {"done": torch.ones(5, 1, dtype=bool)}}, [5])
    for start in (0, 5, 15):  # 10-15 is missing
        journal.append(batch, start, {"takeovers": start})
    (tmp_path / "journal" / "000000000020-000000000025.partial").write_bytes(b"cut short")
    assert len(BatchJournal(tmp_path / "journal")) == 3  # an unfinished write is not a batch
    entries = journal.entries(since=0)  # read one by one: the gap shows at the third
    first, second = next(entries), next(entries)
    assert torch.equal(second.rows["obs"], batch["obs"]) and second.rows["next", "done"].dtype == torch.bool
    assert (first.frames_after, second.record) == (5, {"takeovers": 5})
    with pytest.raises(ValueError, match="does not follow env step 10"):
        list(journal.entries(since=0))
    with pytest.raises(ValueError, match="does not follow env step 3"):  # a checkpoint inside a batch
        list(journal.entries(since=3))
    assert journal.prune(10) == 2 and [entry.frames_before for entry in journal.entries(since=15)] == [15]
    with pytest.raises(ValueError, match="flat batch"):
        journal.append(batch.reshape(1, 5), 20)


@pytest.mark.slow
def test_a_learner_factory_runs_td3bc_through_the_online_recipe(run_dir, recipe, tmp_path, monkeypatch):
    """``--learner-factory td3bc_learner:make_td3bc``: TorchRL's TD3BCLoss trained offline on the demos and online
    by the recipe, checkpointed, evaluated with its target actor; resuming it as another learner is refused."""
    monkeypatch.syspath_prepend(str(HERE))
    td3bc_learner = importlib.import_module("td3bc_learner")
    cfg = toy(run_dir, tmp_path / "td3bc", frames=60, offline_updates=5, learner_factory=FACTORY)
    summary = recipe("train_online").main(cfg)
    assert summary["learner_factory"] == FACTORY and summary["frames"] == 60 and summary["updates"] == 5 + 60
    loss = td3bc_learner.made[-1]
    assert isinstance(loss, TD3BCLoss)
    history = json.loads((cfg.output_dir / "history.json").read_text())
    assert "train/bc_loss" in history[0] and all("train/loss_qvalue" in row for row in history[1:-1])
    encoder, generator, _, _, task_vector = factories.load_inputs(cfg)
    torch.manual_seed(123)  # other initial weights: what the checkpoint restores must come from it
    _, fresh = factories.make_learner(cfg, encoder, task_vector, generator.config.horizon)  # through the import path
    assert isinstance(fresh, TD3BCLoss) and fresh is td3bc_learner.made[-1]
    assert not all(torch.equal(a, b) for a, b in zip(fresh.state_dict().values(), loss.state_dict().values()))
    Checkpoint(loss=fresh).load(cfg.output_dir / "checkpoint", components=["loss"])
    for (name, trained), restored in zip(loss.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(trained, restored), name
    recorded = json.loads((cfg.output_dir / "settings.json").read_text())
    with pytest.raises(ValueError, match="learner_factory"):
        factories.check_resumable(dataclasses.replace(cfg, learner_factory=None, resume=True), recorded)


def test_learner_factories_are_checked(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "bad_learners.py").write_text("def nothing(parts):\n    return None\n")
    with pytest.raises(ValueError, match="package.module:function"):
        factories.OnlineConfig(learner_factory="td3bc_learner.make_td3bc")
    with pytest.raises(ValueError, match="Cal-QL"):
        factories.OnlineConfig(learner_factory=FACTORY, calql_weight=1.0)
    with pytest.raises(ImportError, match="no_such_module"):
        factories.load_learner_factory("no_such_module:make")
    with pytest.raises(ValueError, match="no function 'missing'"):
        factories.load_learner_factory("bad_learners:missing")
    encoder = LatentEncoder(VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8, 8), latent_channels=4)))
    with pytest.raises(TypeError, match=r"must return \(actor, loss\)"):
        factories.make_learner(factories.OnlineConfig(learner_factory="bad_learners:nothing"), encoder, None)


def test_the_options_are_typed_choices(capsys):
    """tyro lists each option's choices in --help and refuses others; the values recorded in results/ stay valid."""
    with pytest.raises(SystemExit):
        commands.parse(factories.OnlineConfig, ["--help"])
    help_text = capsys.readouterr().out
    for choices in ("{keyframe,keyframe_verified,sparse}", "{conrft,bc,sac}", "{scripted,keyboard,gamepad,none}"):
        assert choices in help_text
    assert "--learner-factory" in help_text
    for flag, value in (("--reward", "dense"), ("--loss", "td3"), ("--task", "pipetting"), ("--targets", "random")):
        with pytest.raises(SystemExit):
            commands.parse(factories.OnlineConfig, [flag, value])
    assert commands.parse(factories.OnlineConfig, ["--loss", "sac", "--reward", "sparse"]).loss == "sac"


def test_a_recorded_runs_settings_json_gives_back_its_settings_exactly():
    """Every run kept in results/ (the benchmarks' and the headroom's offline starts): ``--config <its
    settings.json>`` makes the config that records the same settings, key by key (its inputs' fingerprints aside:
    they are what it read, not settings)."""
    paths = sorted((ROOT / "results").glob("*/runs/**/settings.json"))  # the benchmark runs' settings
    # the offline starts', the calibration's candidates included
    starts = sorted((ROOT / "results" / "headroom" / "bc_start").glob("**/settings.json"))
    assert len(paths) >= 96 and len(starts) >= 6  # the sweeps kept so far; more as slices land
    for path in paths + starts:
        recorded = json.loads(path.read_text())
        again = commands.parse(factories.OnlineConfig, ["--config", str(path)])
        assert factories.settings(again, inputs=False) == {k: v for k, v in recorded.items() if k != "inputs"}, path
