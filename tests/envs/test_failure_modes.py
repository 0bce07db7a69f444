"""Every failure mode of every lab task can be produced by hand-made actions, and raises its flag.

A task's mechanics are tested in the task itself, in its difficulty variant and again at their station in the
protocol that composes them (the ``*_TASKS`` tuples); the tests of what only a protocol has are named after it."""

import kf_lab
from kf_lab.tasks import CentrifugeTubeLoading, LiquidTransfer, PetriDishDelidding, TipAttachment
from kf_lab.tasks.liquid_transfer import TUBE_WALL

import numpy as np
import pytest

DELID_TASKS = ("petri_dish_delidding", "sample_run", "petri_dish_delidding_tight_grasp")
LOAD_TASKS = ("centrifuge_tube_loading", "sample_run")
PIPETTING_TASKS = ("pipetting_protocol", "pipetting_protocol_wide_tolerances")
TRANSFER_TASKS = ("liquid_transfer", "liquid_transfer_wide_tube", *PIPETTING_TASKS)
SEAT_TASKS = ("tip_attachment", *PIPETTING_TASKS)


def make(task):
    env = kf_lab.LabEnv(task, obs_mode="state")
    obs, _ = env.reset(seed=0)
    return env, obs["object_state"][:3].astype(np.float64)


def part(env, kind):
    """The env's task if it is a ``kind``, else its protocol part that is."""
    task = env.task
    return task if isinstance(task, kind) else next(p for p in task.parts if isinstance(p, kind))


def station(task, kind):
    """The env at seed 0, its part of class ``kind``, and that part's object position (its object state's first 3)."""
    env, _ = make(task)
    found = part(env, kind)
    return env, found, found.object_state()[:3].astype(np.float64)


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
@pytest.mark.parametrize("task", DELID_TASKS)
def test_delid_missed_grasp(task):
    env, delid, lid = station(task, PetriDishDelidding)
    info = grasp_from_above(env, lid + [0.015, 0, 0])
    assert flags(info) == {"missed_grasp"} and not delid.grasp.active


@pytest.mark.parametrize("task", DELID_TASKS)
def test_delid_premature_release(task):
    env, delid, lid = station(task, PetriDishDelidding)
    grasp_from_above(env, lid)
    assert delid.grasp.active
    drive(env, lid + [0, 0, 0.06], 8, tool=1)
    info = drive(env, lid + [0, 0, 0.06], 2, tool=-1)
    assert flags(info) == {"premature_release"}


@pytest.mark.parametrize("task", DELID_TASKS)
def test_delid_insufficient_lift(task):
    env, _, lid = station(task, PetriDishDelidding)
    grasp_from_above(env, lid)
    drive(env, lid + [0, 0, 0.01], 3, tool=1)
    info = drive(env, lid + [0.08, 0, 0.01], 10, tool=1)
    assert "insufficient_lift" in flags(info)


@pytest.mark.parametrize("task", DELID_TASKS)
def test_delid_base_collision(task):
    env, _, lid = station(task, PetriDishDelidding)
    drive(env, env.robot.tcp_pos, 3, tool=1)  # close the gripper far from the lid
    drive(env, lid + [0, 0, 0.04], 25, tool=1)
    info = drive(env, lid + [0, 0, -0.012], 10, speed=0.5, tool=1)  # closed fingers come down on the dish
    assert flags(info) == {"base_collision"}


# --- centrifuge tube loading -----------------------------------------------------------------------------------
@pytest.mark.parametrize("task", LOAD_TASKS)
def test_load_missed_tube(task):
    env, load, tube = station(task, CentrifugeTubeLoading)
    info = grasp_from_above(env, tube + [0.015, 0, 0.018])
    assert flags(info) == {"missed_tube"} and not load.grasp.active


@pytest.mark.parametrize("task", LOAD_TASKS)
def test_load_early_drop(task):
    env, load, tube = station(task, CentrifugeTubeLoading)
    grasp_from_above(env, tube + [0, 0, 0.018])
    assert load.grasp.active
    drive(env, tube + [0, 0, 0.1], 10, tool=1)
    info = drive(env, tube + [0, 0, 0.1], 2, tool=-1)
    assert flags(info) == {"early_drop"}


