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


# --- the pipetting protocol: the same mechanics at their stations, and tip disposal -------------------------------
# object_state: tip attachment's (the tip at [0:3]), liquid transfer's (the tube at [10:13]), tip disposal's (the
# bin at [20:23]). Liquid and disposal failures start from a seated tip lifted out of its box, where the expert leaves
# it; the failure itself is hand-made.
def seated_tip(env):
    expert = kf_lab.ScriptedExpert(env, "expert")
    while env.task.stage < env.task.stages.index("Immerse"):
        env.step(expert.act())
    return env.task.object_state().astype(np.float64)


def drive_tip(env, target, steps, speed=1.0, tool=0.0):
    """``drive`` for the seated tip's end rather than the nozzle."""
    info = {}
    for _ in range(steps):
        shift = env.robot.tcp_pos - env.task.transfer.tip_end()
        info = drive(env, np.asarray(target) + shift, 1, speed, tool)
    return info


def aspirate(env, tube):
    drive_tip(env, [tube[0], tube[1], 0.07], 25, tool=0.8)  # press the plunger on the way
    drive_tip(env, [tube[0], tube[1], 0.02], 10)
    return drive_tip(env, [tube[0], tube[1], 0.02], 4, tool=-1)  # release it in the liquid


def test_pipetting_misalignment():
    env, tip = make("pipetting_protocol")
    drive(env, tip + [0.003, 0, 0.005], 30)
    info = drive(env, tip + [0.003, 0, -0.002], 5, speed=0.3)
    assert flags(info) == {"misalignment"}


def test_pipetting_insertion_error():
    env, tip = make("pipetting_protocol")
    drive(env, tip + [0, 0, 0.005], 30)
    info = drive(env, tip + [0, 0, -0.014], 7, speed=0.3)
    assert flags(info) == {"insertion_error"}


def test_pipetting_tip_slip():
    env, tip = make("pipetting_protocol")
    drive(env, tip + [0, 0, 0.005], 30)
    drive(env, tip + [0, 0, -0.003], 5, speed=0.3)
    info = drive(env, tip + [0, 0, 0.03], 7, speed=0.5)
    assert flags(info) == {"tip_slip"} and not env.task.tip.seat.active


def test_pipetting_misaligned_opening():
    env, _ = make("pipetting_protocol")
    tube = seated_tip(env)[10:13]
    drive_tip(env, [tube[0] + 0.018, tube[1], 0.07], 25)
    info = drive_tip(env, [tube[0] + 0.018, tube[1], 0.02], 10)
    assert flags(info) == {"misaligned_opening"}


def test_pipetting_tube_wall_hit():
    env, _ = make("pipetting_protocol")
    tube = seated_tip(env)[10:13]
    drive_tip(env, [tube[0], tube[1], 0.07], 25)
    drive_tip(env, [tube[0], tube[1], 0.03], 8)
    info = drive_tip(env, [tube[0] + 0.02, tube[1], 0.03], 3)  # the seated tip's shaft against the wall
    assert flags(info) == {"tube_wall_hit"}


def test_pipetting_early_dispense():
    env, _ = make("pipetting_protocol")
    tube = seated_tip(env)[10:13]
    assert aspirate(env, tube)["stage_name"] == "Withdraw"
    drive_tip(env, [tube[0], tube[1], 0.07], 8)
    info = drive_tip(env, [tube[0], tube[1], 0.07], 4, tool=1)  # dispense above the tube, not over the dish
    assert flags(info) == {"early_dispense"} and not info["is_success"]


def test_pipetting_bin_collision():
    env, _ = make("pipetting_protocol")
    bin_centre = seated_tip(env)[20:23]
    drive_tip(env, bin_centre + [0.02, 0.012, 0.09], 30)
    info = drive_tip(env, bin_centre + [0.02, 0.012, 0.05], 6)  # down onto the stripper beside its slot
    assert flags(info) == {"bin_collision"}


def test_pipetting_dirty_eject():
    env, _ = make("pipetting_protocol")
    state = seated_tip(env)
    tube, bin_centre = state[10:13], state[20:23]
    aspirate(env, tube)
    drive_tip(env, [tube[0], tube[1], 0.09], 8)
    drive_tip(env, bin_centre + [-0.012, 0, 0.09], 25)
    drive_tip(env, bin_centre + [-0.012, 0, 0.025], 15, speed=0.5)  # the collar under the stripper's underside
    drive_tip(env, bin_centre + [0.01, 0, 0.025], 8, speed=0.5)  # the nozzle along the slot
    info = drive(env, env.robot.tcp_pos + [0, 0, 0.03], 3)  # rise: the stripper pulls the tip off, liquid and all
    assert flags(info) == {"dirty_eject"} and env.task.disposal.stripped


