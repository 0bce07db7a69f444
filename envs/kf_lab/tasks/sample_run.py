"""Protocol 2, a sample run: de-lid the dish, pick the tube from the rack, load it into the centrifuge, close its lid.

Composed of petri dish de-lidding (``PetriDishDelidding`` at its own station), centrifuge tube loading
(``CentrifugeTubeLoading``, its centrifuge with a hinged lid instead of the fixed open one) and ``LidClosing``.

Lid rule (geometry only, deterministic; the lid has no collision geometry). The lid turns about its hinge at the
back of the housing, from open (``OPEN_ANGLE``, leaning back past the vertical) to closed (0, covering the
housing and the loaded tube); its angle is task state, like a liquid volume:

1. Grip. Closing the gripper with the TCP within ``handle_tolerance`` of the handle (a tab on the lid's front edge)
   grips it; the fingers stop on the tab.
2. Follow. While gripped, the lid's angle is the angle of the TCP about the hinge. Pulled more than ``handle_slip``
   off the handle's circle, the handle slips out of the fingers (as if let go of).
3. Let go. Opened below ``closed_angle`` the lid is set down closed; opened anywhere else in front of the vertical
   it falls shut under its own weight, flagging ``lid_slam``; behind the vertical it falls back open.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np

from ..scene import GRIPPER_MAX_HALF_OPENING, VISUAL
from ..sim import body_id, geom_ids
from .base import Plan
from .centrifuge_tube import HOUSING_RADIUS, RIM_TOP_Z, CentrifugeTubeDifficulty, CentrifugeTubeLoading
from .petri_dish import PetriDishDelidding, PetriDishDifficulty
from .protocol import ProtocolDifficulty, ProtocolStep, ProtocolTask

# Stations: the dish and its mat in the front row, the rack and the centrifuge behind them.
DISH_CENTRE = np.array([-0.1, -0.04, 0.0])
RACK_CENTRE = np.array([-0.09, 0.09, 0.0])
CENTRIFUGE_CENTRE = np.array([0.11, 0.08, 0.0])

HINGE_Z = 0.096  # closed, the lid clears a loaded tube's cap
OPEN_ANGLE = 1.85  # radians: open, leaning back past the vertical against its stop
HANDLE_HALF = 0.006  # half-width of the handle tab, which the fingers close on
HANDLE_RADIUS = 2 * HOUSING_RADIUS + HANDLE_HALF  # from the hinge axis to the handle's centre
HANDLE_CLOSURE = 1.0 - HANDLE_HALF / GRIPPER_MAX_HALF_OPENING
ARC_STEP = 0.1  # radians ahead along the arc that the expert's target leads the lid by
SLOW_ANGLE = 0.5  # below this angle the expert lowers the lid onto the housing at a precision speed
DONE_Z = 0.17


@dataclass(frozen=True)
class SampleRunDifficulty(ProtocolDifficulty):
    """Difficulty knobs of the sample run (defaults: the four tasks' settings).

    Args:
        object_range: side of the square in which the dish and the rack are each drawn (the centrifuge does not
            move); it replaces the ``object_range`` of ``delid`` and ``load``.
        delid: the petri dish de-lidding knobs (grasp and placement tolerances, lift, base push).
        load: the centrifuge tube loading knobs (grasp, alignment, slot clearance, insertion depth, rack push).
        handle_tolerance: largest TCP-to-handle distance at which closing the gripper grips the lid's handle.
        handle_slip: how far off the handle's circle the gripped handle may be pulled before it slips out.
        closed_angle: largest lid angle (radians) at which letting go sets the lid down closed; let go of higher
            (in front of the vertical), it slams shut.

    Examples:
        >>> d = SampleRunDifficulty(load=CentrifugeTubeDifficulty(slot_clearance=0.0015), closed_angle=0.1)
        >>> d.load.slot_clearance, d.delid.min_lift, d.handle_tolerance
        (0.0015, 0.04, 0.006)
    """

    part_knobs: ClassVar = {"delid": PetriDishDifficulty, "load": CentrifugeTubeDifficulty}
    object_range: float = 0.03
    delid: PetriDishDifficulty = dataclasses.field(default_factory=PetriDishDifficulty)
    load: CentrifugeTubeDifficulty = dataclasses.field(default_factory=CentrifugeTubeDifficulty)
    handle_tolerance: float = 0.006
    handle_slip: float = 0.04
    closed_angle: float = 0.15

    def __post_init__(self):
        super().__post_init__()
        if not self.closed_angle < math.pi / 2:
            raise ValueError(f"closed_angle must be below pi / 2, got {self.closed_angle}")


class LidClosing(ProtocolStep):
    """Grip handle > Close lid: lower the centrifuge's hinged lid by its handle (see the module docstring).

    Failure mode: ``lid_slam`` (the lid let go of, or slipping out of the fingers, in front of the vertical and
    above ``closed_angle``, falls shut).

    Args:
        difficulty: a ``SampleRunDifficulty``.
        centrifuge_centre: position of the centrifuge whose lid this is.

    Examples:
        >>> lid = LidClosing(SampleRunDifficulty(), CENTRIFUGE_CENTRE)
        >>> lid.stages, lid.failure_modes, lid.handle(0.0).round(3).tolist()  # closed: in front of the housing
        (('Grip handle', 'Close lid'), ('lid_slam',), [0.11, 0.019, 0.096])
    """

    name = "lid_closing"
    stages = ("Grip handle", "Close lid")
    failure_modes = ("lid_slam",)

    def __init__(self, difficulty, centrifuge_centre):
        super().__init__(difficulty)
        self.hinge = np.asarray(centrifuge_centre, dtype=np.float64) + [0.0, HOUSING_RADIUS, HINGE_Z]
        self.angle, self.engaged = OPEN_ANGLE, False

    def objects_xml(self) -> str:
        r, skirt, lid = HOUSING_RADIUS, HINGE_Z - RIM_TOP_Z, 'rgba="0.55 0.75 0.85 0.9"'
        x, y, z = self.hinge
        return f"""
    <body name="centrifuge_lid" pos="{x} {y} {z}">
      <geom name="centrifuge_lid_top" type="box" pos="0 {-r} 0" size="{r} {r} 0.0015" {lid} {VISUAL}/>
      <geom name="centrifuge_lid_front" type="box" pos="0 {-2 * r} {-skirt / 2}" size="{r} 0.0015 {skirt / 2}" {lid} {VISUAL}/>
      <geom name="centrifuge_lid_left" type="box" pos="{-r} {-r} {-skirt / 2}" size="0.0015 {r} {skirt / 2}" {lid} {VISUAL}/>
      <geom name="centrifuge_lid_right" type="box" pos="{r} {-r} {-skirt / 2}" size="0.0015 {r} {skirt / 2}" {lid} {VISUAL}/>
      <geom name="centrifuge_lid_hinge" type="cylinder" size="0.004 {r}" euler="0 1.5708 0" rgba="0.3 0.3 0.33 1" {VISUAL}/>
      <geom name="centrifuge_lid_handle" type="box" pos="0 {-HANDLE_RADIUS} 0" size="{HANDLE_HALF} {HANDLE_HALF} 0.003" rgba="0.2 0.22 0.26 1" {VISUAL}/>
    </body>"""

    def bind(self, model, data, robot) -> None:
        super().bind(model, data, robot)
        self.body = body_id(model, "centrifuge_lid")
        self.geoms = geom_ids(model, "centrifuge_lid")
        self._geom_rotations = []
        for geom in self.geoms:
            rotation = np.zeros(9)
            mujoco.mju_quat2Mat(rotation, model.geom_quat[geom])
            self._geom_rotations.append(rotation.reshape(3, 3))

    def reset_objects(self, rng) -> None:
        self.angle, self.engaged = OPEN_ANGLE, False
        self._show()

    # --- geometry ---------------------------------------------------------------------------------------------
    def handle(self, angle: float | None = None) -> np.ndarray:
        """The handle's centre with the lid at ``angle`` (default: where it is)."""
        angle = self.angle if angle is None else angle
        return self.hinge + HANDLE_RADIUS * np.array([0.0, -math.cos(angle), math.sin(angle)])

    @property
    def closed(self) -> bool:
        return self.angle == 0.0 and not self.engaged

    def _show(self) -> None:
        """Turns the lid's body (and, for this step's frames, its geoms) to the lid's angle."""
        quat = np.array([math.cos(-self.angle / 2), math.sin(-self.angle / 2), 0.0, 0.0])
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, quat)
        self.model.body_quat[self.body] = quat
        self.data.xquat[self.body], self.data.xmat[self.body] = quat, rotation
        rotation = rotation.reshape(3, 3)
        for geom, local in zip(self.geoms, self._geom_rotations):
            self.data.geom_xpos[geom] = self.hinge + rotation @ self.model.geom_pos[geom]
            self.data.geom_xmat[geom] = (rotation @ local).ravel()

    # --- dynamics ---------------------------------------------------------------------------------------------
    def before_physics(self) -> None:
        robot, closing = self.robot, self.robot.tool_command > HANDLE_CLOSURE
        if not self.engaged and closing and robot.previous_tool_state < HANDLE_CLOSURE:
            if np.linalg.norm(robot.tcp_pos - self.handle()) <= self.difficulty.handle_tolerance:
                self.engaged = True
                robot.set_tool_limit(HANDLE_CLOSURE)
        elif self.engaged and not closing:
            self._let_go()

    def after_physics(self) -> None:
        if not self.engaged:
            return
        offset = self.robot.tcp_pos - self.hinge
        off_circle = math.hypot(offset[0], math.hypot(offset[1], offset[2]) - HANDLE_RADIUS)
        if off_circle > self.difficulty.handle_slip:
            self._let_go()
            return
        self.angle = min(max(math.atan2(offset[2], -offset[1]), 0.0), OPEN_ANGLE)
        self._show()

    def _let_go(self) -> None:
        self.engaged = False
        self.robot.set_tool_limit(None)
        if self.angle >= math.pi / 2:
            self.angle = OPEN_ANGLE  # behind the vertical: it falls back open
        elif self.angle > self.difficulty.closed_angle:
            self.angle = 0.0
            self.flag("lid_slam")
        else:
            self.angle = 0.0  # set down
        self._show()

    # --- ground truth -----------------------------------------------------------------------------------------
    def stage_done(self, index: int) -> bool:
        if index == 0:  # Grip handle
            return self.engaged or self.closed
        return self.closed  # Close lid

    def object_state(self) -> np.ndarray:
        """Lid angle, whether its handle is gripped."""
        return np.array([self.angle, float(self.engaged)], dtype=np.float32)

    def expert_plan(self) -> Plan:
        tcp, tolerance = self.robot.tcp_pos, self.difficulty.handle_tolerance
        if self.engaged:
            if self.angle <= self.difficulty.closed_angle / 2:
                return Plan(tcp, -1.0)  # resting on the housing: let go
            target = self.handle(max(self.angle - ARC_STEP, 0.0))
            return Plan(target, 1.0, speed=1.0 if self.angle > SLOW_ANGLE else 0.6)
        handle = self.handle()
        if self.closed:
            return Plan(np.array([*tcp[:2], DONE_Z]), -1.0)
        off_axis = math.dist(tcp[:2], handle[:2])
        if off_axis > 0.012:
            if tcp[2] < handle[2] + 0.02:
                return Plan(np.array([*tcp[:2], handle[2] + 0.04]), -1.0)  # rise before moving sideways
            return Plan(np.array([*handle[:2], handle[2] + 0.04]), -1.0)
        if tcp[2] > handle[2] + 0.002 or off_axis > 0.6 * tolerance or self.robot.tool_state > 0.5:
            return Plan(handle, -1.0, speed=0.6)
        return Plan(handle, 1.0)