@pytest.mark.parametrize("task", LOAD_TASKS)
def test_load_rim_collision_knocks_the_tube_loose(task):
    env, load, tube = station(task, CentrifugeTubeLoading)
    slot = load.object_state()[6:9]
    grasp_from_above(env, tube + [0, 0, 0.018])
    drive(env, tube + [0, 0, 0.068], 6, tool=1)  # lifted 5 cm: the tube's bottom is still below the rim
    for _ in range(30):
        info = drive(env, [slot[0], slot[1], tube[2] + 0.068], 1, tool=1)
        if info["failure_rim_collision"]:
            break
    assert flags(info) == {"rim_collision"} and not load.grasp.active  # the impact knocks it loose


# --- precision liquid transfer ---------------------------------------------------------------------------------
# In the pipetting protocol, from a seated tip lifted out of its box, where the expert leaves it; the failure itself
# is hand-made.
def transfer_station(task):
    """The env and the tube's position, with a tip to handle the liquid."""
    env, _ = make(task)
    if task in PIPETTING_TASKS:
        expert = kf_lab.ScriptedExpert(env, "expert")
        while env.task.stage < env.task.stages.index("Immerse"):
            env.step(expert.act())
    return env, part(env, LiquidTransfer).object_state()[:3].astype(np.float64)


def drive_tip(env, target, steps, speed=1.0, tool=0.0):
    """``drive`` for the end of the tip that handles the liquid (in the protocol, the seated tip, not the nozzle)."""
    info = {}
    for _ in range(steps):
        shift = env.robot.tcp_pos - part(env, LiquidTransfer).tip_end()
        info = drive(env, np.asarray(target) + shift, 1, speed, tool)
    return info


def aspirate(env, tube):
    transfer = part(env, LiquidTransfer)
    immersed = transfer.surface_z() - transfer.difficulty.immersion_depth - 0.002  # a wider tube's surface is lower
    drive_tip(env, [tube[0], tube[1], 0.07], 25, tool=0.8)  # press the plunger on the way
    drive_tip(env, [tube[0], tube[1], immersed], 10)
    return drive_tip(env, [tube[0], tube[1], immersed], 4, tool=-1)  # release it in the liquid


@pytest.mark.parametrize("task", TRANSFER_TASKS)
def test_transfer_misaligned_opening(task):
    env, tube = transfer_station(task)
    beside = part(env, LiquidTransfer).difficulty.opening_radius + TUBE_WALL + 0.005  # past the wall, not on it
    drive_tip(env, [tube[0] + beside, tube[1], 0.07], 25)
    info = drive_tip(env, [tube[0] + beside, tube[1], 0.02], 10)
    assert flags(info) == {"misaligned_opening"}


@pytest.mark.parametrize("task", TRANSFER_TASKS)
def test_transfer_tube_wall_hit(task):
    env, tube = transfer_station(task)
    drive_tip(env, [tube[0], tube[1], 0.07], 25)
    drive_tip(env, [tube[0], tube[1], 0.03], 8)
    info = drive_tip(env, [tube[0] + 0.02, tube[1], 0.03], 3)  # the tip's shaft against the wall
    assert flags(info) == {"tube_wall_hit"}


@pytest.mark.parametrize("task", TRANSFER_TASKS)
def test_transfer_early_dispense(task):
    env, tube = transfer_station(task)
    stages = env.task.stages
    assert aspirate(env, tube)["stage_name"] == stages[stages.index("Aspirate") + 1]
    drive_tip(env, [tube[0], tube[1], 0.07], 8)
    info = drive_tip(env, [tube[0], tube[1], 0.07], 4, tool=1)  # dispense above the tube, not over the dish
    assert flags(info) == {"early_dispense"} and not info["is_success"]


