"""The difficulty variants: the paper's task under a setting of its own, kept apart from it by name."""

import kf_lab
from kf_lab.tasks import LiquidTransfer, LiquidTransferDifficulty, PetriDishDelidding, PipettingProtocol, TipAttachment
from kf_lab.tasks.tip_attachment import APPROACH_HEIGHT, HOVER_HEIGHT

import numpy as np
import pytest

BASES = {
    "liquid_transfer_wide_tube": LiquidTransfer,
    "petri_dish_delidding_tight_grasp": PetriDishDelidding,
    "pipetting_protocol_wide_tolerances": PipettingProtocol,
}


def test_every_variant_names_its_base_task():
    assert set(kf_lab.VARIANT_TASKS) == set(BASES)


@pytest.mark.parametrize("variant", kf_lab.VARIANT_TASKS)
def test_a_variant_is_its_task_at_another_difficulty(variant):
    task, base = kf_lab.make_task(variant), BASES[variant]()
    assert isinstance(task, type(base)) and task.name == variant != base.name
    assert (task.stages, task.failure_modes) == (base.stages, base.failure_modes)
    assert task.max_episode_steps >= base.max_episode_steps
    assert type(task.difficulty) is type(base.difficulty) and task.difficulty != base.difficulty
    assert base.difficulty == base.difficulty_class()  # the paper's task keeps the paper's setting


def test_a_given_difficulty_overrides_the_variants_own():
    paper = LiquidTransferDifficulty()
    assert kf_lab.make_task("liquid_transfer_wide_tube", paper).difficulty == paper


def test_the_wide_tube_is_wider_and_fuller_in_the_scene():
    env = kf_lab.LabEnv("liquid_transfer_wide_tube", obs_mode="state")
    env.reset(seed=0)
    assert env.task.column_area == pytest.approx(3.14159265 * 0.010**2)
    assert env.task.tube_volume == 7500.0 and env.task.object_state()[6] == 1.0  # the tube's share of its volume
    assert env.task._enough(56.0) and not env.task._enough(55.9)  # 70% of the 80 uL counts as transferred


def test_a_tube_volume_that_overflows_the_tube_is_refused():
    with pytest.raises(ValueError, match="stay below the rim"):
        LiquidTransferDifficulty(opening_radius=0.010, tube_volume=12000.0)


@pytest.mark.parametrize("fraction", [0.0, 1.2])
def test_a_target_fraction_outside_0_1_is_refused(fraction):
    with pytest.raises(ValueError, match="target_fraction"):
        LiquidTransferDifficulty(target_fraction=fraction)


@pytest.mark.parametrize(
    ("task", "descends"), [("tip_attachment", False), ("pipetting_protocol_wide_tolerances", True)]
)
def test_the_expert_descends_onto_the_tip_within_a_tolerance_wider_than_3_mm(task, descends):
    # 3.5 mm off the tip's axis, 1 cm above it: outside the paper's 1.5 mm (and the expert's 3 mm), inside 4 mm
    env = kf_lab.LabEnv(task, obs_mode="state")
    env.reset(seed=0)
    seating = env.task if isinstance(env.task, TipAttachment) else env.task.parts[0]
    goal = seating.data.xpos[seating.tip] + [0.0035, 0.0, 0.01]
    for _ in range(40):
        action = np.zeros(7)
        action[:3] = np.clip((goal - env.robot.tcp_pos) / env.robot.scale.translation, -0.5, 0.5)
        env.step(action)
    assert seating.lateral_error() == pytest.approx(0.0035, abs=3e-4)
    assert -seating.depth() == pytest.approx(0.01, abs=5e-4)
    target_height = seating.expert_plan().target[2] - seating.hole[2]
    assert target_height == pytest.approx(HOVER_HEIGHT if descends else APPROACH_HEIGHT)
