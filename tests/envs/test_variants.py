"""The difficulty variants: the paper's task under a setting of its own, kept apart from it by name."""

import kf_lab
from kf_lab.tasks import LiquidTransfer, LiquidTransferDifficulty, PetriDishDelidding, PipettingProtocol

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