class SampleRun(ProtocolTask):
    """Reach > **Grasp** > Lift > Relocate > Approach > **Pick** > Align > Insert > Grip handle > **Close lid**.

    Petri dish de-lidding, centrifuge tube loading and closing the centrifuge's lid with one parallel gripper on one
    bench. Failure modes: the four of de-lidding (``premature_release``, ``base_collision``, ``insufficient_lift``,
    ``missed_grasp``), the three of tube loading (``missed_tube``, ``early_drop``, ``rim_collision``) and
    ``lid_slam``. Success: the dish's lid on the mat, the tube inserted (strictly, as in tube loading), the lid
    closed without a slam.

    Examples:
        >>> import kf_lab
        >>> env = kf_lab.LabEnv("sample_run", obs_mode="state")
        >>> obs, info = env.reset(seed=0)
        >>> info["stage_name"], len(SampleRun.stages), obs["object_state"].shape
        ('Reach', 10, (24,))
    """

    name = "sample_run"
    tool = "gripper"
    stages = ("Reach", "Grasp", "Lift", "Relocate", "Approach", "Pick", "Align", "Insert", "Grip handle", "Close lid")
    core_stages = ("Grasp", "Pick", "Close lid")
    failure_modes = PetriDishDelidding.failure_modes + CentrifugeTubeLoading.failure_modes + LidClosing.failure_modes
    max_episode_steps = 500
    instruction = (
        "Put the petri dish's lid on the mat, load the tube from the rack into the centrifuge, then close its lid."
    )
    difficulty_class = SampleRunDifficulty

    def make_parts(self) -> tuple:
        d = self.difficulty
        self.delid = PetriDishDelidding(d.of_part("delid"), dish_centre=DISH_CENTRE, weld="lid_grasp")
        self.load = CentrifugeTubeLoading(
            d.of_part("load"),
            rack_centre=RACK_CENTRE,
            centrifuge_centre=CENTRIFUGE_CENTRE,
            weld="tube_grasp",
            fixed_lid=False,
        )
        self.lid = LidClosing(d, CENTRIFUGE_CENTRE)
        return self.delid, self.load, self.lid

    def _tube_loaded(self) -> bool:
        return bool(not self.load.grasp.active and self.load._bottom_in_slot_mouth(self.load._tube_bottom()))

    def is_success(self) -> bool:
        return bool(
            self.stage >= len(self.stages)
            and self.delid.is_success()
            and self.load.is_success()
            and self.lid.closed
            and not self.failures["lid_slam"]
        )

    def next_part(self):
        if self.load.grasp.active:  # carrying the tube: load it before anything else
            return self.load
        if self.delid.grasp.active or not self.delid._lid_on_mat():
            return self.delid
        if not self._tube_loaded():
            return self.load
        return self.lid