# --- the sample run: de-lidding, tube loading, the centrifuge's lid ---------------------------------------------
# object_state: de-lidding's (the lid at [0:3]), tube loading's (the tube at [9:12], the slot at [15:18]), the lid's.
def test_sample_missed_grasp():
    env, lid = make("sample_run")
    info = grasp_from_above(env, lid + [0.015, 0, 0])
    assert flags(info) == {"missed_grasp"} and not env.task.delid.grasp.active


def test_sample_premature_release():
    env, lid = make("sample_run")
    grasp_from_above(env, lid)
    assert env.task.delid.grasp.active
    drive(env, lid + [0, 0, 0.06], 8, tool=1)
    info = drive(env, lid + [0, 0, 0.06], 2, tool=-1)
    assert flags(info) == {"premature_release"}


def test_sample_insufficient_lift():
    env, lid = make("sample_run")
    grasp_from_above(env, lid)
    drive(env, lid + [0, 0, 0.01], 3, tool=1)
    info = drive(env, lid + [0.08, 0, 0.01], 10, tool=1)
    assert "insufficient_lift" in flags(info)


def test_sample_base_collision():
    env, lid = make("sample_run")
    drive(env, env.robot.tcp_pos, 3, tool=1)  # close the gripper far from the lid
    drive(env, lid + [0, 0, 0.04], 25, tool=1)
    info = drive(env, lid + [0, 0, -0.012], 10, speed=0.5, tool=1)  # closed fingers come down on the dish
    assert flags(info) == {"base_collision"}


def test_sample_missed_tube():
    env, _ = make("sample_run")
    tube = env.task.object_state()[9:12].astype(np.float64)
    info = grasp_from_above(env, tube + [0.015, 0, 0.018])
    assert flags(info) == {"missed_tube"} and not env.task.load.grasp.active


def test_sample_early_drop():
    env, _ = make("sample_run")
    tube = env.task.object_state()[9:12].astype(np.float64)
    grasp_from_above(env, tube + [0, 0, 0.018])
    assert env.task.load.grasp.active
    drive(env, tube + [0, 0, 0.1], 10, tool=1)
    info = drive(env, tube + [0, 0, 0.1], 2, tool=-1)
    assert flags(info) == {"early_drop"}


def test_sample_rim_collision_knocks_the_tube_loose():
    env, _ = make("sample_run")
    state = env.task.object_state().astype(np.float64)
    tube, slot = state[9:12], state[15:18]
    grasp_from_above(env, tube + [0, 0, 0.018])
    drive(env, tube + [0, 0, 0.068], 6, tool=1)  # lifted 5 cm: the tube's bottom is still below the rim
    for _ in range(30):
        info = drive(env, [slot[0], slot[1], tube[2] + 0.068], 1, tool=1)
        if info["failure_rim_collision"]:
            break
    assert flags(info) == {"rim_collision"} and not env.task.load.grasp.active  # the impact knocks it loose


def test_sample_lid_slam():
    env, _ = make("sample_run")
    lid = env.task.lid
    drive(env, lid.handle() + [0, 0, 0.04], 30, tool=-1)
    drive(env, lid.handle(), 10, speed=0.6, tool=-1)
    drive(env, lid.handle(), 2, tool=1)  # grip the handle
    assert lid.engaged
    drive(env, lid.handle(1.0), 10, tool=1)  # pull the lid past the vertical
    info = drive(env, env.robot.tcp_pos, 2, tool=-1)  # and let go: it falls shut
    assert flags(info) == {"lid_slam"} and lid.closed


@pytest.mark.parametrize("task", kf_lab.TASK_NAMES)
def test_every_failure_mode_is_tested(task):
    tested = {name for name in globals() if name.startswith("test_")}
    prefix = {
        "petri_dish_delidding": "petri",
        "centrifuge_tube_loading": "centrifuge",
        "liquid_transfer": "liquid",
        "tip_attachment": "tip",
        "pipetting_protocol": "pipetting",
        "sample_run": "sample",
    }[task]
    assert sum(name.startswith(f"test_{prefix}_") for name in tested) >= len(kf_lab.TASKS[task].failure_modes)