def test_transfer_drops_within_the_spill_tolerance_are_no_early_dispense():
    env, tube = transfer_station("liquid_transfer_wide_tube")
    task, tolerance = env.task, env.task.difficulty.spill_tolerance
    aspirate(env, tube)
    drive_tip(env, [tube[0], tube[1], 0.07], 8)  # above the tube: what is pressed out now is spilled
    spilled = []
    while task.spilled_volume <= tolerance:
        info = drive_tip(env, [tube[0], tube[1], 0.07], 1, tool=0.05)  # a creeping plunger
        spilled.append(task.spilled_volume)
        assert ("early_dispense" in flags(info)) == (task.spilled_volume > tolerance)
    assert 0 < spilled[-2] <= tolerance < spilled[-1] and not info["is_success"]


# --- pipette tip attachment ------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", SEAT_TASKS)
def test_seat_misalignment(task):
    env, seating, tip = station(task, TipAttachment)
    off = seating.difficulty.align_tolerance + 0.0015  # within the rim, outside the engagement
    drive(env, tip + [off, 0, 0.005], 30)
    info = drive(env, tip + [off, 0, -0.002], 5, speed=0.3)
    assert flags(info) == {"misalignment"}


@pytest.mark.parametrize("task", SEAT_TASKS)
def test_seat_insertion_error(task):
    env, _, tip = station(task, TipAttachment)
    drive(env, tip + [0, 0, 0.005], 30)
    info = drive(env, tip + [0, 0, -0.014], 7, speed=0.3)
    assert flags(info) == {"insertion_error"}


@pytest.mark.parametrize("task", SEAT_TASKS)
def test_seat_tip_slips_off_after_a_partial_press(task):
    env, seating, tip = station(task, TipAttachment)
    drive(env, tip + [0, 0, 0.005], 30)
    drive(env, tip + [0, 0, 0.001 - seating.difficulty.seat_depth], 5, speed=0.3)  # gripped, not seated
    info = drive(env, tip + [0, 0, 0.03], 7, speed=0.5)
    assert flags(info) == {"tip_slip"} and not seating.seat.active


# --- what only the protocols have: tip disposal, the centrifuge's lid -------------------------------------------
# object_state of the pipetting protocol: tip attachment's, liquid transfer's (the tube at [10:13]), tip disposal's
# (the bin at [20:23]).
@pytest.mark.parametrize("task", PIPETTING_TASKS)
def test_pipetting_bin_collision(task):
    env, _ = transfer_station(task)
    bin_centre = env.task.object_state()[20:23].astype(np.float64)
    drive_tip(env, bin_centre + [0.02, 0.012, 0.09], 30)
    info = drive_tip(env, bin_centre + [0.02, 0.012, 0.05], 6)  # down onto the stripper beside its slot
    assert flags(info) == {"bin_collision"}


@pytest.mark.parametrize("task", PIPETTING_TASKS)
def test_pipetting_dirty_eject(task):
    env, tube = transfer_station(task)
    bin_centre = env.task.object_state()[20:23].astype(np.float64)
    aspirate(env, tube)
    drive_tip(env, [tube[0], tube[1], 0.09], 8)
    drive_tip(env, bin_centre + [-0.012, 0, 0.09], 25)
    drive_tip(env, bin_centre + [-0.012, 0, 0.025], 15, speed=0.5)  # the collar under the stripper's underside
    drive_tip(env, bin_centre + [0.01, 0, 0.025], 8, speed=0.5)  # the nozzle along the slot
    info = drive(env, env.robot.tcp_pos + [0, 0, 0.03], 3)  # rise: the stripper pulls the tip off, liquid and all
    assert flags(info) == {"dirty_eject"} and env.task.disposal.stripped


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
    """As many tests run on each task as it has failure modes: those of the mechanics it has, those named after it."""
    groups = {"delid": DELID_TASKS, "load": LOAD_TASKS, "transfer": TRANSFER_TASKS, "seat": SEAT_TASKS}
    groups |= {"pipetting": PIPETTING_TASKS, "sample": ("sample_run",)}
    prefixes = tuple(f"test_{group}_" for group, tasks in groups.items() if task in tasks)
    tested = [name for name in globals() if name.startswith(prefixes)]
    assert len(tested) >= len(kf_lab.TASKS[task].failure_modes)
