"""Every failure mode of every lab task can be produced by hand-made actions, and raises its flag."""

import kf_lab

import numpy as np
import pytest


def make(task):
    env = kf_lab.LabEnv(task, obs_mode="state")
    obs, _ = env.reset(seed=0)
    return env, obs["object_state"][:3].astype(np.float64)


def drive(env, target, steps, speed=1.0, tool=0.0):
    """Moves the TCP towards ``target`` for ``steps`` steps with the tool action held at ``tool``."""
    info = {}
    for _ in range(steps):
        action = np.zeros(7)
        action[:3] = np.clip((np.asarray(target) - env.robot.tcp_pos) / env.robot.scale.translation, -speed, speed)
        action[6] = tool
        _, _, _, _, info = env.step(action)
    return info


def flags(info):
    return {key[len("failure_") :] for key, value in info.items() if key.startswith("failure_") and value}


def grasp_from_above(env, point, height=0.04):
    drive(env, point + [0, 0, height], 25, tool=-1)
    drive(env, point, 10, speed=0.6, tool=-1)
    return drive(env, point, 2, tool=1)


# --- petri dish de-lidding -------------------------------------------------------------------------------------
def test_petri_missed_grasp():
    env, lid = make("petri_dish_delidding")
    info = grasp_from_above(env, lid + [0.015, 0, 0])
    assert flags(info) == {"missed_grasp"} and not env.task.grasp.active


def test_petri_premature_release():
    env, lid = make("petri_dish_delidding")
    grasp_from_above(env, lid)
    assert env.task.grasp.active
    drive(env, lid + [0, 0, 0.06], 8, tool=1)
    info = drive(env, lid + [0, 0, 0.06], 2, tool=-1)
    assert flags(info) == {"premature_release"}


def test_petri_insufficient_lift():
    env, lid = make("petri_dish_delidding")
    grasp_from_above(env, lid)
    drive(env, lid + [0, 0, 0.01], 3, tool=1)
    info = drive(env, lid + [0.08, 0, 0.01], 10, tool=1)
    assert "insufficient_lift" in flags(info)


def test_petri_base_collision():
    env, lid = make("petri_dish_delidding")
    drive(env, env.robot.tcp_pos, 3, tool=1)  # close the gripper far from the lid
    drive(env, lid + [0, 0, 0.04], 25, tool=1)
    info = drive(env, lid + [0, 0, -0.012], 10, speed=0.5, tool=1)  # closed fingers come down on the dish
    assert flags(info) == {"base_collision"}


# --- centrifuge tube loading -----------------------------------------------------------------------------------
def test_centrifuge_missed_tube():
    env, tube = make("centrifuge_tube_loading")
    info = grasp_from_above(env, tube + [0.015, 0, 0.018])
    assert flags(info) == {"missed_tube"} and not env.task.grasp.active


def test_centrifuge_early_drop():
    env, tube = make("centrifuge_tube_loading")
    grasp_from_above(env, tube + [0, 0, 0.018])
    assert env.task.grasp.active
    drive(env, tube + [0, 0, 0.1], 10, tool=1)
    info = drive(env, tube + [0, 0, 0.1], 2, tool=-1)
    assert flags(info) == {"early_drop"}


def test_centrifuge_rim_collision_knocks_the_tube_loose():
    env, tube = make("centrifuge_tube_loading")
    slot = env.task.object_state()[6:9]
    grasp_from_above(env, tube + [0, 0, 0.018])
    drive(env, tube + [0, 0, 0.068], 6, tool=1)  # lifted 5 cm: the tube's bottom is still below the rim
    info = drive(env, [slot[0], slot[1], tube[2] + 0.068], 20, tool=1)
    assert "rim_collision" in flags(info) and not env.task.grasp.active


# --- precision liquid transfer ---------------------------------------------------------------------------------
def test_liquid_misaligned_opening():
    env, tube = make("liquid_transfer")
    drive(env, [tube[0] + 0.018, tube[1], 0.07], 25)
    info = drive(env, [tube[0] + 0.018, tube[1], 0.02], 10)
    assert flags(info) == {"misaligned_opening"}


def test_liquid_tube_wall_hit():
    env, tube = make("liquid_transfer")
    drive(env, [tube[0], tube[1], 0.07], 25)
    drive(env, [tube[0], tube[1], 0.03], 8)
    info = drive(env, [tube[0] + 0.02, tube[1], 0.03], 3)
    assert flags(info) == {"tube_wall_hit"}


def test_liquid_early_dispense():
    env, tube = make("liquid_transfer")
    drive(env, [tube[0], tube[1], 0.07], 25, tool=0.8)  # press the plunger on the way
    drive(env, [tube[0], tube[1], 0.02], 10)
    info = drive(env, [tube[0], tube[1], 0.02], 4, tool=-1)  # release it in the liquid: aspirate
    assert info["stage_name"] == "Lift"
    drive(env, [tube[0], tube[1], 0.07], 8)
    info = drive(env, [tube[0], tube[1], 0.07], 4, tool=1)  # dispense above the tube, not over the dish
    assert flags(info) == {"early_dispense"} and not info["is_success"]


# --- pipette tip attachment ------------------------------------------------------------------------------------
def test_tip_misalignment():
    env, tip = make("tip_attachment")
    drive(env, tip + [0.003, 0, 0.005], 25)
    info = drive(env, tip + [0.003, 0, -0.002], 5, speed=0.3)
    assert flags(info) == {"misalignment"}


def test_tip_insertion_error():
    env, tip = make("tip_attachment")
    drive(env, tip + [0, 0, 0.005], 25)
    info = drive(env, tip + [0, 0, -0.014], 7, speed=0.3)
    assert flags(info) == {"insertion_error"}


def test_tip_slips_off_after_a_partial_press():
    env, tip = make("tip_attachment")
    drive(env, tip + [0, 0, 0.005], 25)
    drive(env, tip + [0, 0, -0.003], 5, speed=0.3)
    info = drive(env, tip + [0, 0, 0.03], 7, speed=0.5)
    assert flags(info) == {"tip_slip"} and not env.task.seat.active


@pytest.mark.parametrize("task", kf_lab.TASK_NAMES)
def test_every_failure_mode_is_tested(task):
    tested = {name for name in globals() if name.startswith("test_")}
    prefix = {
        "petri_dish_delidding": "petri",
        "centrifuge_tube_loading": "centrifuge",
        "liquid_transfer": "liquid",
        "tip_attachment": "tip",
    }[task]
    assert sum(name.startswith(f"test_{prefix}_") for name in tested) >= len(kf_lab.TASKS[task].failure_modes)
