"""Task 2, centrifuge tube loading: pick a tube from a rack, align it over a centrifuge slot and insert it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..scene import FIXTURE, GRIPPER_MAX_HALF_OPENING, VISUAL, WORLD, ring
from ..sim import Attachment, body_id, geom_ids, in_contact, set_free_body_pose, tilt
from .base import Difficulty, LabTask, Plan

RACK_CENTRE = np.array([-0.075, 0.045, 0.0])  # nominal rack position; the tube's hole is at the rack's centre
CENTRIFUGE_CENTRE = np.array([0.06, 0.06, 0.0])  # the centrifuge is fixed: only the rack and tube are randomised
SLOT_OFFSET = np.array([0.0, -0.018, 0.0])  # the open slot is on the rotor's front side, facing the camera
TUBE_RADIUS, TUBE_HALF_LENGTH = 0.007, 0.04
TUBE_CLOSURE = 1.0 - TUBE_RADIUS / GRIPPER_MAX_HALF_OPENING  # gripper closure at which the fingers touch the tube
RACK_FLOOR_Z, RACK_TOP_Z = 0.006, 0.045  # top of the rack's base plate (the tube stands on it) and of its top plate
RACK_HOLE_CLEARANCE = 0.004  # radial play of the tube in the rack's hole
TUBE_REST_Z = RACK_FLOOR_Z + TUBE_HALF_LENGTH  # tube centre height while it stands in the rack
HOUSING_RADIUS, DECK_Z, RIM_TOP_Z = 0.055, 0.05, 0.058  # the slot opens in the deck; a rim rises around the deck
SLOT_FLOOR_Z = 0.008
GRASP_BAND = (0.0, TUBE_HALF_LENGTH - 0.01)  # TCP height above the tube centre (along its axis) that grasps it
GRASP_HEIGHT = 0.018  # where in that band the expert grasps
CARRY_Z = RIM_TOP_Z + 0.02  # tube-bottom height at which the expert carries the tube over the rack and the rim
FALLEN_TILT = 0.35  # a tube leaning more than this cannot be picked by the top-down gripper
SLIP_TILT = 0.15  # a carried tube twisted this far in the fingers by the slot's walls slips out
ENTRY_CHAMFER = 0.001  # how much further than the slot's clearance off its axis a tube may enter, guided by the edge


def _square_hole(
    name: str, centre, half_width: float, thickness: float, z_low: float, z_high: float, rgba: str, classes: str
) -> str:
    """Four boxes around a square hole (a rack hole or a slot), in a pinwheel so that they do not overlap."""
    x0, y0 = centre[0], centre[1]
    half_height = (z_high - z_low) / 2
    geoms = []
    for i in range(4):
        angle = i * np.pi / 2
        # Box i spans [w, w + t] outwards and [-w, w + t] sideways, rotated by a quarter turn per box.
        along, across = half_width + thickness / 2, thickness / 2
        x = x0 + along * np.cos(angle) - across * np.sin(angle)
        y = y0 + along * np.sin(angle) + across * np.cos(angle)
        geoms.append(
            f'<geom name="{name}_{i}" type="box" pos="{x:.5f} {y:.5f} {z_low + half_height:.5f}" '
            f'size="{thickness / 2:.5f} {half_width + thickness / 2:.5f} {half_height:.5f}" euler="0 0 {angle:.5f}" '
            f'rgba="{rgba}" {classes}/>'
        )
    return "\n".join(geoms)


@dataclass(frozen=True)
class CentrifugeTubeDifficulty(Difficulty):
    """Difficulty knobs of centrifuge tube loading (defaults: the paper's setting).

    Args:
        object_range: side of the square in which the rack (and the tube in it) is drawn (3 cm); the centrifuge
            does not move.
        grasp_tolerance: largest horizontal distance of the TCP from the tube's axis at which closing the gripper
            grasps the tube (the TCP must also be on the tube's upper half, ``GRASP_BAND``, and the tube must not
            lean more than ``FALLEN_TILT``).
        align_tolerance: largest horizontal distance of the carried tube's bottom from the slot axis that counts as
            aligned above the slot.
        slot_clearance: radial play between the tube and the slot's walls; a tube misaligned by more than this
            lands on the slot's top when lowered.
        min_insert_depth: how far below the slot's top the released tube's bottom must rest to count as inserted.
        max_base_push: how far the rack may be pushed before the episode cannot succeed.
    """

    object_range: float = 0.03
    grasp_tolerance: float = 0.006
    align_tolerance: float = 0.004
    slot_clearance: float = 0.0025
    min_insert_depth: float = 0.03
    max_base_push: float = 0.01


class CentrifugeTubeLoading(LabTask):
    """Approach > Pick > Align > Insert with a parallel gripper.

    Failure modes: ``missed_tube`` (the gripper closes near the tube without holding it), ``early_drop`` (the
    lifted tube is let go of anywhere but inside the slot), ``rim_collision`` (the carried tube, or the fingers
    carrying it, hit the centrifuge's rim or land on the slot's top; the impact knocks the tube out of the grasp).

    The rack (with the tube) is randomised in ``object_range``; the centrifuge is fixed. A tube that is jammed
    against the slot's walls while held (pulled sideways inside the slot) slips out of the fingers into the slot.

    Args:
        difficulty: a ``CentrifugeTubeDifficulty``.
        rack_centre: nominal position of the rack on the bench (the tube stands in its middle hole).
        centrifuge_centre: position of the centrifuge (the slot is ``SLOT_OFFSET`` from it).
        weld: name of the grasp weld (unique in a scene that holds several graspable objects).
        fixed_lid: draw the centrifuge's open lid as a fixed part of the housing; a protocol that closes the lid
            brings a lid of its own.

    Examples:
        >>> task = CentrifugeTubeLoading(centrifuge_centre=(0.1, 0.08, 0.0), weld="tube_grasp", fixed_lid=False)
        >>> task.centrifuge_centre.tolist(), '<geom name="lid"' in task.objects_xml()
        ([0.1, 0.08, 0.0], False)
    """

    name = "centrifuge_tube_loading"
    tool = "gripper"
    stages = ("Approach", "Pick", "Align", "Insert")
    core_stages = ("Pick",)
    failure_modes = ("missed_tube", "early_drop", "rim_collision")
    max_episode_steps = 160
    instruction = "Pick the tube from the rack and load it into the centrifuge slot."
    difficulty_class = CentrifugeTubeDifficulty

    def __init__(
        self,
        difficulty: CentrifugeTubeDifficulty | None = None,
        *,
        rack_centre=RACK_CENTRE,
        centrifuge_centre=CENTRIFUGE_CENTRE,
        weld: str = "grasp",
        fixed_lid: bool = True,
    ):
        super().__init__(difficulty)
        self.rack_centre = np.asarray(rack_centre, dtype=np.float64)
        self.centrifuge_centre = np.asarray(centrifuge_centre, dtype=np.float64)
        self.weld, self.fixed_lid = weld, fixed_lid

    def objects_xml(self) -> str:
        slot_half_width = TUBE_RADIUS + self.difficulty.slot_clearance
        hole_half_width = TUBE_RADIUS + RACK_HOLE_CLEARANCE
        rack_plate = "0.25 0.45 0.8 1"
        # Rack: the base plate and the frame of the tube's hole collide; the top plate, posts, the other holes and
        # a second (decorative) tube are visual only.
        rack_hole = _square_hole(
            "rack_hole",
            (0, 0),
            hole_half_width,
            0.008,
            RACK_TOP_Z - 0.01,
            RACK_TOP_Z,
            "0 0 0 0",
            f'{FIXTURE} mass="0.005"',
        )
        holes = "\n".join(
            f'<geom name="rack_hole_mark_{i}" type="cylinder" pos="0 {y} {RACK_TOP_Z + 0.0003}" size="0.0085 0.0003"'
            f' rgba="0.08 0.1 0.15 1" {VISUAL} mass="0"/>'
            for i, y in enumerate((-0.028, 0.0, 0.028))
        )
        # Centrifuge: a fixed body. The visible housing is one cylinder; the deck around the slot is a pinwheel of
        # boxes (the slot's walls) plus a box behind it, so the tube can enter the housing through the slot only.
        sx, sy = SLOT_OFFSET[0], SLOT_OFFSET[1]
        deck_walls = _square_hole("slot_wall", (sx, sy), slot_half_width, 0.018, 0.0, DECK_Z, "0 0 0 0", FIXTURE)
        deck_back_y0 = sy + slot_half_width + 0.018
        deck_back_half = (HOUSING_RADIUS - 0.005 - deck_back_y0) / 2
        rim = ring(
            "rim", (0, 0, DECK_Z), HOUSING_RADIUS - 0.005, 0.005, RIM_TOP_Z - DECK_Z, "0.35 0.37 0.42 1", FIXTURE, 12
        )
        slot_marks = "\n".join(
            f'<geom name="rotor_slot_{i}" type="cylinder" pos="{-sy * np.sin(a):.5f} {sy * np.cos(a):.5f} '
            f'{DECK_Z + 0.0012}" size="{slot_half_width:.5f} 0.0003" rgba="0.1 0.1 0.12 1" {VISUAL}/>'
            for i, a in enumerate(np.arange(6) * np.pi / 3)
        )
        cx, cy, _ = self.centrifuge_centre
        rx, ry, _ = self.rack_centre
        lid = (
            f'<geom name="lid" type="box" pos="0 {HOUSING_RADIUS + 0.012} {DECK_Z + 0.045}" size="{HOUSING_RADIUS} 0.003 0.045" euler="-0.25 0 0" rgba="0.55 0.75 0.85 0.9" {VISUAL}/>'
            if self.fixed_lid
            else ""
        )
        post_half = (RACK_TOP_Z - 0.01 - RACK_FLOOR_Z) / 2  # end posts between the base and the top plate
        spare_z = TUBE_REST_Z + TUBE_HALF_LENGTH - 0.004
        return f"""
    <body name="rack" pos="{rx} {ry} 0">
      <freejoint name="rack"/>
      <geom name="rack_base" type="box" pos="0 0 {RACK_FLOOR_Z / 2}" size="0.02 0.045 {RACK_FLOOR_Z / 2}" rgba="{rack_plate}" {FIXTURE} mass="0.25"/>
      <geom name="rack_top" type="box" pos="0 0 {RACK_TOP_Z - 0.005}" size="0.02 0.045 0.005" rgba="{rack_plate}" {VISUAL} mass="0"/>
      <geom name="rack_post_front" type="box" pos="0 -0.042 {RACK_FLOOR_Z + post_half}" size="0.02 0.003 {post_half}" rgba="{rack_plate}" {VISUAL} mass="0"/>
      <geom name="rack_post_back" type="box" pos="0 0.042 {RACK_FLOOR_Z + post_half}" size="0.02 0.003 {post_half}" rgba="{rack_plate}" {VISUAL} mass="0"/>
{holes}
      <geom name="rack_spare_tube" type="cylinder" pos="0 0.028 {TUBE_REST_Z}" size="{TUBE_RADIUS} {TUBE_HALF_LENGTH}" rgba="0.85 0.88 0.92 1" {VISUAL} mass="0"/>
      <geom name="rack_spare_cap" type="cylinder" pos="0 0.028 {spare_z}" size="0.0078 0.0045" rgba="0.2 0.65 0.3 1" {VISUAL} mass="0"/>
{rack_hole}
    </body>
    <body name="tube" pos="{rx} {ry} {TUBE_REST_Z}">
      <freejoint name="tube"/>
      <geom name="tube" type="cylinder" size="{TUBE_RADIUS} {TUBE_HALF_LENGTH}" rgba="0.98 0.72 0.15 1" {WORLD} mass="0.01"/>
      <geom name="cap" type="cylinder" pos="0 0 {TUBE_HALF_LENGTH - 0.004}" size="0.0078 0.0045" rgba="0.85 0.1 0.15 1" {VISUAL} mass="0"/>
    </body>
    <body name="centrifuge" pos="{cx} {cy} 0">
      <geom name="housing" type="cylinder" pos="0 0 {DECK_Z / 2}" size="{HOUSING_RADIUS} {DECK_Z / 2}" rgba="0.9 0.91 0.93 1" {VISUAL}/>
      <geom name="rotor" type="cylinder" pos="0 0 {DECK_Z + 0.0005}" size="{HOUSING_RADIUS - 0.008} 0.0006" rgba="0.6 0.63 0.68 1" {VISUAL}/>
      <geom name="spindle" type="cylinder" pos="0 0 {DECK_Z + 0.004}" size="0.006 0.004" rgba="0.3 0.3 0.33 1" {VISUAL}/>
{slot_marks}
      <geom name="panel" type="box" pos="0 {-HOUSING_RADIUS - 0.001} {DECK_Z * 0.45}" size="0.025 0.003 0.012" rgba="0.2 0.22 0.26 1" {VISUAL}/>
      <geom name="display" type="box" pos="-0.01 {-HOUSING_RADIUS - 0.0042} {DECK_Z * 0.45}" size="0.009 0.0004 0.006" rgba="0.2 0.85 0.4 1" {VISUAL}/>
      {lid}
{rim}
{deck_walls}
      <geom name="slot_deck_back" type="box" pos="0 {deck_back_y0 + deck_back_half:.5f} {DECK_Z / 2}" size="0.04 {deck_back_half:.5f} {DECK_Z / 2}" rgba="0 0 0 0" {FIXTURE}/>
      <geom name="slot_floor" type="box" pos="{sx} {sy} {SLOT_FLOOR_Z / 2}" size="{slot_half_width} {slot_half_width} {SLOT_FLOOR_Z / 2}" rgba="0 0 0 0" {FIXTURE}/>
    </body>"""

    def equalities_xml(self) -> str:
        return f'    <weld name="{self.weld}" body1="ee" body2="tube" active="false" solref="0.01 1"/>'

    def bind(self, model, data, robot) -> None:
        super().bind(model, data, robot)
        self.tube, self.rack = body_id(model, "tube"), body_id(model, "rack")
        self.grasp = Attachment(model, data, self.weld)
        self.tool_geoms = np.concatenate(
            [geom_ids(model, "finger_left"), geom_ids(model, "finger_right"), geom_ids(model, "palm")]
        )
        self.tube_geoms = geom_ids(model, "tube")
        self.rim_geoms = geom_ids(model, "rim")
        self.deck_geoms = np.concatenate([geom_ids(model, "slot_wall"), geom_ids(model, "slot_deck")])
        self.centrifuge_geoms = np.concatenate([self.rim_geoms, self.deck_geoms, geom_ids(model, "slot_floor")])
        # Per-geom masks for the deck-contact test, which also reads each contact's normal.
        self._is_tube = np.zeros(model.ngeom, dtype=bool)
        self._is_tube[self.tube_geoms] = True
        self._is_deck = np.zeros(model.ngeom, dtype=bool)
        self._is_deck[self.deck_geoms] = True
        self.slot_half_width = TUBE_RADIUS + self.difficulty.slot_clearance

    def reset_objects(self, rng) -> None:
        rack = self.rack_centre + self.random_offset(rng, self.difficulty.object_range)
        self.grasp.detach()
        self.robot.set_tool_limit(None)
        set_free_body_pose(self.model, self.data, self.rack, rack)
        set_free_body_pose(self.model, self.data, self.tube, rack + [0, 0, TUBE_REST_Z])
        self.rack_start = rack.copy()
        self.slot = self.centrifuge_centre + SLOT_OFFSET + [0.0, 0.0, DECK_Z]
        self.lifted = False
        self.grasp_tilt = 0.0
        self.previous_bottom = rack + [0, 0, RACK_FLOOR_Z]

    # --- geometry ---------------------------------------------------------------------------------------------
    def _tube_axis(self) -> np.ndarray:
        return self.data.xmat[self.tube].reshape(3, 3)[:, 2]

    def _tube_bottom(self) -> np.ndarray:
        return self.data.xpos[self.tube] - TUBE_HALF_LENGTH * self._tube_axis()

    def _off_slot(self, point: np.ndarray) -> float:
        return float(np.linalg.norm(point[:2] - self.slot[:2]))

    def _tube_in_grasp_zone(self, tolerance: float) -> bool:
        offset = self.robot.tcp_pos - self.data.xpos[self.tube]
        axis = self._tube_axis()
        along = float(offset @ axis)
        radial = float(np.linalg.norm(offset - along * axis))
        return bool(
            radial <= tolerance and GRASP_BAND[0] <= along <= GRASP_BAND[1] and tilt(self.data, self.tube) < FALLEN_TILT
        )

    def _bottom_in_slot_mouth(self, bottom: np.ndarray) -> bool:
        """Whether the tube's bottom is below the slot's top, inside the slot (a release there drops it in)."""
        return bool(bottom[2] < DECK_Z and self._off_slot(bottom) <= self.slot_half_width)

    # --- dynamics ---------------------------------------------------------------------------------------------
    def before_physics(self) -> None:
        robot, closing = self.robot, self.robot.tool_command > TUBE_CLOSURE
        if not self.grasp.active and closing and robot.previous_tool_state < TUBE_CLOSURE:
            # The fingers close from wider than the tube: a grasp if the tube is between them.
            if self._tube_in_grasp_zone(self.difficulty.grasp_tolerance):
                self.grasp.attach()
                robot.set_tool_limit(TUBE_CLOSURE)
                self.grasp_tilt = tilt(self.data, self.tube)
            elif np.linalg.norm(self.data.xpos[self.tube] - robot.tcp_pos) < 0.05:
                self.flag("missed_tube")
        elif self.grasp.active and not closing:
            self._release()
            if self.lifted and not self._bottom_in_slot_mouth(self._tube_bottom()):
                self.flag("early_drop")

    def _release(self) -> None:
        self.grasp.detach()
        self.robot.set_tool_limit(None)

    def after_physics(self) -> None:
        rack = self.data.xpos[self.rack]
        self.lifted |= self.data.xpos[self.tube][2] - (rack[2] + TUBE_REST_Z) > 0.005
        if self.grasp.active and self._carrying_into_centrifuge():
            self.flag("rim_collision")
            self._release()  # the impact knocks the tube out of the fingers
        elif (
            self.grasp.active
            and tilt(self.data, self.tube) > self.grasp_tilt + SLIP_TILT
            and self._bottom_in_slot_mouth(self._tube_bottom())
        ):
            # Jammed in the slot (pulled sideways while inside): the weld would twist the tube ever further, a real
            # tube slips out of the fingers. (In the rack the twist only lasts until the tube is lifted clear.)
            self._release()
        self.previous_bottom = self._tube_bottom()

    def _carrying_into_centrifuge(self) -> bool:
        """Whether the carried tube hits the rim or lands on the slot's top, or the fingers hit the centrifuge."""
        model, data = self.model, self.data
        if in_contact(model, data, self.tool_geoms, self.centrifuge_geoms) or in_contact(
            model, data, self.tube_geoms, self.rim_geoms
        ):
            return True
        if data.ncon == 0:
            return False
        g1, g2 = data.contact.geom1[: data.ncon], data.contact.geom2[: data.ncon]
        deck = (self._is_tube[g1] & self._is_deck[g2]) | (self._is_deck[g1] & self._is_tube[g2])
        if not deck.any():
            return False
        # Resting on the slot's top: a vertical contact normal while the bottom is at the top (the soft contact
        # lets it sink a few millimetres). A sideways normal is the tube brushing the slot's edge or walls.
        bottom = self._tube_bottom()
        if bottom[2] > DECK_Z - 0.005 and np.any(np.abs(data.contact.frame[: data.ncon, 2][deck]) > 0.5):
            return True
        # Entering the slot off its axis: in one fast step the soft contacts would let the slot's edge push the
        # tube aside (twisting it in the fingers) instead of stopping it, so judge the entry by where the fingers
        # took the bottom through the slot's top.
        previous = self.previous_bottom
        if not previous[2] >= DECK_Z > bottom[2]:
            return False
        held = self._held_bottom()
        drop = previous[2] - held[2]
        crossing = previous + min((previous[2] - DECK_Z) / drop if drop > 0 else 1.0, 1.0) * (held - previous)
        return self._off_slot(crossing) > self.difficulty.slot_clearance + ENTRY_CHAMFER

    def _held_bottom(self) -> np.ndarray:
        """Where the fingers hold the tube's bottom: its position if the (compliant) grasp weld did not yield."""
        data, ee = self.data, self.robot.ee
        relative_pos, (w, x, y, z) = self.model.eq_data[self.grasp.eq, 3:6], self.model.eq_data[self.grasp.eq, 6:10]
        ee_rotation = data.xmat[ee].reshape(3, 3)
        held_axis = ee_rotation @ [2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)]
        return data.xpos[ee] + ee_rotation @ relative_pos - TUBE_HALF_LENGTH * held_axis

    def rack_push(self) -> float:
        return float(np.linalg.norm(self.data.xpos[self.rack][:2] - self.rack_start[:2]))

    # --- ground truth -----------------------------------------------------------------------------------------
    def _tube_in_slot(self) -> bool:
        bottom = self._tube_bottom()
        return bool(
            not self.grasp.active
            and bottom[2] < DECK_Z - self.difficulty.min_insert_depth
            and self._off_slot(bottom) <= self.slot_half_width
            and tilt(self.data, self.tube) < 0.2
        )

    def stage_done(self, index: int) -> bool:
        if index == 0:  # Approach: open gripper around the tube, in the grasp zone
            return bool(
                not self.grasp.active
                and self.robot.tool_state < 0.3
                and self._tube_in_grasp_zone(1.5 * self.difficulty.grasp_tolerance)
            )
        bottom = self._tube_bottom()
        if index == 1:  # Pick: held and lifted clear of the rack
            return bool(self.grasp.active and bottom[2] > self.data.xpos[self.rack][2] + RACK_TOP_Z + 0.005)
        if index == 2:  # Align: held above the slot
            return bool(
                self.grasp.active and bottom[2] > DECK_Z and self._off_slot(bottom) <= self.difficulty.align_tolerance
            )
        return self._tube_in_slot()  # Insert

    def is_success(self) -> bool:
        # Strict: a tube that was knocked loose on the rim and happened to fall into the slot does not count.
        return (
            self.stage >= len(self.stages)
            and self._tube_in_slot()
            and not self.failures["rim_collision"]
            and self.rack_push() <= self.difficulty.max_base_push
        )

    def object_state(self) -> np.ndarray:
        return np.concatenate(
            [
                self.data.xpos[self.tube],
                self._tube_axis(),
                self.slot,
                self.data.xpos[self.rack],
                [float(self.grasp.active)],
            ]
        ).astype(np.float32)

    def expert_plan(self) -> Plan:
        tcp, tube = self.robot.tcp_pos, self.data.xpos[self.tube].copy()
        if not self.grasp.active:
            if self._bottom_in_slot_mouth(self._tube_bottom()) or tilt(self.data, self.tube) >= FALLEN_TILT:
                # Inserted (or leaning in the slot, which a top-down gripper cannot straighten), or fallen over:
                # stay clear with the gripper open.
                return Plan(np.array([*tcp[:2], CARRY_Z + 0.06]), -1.0)
            grasp_point = tube + GRASP_HEIGHT * self._tube_axis()
            hover_z = tube[2] + TUBE_HALF_LENGTH + 0.02  # fingertips above the tube's top
            off_axis = np.linalg.norm(tcp[:2] - grasp_point[:2])
            if off_axis > 0.01:
                if tcp[2] < hover_z - 0.01:
                    return Plan(np.array([*tcp[:2], hover_z]), -1.0)  # rise before moving sideways
                return Plan(np.array([*grasp_point[:2], hover_z]), -1.0)
            # Close only from an open gripper: closing is detected when the closure crosses the tube's width.
            if (
                abs(tcp[2] - grasp_point[2]) > 0.003
                or off_axis > 0.6 * self.difficulty.grasp_tolerance
                or self.robot.tool_state > 0.5
            ):
                return Plan(grasp_point, -1.0, speed=0.6)
            return Plan(grasp_point, 1.0)

        # Carrying: targets are for the tube's bottom, shifted by its (fixed) offset from the TCP.
        bottom = self._tube_bottom()
        to_tcp = tcp - bottom
        off_slot = self._off_slot(bottom)
        if self._bottom_in_slot_mouth(bottom):
            if bottom[2] <= SLOT_FLOOR_Z + 0.004 or tcp[2] <= DECK_Z + 0.006:
                return Plan(tcp, -1.0)  # at the slot's floor (or the fingers near the deck): let go
            return Plan(np.array([*self.slot[:2], SLOT_FLOOR_Z + 0.002]) + to_tcp, 1.0, speed=0.5)
        # Wider threshold to keep descending over the slot (0.012) than to start descending from the carry height.
        if off_slot > 0.012 or (off_slot > 0.003 and bottom[2] > CARRY_Z - 0.005):
            if bottom[2] < CARRY_Z - 0.005:
                # Rise straight up first, centred on the rack's hole while the tube is still in it.
                hole = self.data.xpos[self.rack]
                in_rack = bottom[2] < hole[2] + RACK_TOP_Z + 0.005 and np.linalg.norm(bottom[:2] - hole[:2]) < 0.015
                xy = hole[:2] if in_rack else bottom[:2]
                return Plan(np.array([*xy, min(CARRY_Z, bottom[2] + 0.008)]) + to_tcp, 1.0)
            return Plan(np.array([*self.slot[:2], CARRY_Z]) + to_tcp, 1.0)
        if bottom[2] > DECK_Z + 0.012:
            return Plan(np.array([*self.slot[:2], DECK_Z + 0.008]) + to_tcp, 1.0, speed=0.6)
        # Through the slot's mouth in small steps, each also correcting the alignment in full (the step stays
        # under the speed limit), and holding the height while the tube is off the slot axis.
        step = 0.003 if off_slot < 0.003 else 0.0
        return Plan(np.array([*self.slot[:2], bottom[2] - step]) + to_tcp, 1.0, speed=0.4)
