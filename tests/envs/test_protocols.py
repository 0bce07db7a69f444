"""The bench protocols: long horizons, composed of the four tasks' mechanics, difficulty knobs that reach the parts,
an expert that takes over mid-protocol. Specs, success rates, stage order, seeding and rendering are the suite's
tests parametrised over every task (test_lab_env.py); every failure flag by hand is in test_failure_modes.py."""

import kf_lab
from kf_lab.tasks import (
    CentrifugeTubeDifficulty,
    LiquidTransfer,
    LiquidTransferDifficulty,
    PipettingProtocolDifficulty,
    ProtocolTask,
    SampleRunDifficulty,
    TipAttachment,
    TipAttachmentDifficulty,
)

import gymnasium as gym
import numpy as np
import pytest

from kf_torchrl.transforms import TASK_PRESETS

PROTOCOLS = kf_lab.PROTOCOL_TASKS
LONG_TASKS = tuple(task for task in kf_lab.TASK_NAMES if issubclass(kf_lab.TASKS[task], ProtocolTask))  # variants too


def test_the_paper_tasks_stay_apart_from_the_protocols():
    assert kf_lab.PAPER_TASKS == (
        "petri_dish_delidding",
        "centrifuge_tube_loading",
        "liquid_transfer",
        "tip_attachment",
    )
    assert PROTOCOLS == ("pipetting_protocol", "sample_run")
    assert kf_lab.TASK_NAMES == kf_lab.PAPER_TASKS + PROTOCOLS + kf_lab.VARIANT_TASKS == tuple(kf_lab.ENV_IDS)
    for task in kf_lab.TASK_NAMES:
        assert gym.spec(kf_lab.ENV_IDS[task]).max_episode_steps == kf_lab.TASKS[task].max_episode_steps
        assert task in TASK_PRESETS  # KeyframeProgressReward.from_preset(task, ...) works for every task


@pytest.mark.parametrize("task", LONG_TASKS)
def test_a_protocol_is_long_horizon_and_its_expert_flags_nothing(task):
    stages = kf_lab.TASKS[task].stages
    assert len(stages) >= 6 and len(set(stages)) == len(stages)
    env = kf_lab.LabEnv(task, obs_mode="state")
    for seed in range(3):
        episode = kf_lab.run_expert_episode(env, kf_lab.ScriptedExpert(env, "expert"), seed)
        assert episode.success and episode.length >= 150, (seed, episode.length)  # 15 s and more at 10 Hz
        assert not [key for key, value in episode.info.items() if key.startswith("failure_") and value]


@pytest.mark.parametrize("task", PROTOCOLS)
def test_a_protocol_is_its_parts_stages_and_flags_in_order(task):
    protocol = kf_lab.make_task(task)
    names = [part.stages[local] for part, local in map(protocol.part_of_stage, range(len(protocol.stages)))]
    assert len(names) == len(protocol.stages) and protocol.part_of_stage(0) == (protocol.parts[0], 0)
    assert [mode for part in protocol.parts for mode in part.failure_modes] == list(protocol.failure_modes)
    env = kf_lab.LabEnv(protocol, obs_mode="state")
    env.reset(seed=0)
    assert all(part.failures is protocol.failures for part in protocol.parts)  # one latched dict


def test_the_pipetting_protocol_reuses_tip_attachment_and_liquid_transfer():
    protocol = kf_lab.make_task("pipetting_protocol")
    assert isinstance(protocol.tip, TipAttachment) and isinstance(protocol.transfer, LiquidTransfer)
    assert protocol.part_of_stage(protocol.stages.index("Aspirate")) == (protocol.transfer, 1)


@pytest.mark.parametrize("steps", [60, 150])
@pytest.mark.parametrize("task", PROTOCOLS)
def test_the_expert_takes_over_mid_protocol(task, steps):
    env = kf_lab.LabEnv(task, obs_mode="state")
    demonstrator, expert = kf_lab.ScriptedExpert(env, "non_expert", seed=1), kf_lab.ScriptedExpert(env, "expert")
    env.reset(seed=1)
    for step in range(env.task.max_episode_steps):
        _, _, terminated, _, info = env.step((demonstrator if step < steps else expert).act())
        if terminated:
            break
    assert info["is_success"]


@pytest.mark.parametrize(
    "task, difficulty, part, knob, value",
    [
        (
            "pipetting_protocol",
            PipettingProtocolDifficulty(
                object_range=0.0,
                tip=TipAttachmentDifficulty(align_tolerance=0.001),
                transfer=LiquidTransferDifficulty(target_volume=50.0),
                slot_half_width=0.003,
            ),
            "transfer",
            "target_volume",
            50.0,
        ),
        (
            "sample_run",
            SampleRunDifficulty(
                object_range=0.0, load=CentrifugeTubeDifficulty(slot_clearance=0.0015), closed_angle=0.1
            ),
            "load",
            "slot_clearance",
            0.0015,
        ),
    ],
)
def test_the_difficulty_knobs_reach_the_parts(task, difficulty, part, knob, value):
    protocol = kf_lab.make_task(task, difficulty)
    assert getattr(getattr(protocol, part).difficulty, knob) == value
    assert all(getattr(p.difficulty, "object_range", 0.0) == 0.0 for p in protocol.parts)  # the protocol's range
    env = kf_lab.LabEnv(protocol, obs_mode="state")
    first, _ = env.reset(seed=0)
    again, _ = env.reset(seed=1)
    np.testing.assert_array_equal(first["object_state"], again["object_state"])  # every station at its place
    assert kf_lab.run_expert_episode(env, kf_lab.ScriptedExpert(env, "expert"), 0).success


def test_nested_difficulties_are_checked():
    with pytest.raises(ValueError, match="tip must be a TipAttachmentDifficulty"):
        PipettingProtocolDifficulty(tip=LiquidTransferDifficulty())
    with pytest.raises(ValueError, match="load must be a CentrifugeTubeDifficulty"):
        SampleRunDifficulty(load=TipAttachmentDifficulty())
    with pytest.raises(ValueError, match="slot_half_width must be finite and >= 0"):
        PipettingProtocolDifficulty(slot_half_width=-0.001)
