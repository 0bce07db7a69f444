"""Task 4, pipette tip attachment: press the bare pipette into a tip box to seat a new tip, lift it out attached.

Seating rule (geometry only, deterministic; ``depth`` is how far the nozzle end is below the top of a tip resting in
the rack, ``lateral`` its horizontal distance from the target tip's opening):

1. Entry. When the nozzle end first goes below the tip's top while within ``CONTACT_RADIUS`` of the opening, the
   press starts: *engaged* if ``lateral <= align_tolerance``, otherwise *blocked* and ``misalignment`` is flagged
   (the nozzle sits on the rim). A blocked press seats nothing until the nozzle is raised ``RETRACT_CLEARANCE``
   above the tip's top, after which a new, re-aligned entry is judged afresh.
2. Firm seat. An engaged press that reaches ``depth >= seat_depth`` welds the tip to the nozzle (``sim.Attachment``).
3. Partial seat. An engaged press that starts rising (the commanded TCP more than ``RISE_MARGIN`` above its deepest
   point, judged before the physics step so the nozzle is still in the tip) after reaching at least
   ``min_grip_depth`` but not ``seat_depth`` welds the tip loosely: it comes up with the nozzle, and once it
   is ``slip_height`` above its rest it slips off (the weld is switched off, the tip falls back) and ``tip_slip`` is
   flagged. The tip can then be pressed again.
4. Crushing. ``depth > max_depth`` over the target hole flags ``insertion_error`` (the tip and rack are crushed):
   the tip is let go of if it was seated, and nothing can be seated for the rest of the episode.

The plunger (the tool command) has no effect in this task; the expert keeps the tool action at 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..scene import FIXTURE, VISUAL, WORLD
from ..sim import Attachment, body_id, set_free_body_pose, tilt
from .base import Difficulty, LabTask, Plan

BOX_CENTRE = np.array([0.03, 0.05, 0.0])  # nominal centre of the tip box's footprint on the bench
BOX_HALF = (0.018, 0.024)  # half extents (x, y) of the box
BOX_TOP = 0.045  # height of the rack plate the tips hang in
TIP_PITCH = 0.009  # hole spacing of a standard tip rack
TIP_COLUMNS, TIP_ROWS = 3, 4
TARGET_HOLE = (1, 0)  # (column, row) of the target tip: middle column, row nearest the front camera
TIP_LENGTH = 0.05
TIP_PROTRUSION = 0.012  # how far a racked tip's top stands above the rack plate
TIP_TOP_RADIUS = 0.003
COLLAR_HALF_HEIGHT = 0.001
REST_TOP = BOX_TOP + TIP_PROTRUSION  # height of a racked tip's opening (the tip body's origin)

CONTACT_RADIUS = 0.006  # nozzle (2.5 mm) meets the tip's rim (3 mm) within about this lateral distance
RETRACT_CLEARANCE = 0.002  # a blocked press is cleared once the nozzle is this far above the tip's top
RISE_MARGIN = 0.002  # an engaged press counts as rising once this far above its deepest point

# Expert plan heights above the racked tip's top, and depths below it.
APPROACH_HEIGHT = 0.015
HOVER_HEIGHT = 0.003
TOUCH_DEPTH = 0.0015
LIFT_MARGIN = 0.01


def _hole_offsets() -> list[np.ndarray]:
    """Horizontal offsets of the rack holes from the box centre, column-major."""
    return [
        np.array([(c - (TIP_COLUMNS - 1) / 2) * TIP_PITCH, (r - (TIP_ROWS - 1) / 2) * TIP_PITCH, 0.0])
        for c in range(TIP_COLUMNS)
        for r in range(TIP_ROWS)
    ]


TARGET_OFFSET = _hole_offsets()[TARGET_HOLE[0] * TIP_ROWS + TARGET_HOLE[1]]


@dataclass(frozen=True)
class TipAttachmentDifficulty(Difficulty):
    """Difficulty knobs of pipette tip attachment (defaults: the paper's setting).

    Args:
        object_range: side of the square in which the tip box centre is drawn (2 cm).
        align_tolerance: largest lateral nozzle-to-opening error at which entering the tip engages it; a larger
            error (up to ``CONTACT_RADIUS``) is a misalignment.
        min_grip_depth: shallowest engaged press that still grips the tip (loosely).
        seat_depth: depth of an engaged press that seats the tip firmly.
        max_depth: depth beyond which the press crushes the tip and rack.
        slip_height: how far a loosely gripped tip rises above its rest before it slips off.
        lift_height: height of the seated tip's lower end above the rack plate that counts as lifted out.
    """

    object_range: float = 0.02
    align_tolerance: float = 0.0015
    min_grip_depth: float = 0.0015
    seat_depth: float = 0.004
    max_depth: float = 0.01
    slip_height: float = 0.015
    lift_height: float = 0.01

    def __post_init__(self):
        super().__post_init__()
        if not self.min_grip_depth < self.seat_depth < self.max_depth < TIP_PROTRUSION:
            raise ValueError(
                "TipAttachmentDifficulty needs min_grip_depth < seat_depth < max_depth < "
                f"{TIP_PROTRUSION} (the tip's protrusion above the rack)"
            )
        if self.align_tolerance >= CONTACT_RADIUS:
            raise ValueError(f"TipAttachmentDifficulty.align_tolerance must be below {CONTACT_RADIUS}")


class TipAttachment(LabTask):
    """Approach > Insert > Lift with a bare pipette (TCP: the nozzle end).

    Failure modes: ``misalignment`` (the nozzle meets the tip off-centre, see the module docstring),
    ``insertion_error`` (pressed past ``max_depth``; unrecoverable), ``tip_slip`` (a partially seated tip falls
    off while lifting).

    The box is a fixture (a static body moved at reset); only the target tip is a free body. Its one collision
    geom is the collar it hangs by on the rack plate, so it rests in its hole, and falls back into it after a
    slip, without a hold weld; the rest of the tip and the other tips are visual only (cheap contacts).

    Args:
        difficulty: a ``TipAttachmentDifficulty``.
        box_centre: nominal centre of the tip box's footprint on the bench.
        shaft_contacts: compile the target tip's shaft with collision geometry, for a protocol that carries the tip
            on into a tube (it switches the shaft's contacts on once the tip is out of the box).

    Examples:
        >>> task = TipAttachment(box_centre=(-0.15, 0.02, 0.0))
        >>> task.box_centre.tolist(), task.tool, task.core_stages
        ([-0.15, 0.02, 0.0], 'pipette', ('Insert',))
    """

    name = "tip_attachment"
    tool = "pipette"
    stages = ("Approach", "Insert", "Lift")
    core_stages = ("Insert",)
    failure_modes = ("misalignment", "insertion_error", "tip_slip")
    max_episode_steps = 60
    instruction = "Press the pipette into the tip box to attach a new tip and lift it out."
    difficulty_class = TipAttachmentDifficulty

    def __init__(
        self, difficulty: TipAttachmentDifficulty | None = None, *, box_centre=BOX_CENTRE, shaft_contacts: bool = False
    ):
        super().__init__(difficulty)
        self.box_centre = np.asarray(box_centre, dtype=np.float64)
        self.shaft_contacts = shaft_contacts

    def objects_xml(self) -> str:
        x, y, _ = self.box_centre
        hx, hy = BOX_HALF
        tip_rgba = "1 0.82 0.2 0.95"  # yellow 200 uL tips, to stand out against the dark rack plate
        racked = []
        for i, offset in enumerate(_hole_offsets()):
            if np.allclose(offset, TARGET_OFFSET):
                continue
            ox, oy, _ = offset
            racked.append(
                f'<geom name="rack_tip_{i}" type="cylinder" pos="{ox:.4f} {oy:.4f} {BOX_TOP + TIP_PROTRUSION / 2}" '
                f'size="{TIP_TOP_RADIUS} {TIP_PROTRUSION / 2}" rgba="{tip_rgba}" {VISUAL}/>\n'
                f'      <geom name="rack_collar_{i}" type="cylinder" pos="{ox:.4f} {oy:.4f} {BOX_TOP + COLLAR_HALF_HEIGHT}" '
                f'size="0.004 {COLLAR_HALF_HEIGHT}" rgba="{tip_rgba}" {VISUAL}/>'
            )
        racked_xml = "\n      ".join(racked)
        collar_z = -TIP_PROTRUSION + COLLAR_HALF_HEIGHT
        shaft = WORLD if self.shaft_contacts else VISUAL  # MuJoCo leaves geoms compiled without contacts out for good
        return f"""
    <body name="tip_box" pos="{x} {y} 0">
      <geom name="tip_box" type="box" pos="0 0 {BOX_TOP / 2}" size="{hx} {hy} {BOX_TOP / 2}" rgba="0.15 0.3 0.65 1" {FIXTURE}/>
      <geom name="rack_plate" type="box" pos="0 0 {BOX_TOP - 0.001}" size="{hx + 0.002} {hy + 0.002} 0.0012" rgba="0.18 0.2 0.26 1" {VISUAL}/>
      {racked_xml}
    </body>
    <body name="tip" pos="{x + TARGET_OFFSET[0]} {y + TARGET_OFFSET[1]} {REST_TOP}">
      <freejoint name="tip"/>
      <geom name="tip_collar" type="box" pos="0 0 {collar_z}" size="0.004 0.004 {COLLAR_HALF_HEIGHT}" rgba="0 0 0 0" {WORLD} mass="0.001"/>
      <geom name="tip_rim" type="cylinder" pos="0 0 {collar_z}" size="0.004 {COLLAR_HALF_HEIGHT}" rgba="{tip_rgba}" {VISUAL} mass="0.0002"/>
      <geom name="tip_upper" type="cylinder" pos="0 0 {-TIP_PROTRUSION / 2}" size="{TIP_TOP_RADIUS} {TIP_PROTRUSION / 2}" rgba="{tip_rgba}" {VISUAL} mass="0.0004"/>
      <geom name="tip_middle" type="cylinder" pos="0 0 -0.021" size="0.0022 0.009" rgba="{tip_rgba}" {shaft} mass="0.0003"/>
      <geom name="tip_lower" type="cylinder" pos="0 0 -0.04" size="0.0012 0.01" rgba="{tip_rgba}" {shaft} mass="0.0001"/>
    </body>"""

    def equalities_xml(self) -> str:
        return '    <weld name="seat" body1="ee" body2="tip" active="false" solref="0.01 1"/>'

    def bind(self, model, data, robot) -> None:
        super().bind(model, data, robot)
        self.box, self.tip = body_id(model, "tip_box"), body_id(model, "tip")
        self.seat = Attachment(model, data, "seat")

    def reset_objects(self, rng) -> None:
        centre = self.box_centre + self.random_offset(rng, self.difficulty.object_range)
        self.seat.detach()
        self.model.body_pos[self.box] = centre
        self.hole = centre + TARGET_OFFSET + [0.0, 0.0, REST_TOP]  # the racked tip's opening
        set_free_body_pose(self.model, self.data, self.tip, self.hole)
        self.press: str | None = None  # None, "engaged" or "blocked" (see the module docstring)
        self.deepest = 0.0  # deepest point of the current engaged press
        self.loose = False

    # --- geometry ---------------------------------------------------------------------------------------------
    def depth(self) -> float:
        """How far the nozzle end is below the opening of a racked tip (negative above it)."""
        return float(self.hole[2] - self.robot.tcp_pos[2])

    def lateral_error(self) -> float:
        """Horizontal distance from the nozzle end to the target tip's opening."""
        return float(np.linalg.norm(self.robot.tcp_pos[:2] - self.data.xpos[self.tip][:2]))

    def tip_in_rack(self) -> bool:
        """Whether the (unattached) tip hangs upright in its hole, so it can be pressed onto."""
        offset = self.data.xpos[self.tip] - self.hole
        return bool(
            not self.seat.active
            and np.linalg.norm(offset[:2]) < 0.002
            and abs(offset[2]) < 0.003
            and tilt(self.data, self.tip) < 0.2
        )

    def tip_bottom_z(self) -> float:
        """Height of the tip's lower end."""
        return float(self.data.xpos[self.tip][2] - TIP_LENGTH * np.cos(tilt(self.data, self.tip)))

    @property
    def seated(self) -> bool:
        return self.seat.active and not self.loose

    # --- dynamics ---------------------------------------------------------------------------------------------
    def before_physics(self) -> None:
        # Rule 3, judged on the command while the nozzle is still in the tip: a partial press turning upwards grips.
        if self.press == "engaged" and self.deepest >= self.difficulty.min_grip_depth:
            commanded_depth = self.hole[2] - self.robot.target_pos[2]
            if commanded_depth < self.deepest - RISE_MARGIN:
                self.seat.attach()
                self.loose, self.press = True, None

    def after_physics(self) -> None:
        difficulty, depth = self.difficulty, self.depth()
        over_hole = np.linalg.norm(self.robot.tcp_pos[:2] - self.hole[:2]) <= CONTACT_RADIUS
        if depth > difficulty.max_depth and over_hole:
            self.flag("insertion_error")
            self.seat.detach()
            self.loose, self.press = False, None
        if self.failures["insertion_error"]:
            return  # a crushed tip is never seated
        if self.seat.active:
            if self.loose and self.data.xpos[self.tip][2] - self.hole[2] >= difficulty.slip_height:
                self.seat.detach()
                self.loose = False
                self.flag("tip_slip")
            return
        self._update_press(depth, self.lateral_error())

    def _update_press(self, depth: float, lateral: float) -> None:
        """Entry, blocking and firm seating of an unattached tip (rules 1 and 2 of the module docstring)."""
        if self.press == "blocked":
            if depth < -RETRACT_CLEARANCE:
                self.press = None
            return
        if self.press is None:
            if not (depth > 0 and lateral <= CONTACT_RADIUS and self.tip_in_rack()):
                return
            if lateral > self.difficulty.align_tolerance:
                self.press = "blocked"
                self.flag("misalignment")
                return
            self.press, self.deepest = "engaged", depth
        self.deepest = max(self.deepest, depth)
        if depth >= self.difficulty.seat_depth:
            self.seat.attach()
            self.press = None
        elif depth <= 0 or lateral > CONTACT_RADIUS:
            self.press = None  # left the opening without gripping

    # --- ground truth -----------------------------------------------------------------------------------------
    def _lifted(self) -> bool:
        return self.seated and self.tip_bottom_z() - BOX_TOP >= self.difficulty.lift_height

    def stage_done(self, index: int) -> bool:
        if index == 0:  # Approach: centred just above the tip's opening (or already in it)
            height = -self.depth()
            close_above = (
                self.tip_in_rack() and self.lateral_error() <= self.difficulty.align_tolerance and 0 <= height <= 0.01
            )
            return bool(close_above or self.press == "engaged" or self.seated)
        if index == 1:  # Insert
            return self.seated
        return self._lifted()  # Lift

    def is_success(self) -> bool:
        return self.stage >= len(self.stages) and self._lifted() and not self.failures["insertion_error"]

    def object_state(self) -> np.ndarray:
        """Tip opening position (3), box centre (3), insertion depth, attached, loosely attached, press blocked."""
        return np.concatenate(
            [
                self.data.xpos[self.tip],
                self.model.body_pos[self.box],
                [self.depth(), float(self.seat.active), float(self.loose), float(self.press == "blocked")],
            ]
        ).astype(np.float32)

    def expert_plan(self) -> Plan:
        tcp, tip, hole = self.robot.tcp_pos, self.data.xpos[self.tip].copy(), self.hole
        if self.seat.active:
            # Straight up until the tip's lower end clears the rack plate (inside the rack, keep to the hole).
            rise = BOX_TOP + self.difficulty.lift_height + LIFT_MARGIN - self.tip_bottom_z()
            xy = hole[:2] if self.tip_bottom_z() < BOX_TOP else tcp[:2]
            return Plan(np.array([*xy, tcp[2] + rise]), 0.0, speed=0.8)
        if self.failures["insertion_error"] or not self.tip_in_rack():
            return Plan(np.array([*tcp[:2], hole[2] + APPROACH_HEIGHT + 0.03]), 0.0)  # nothing left to seat
        if self.press == "blocked":
            return Plan(np.array([*tip[:2], hole[2] + HOVER_HEIGHT + 0.001]), 0.0, speed=0.5)  # raise, re-centre
        if self.press == "engaged":
            press_depth = (self.difficulty.seat_depth + self.difficulty.max_depth) / 2
            return Plan(np.array([*tip[:2], hole[2] - press_depth]), 0.0, speed=0.5)
        height, lateral = -self.depth(), self.lateral_error()
        # It descends once within `centred` of the opening, which the descent itself corrects; where the tolerance
        # is wider than 3 mm, within the tolerance, so that demos do not switch between rising and descending at
        # errors the actor's inputs cannot resolve (a BC actor then hovers above the tip).
        centred = max(0.003, self.difficulty.align_tolerance)
        low = height < 0.008
        if lateral > (centred + 0.002 if low else centred):
            if low and lateral > centred + 0.002:
                return Plan(np.array([*tcp[:2], hole[2] + APPROACH_HEIGHT]), 0.0)  # rise before moving sideways
            return Plan(np.array([*tip[:2], hole[2] + APPROACH_HEIGHT]), 0.0)
        if height > HOVER_HEIGHT + 0.002:
            return Plan(np.array([*tip[:2], hole[2] + HOVER_HEIGHT]), 0.0, speed=0.4)
        if lateral > centred:
            return Plan(np.array([*tip[:2], hole[2] + HOVER_HEIGHT]), 0.0, speed=0.3)  # centre before touching
        # Aim just below the opening in one short step, so the step that enters also corrects the lateral error.
        return Plan(np.array([*tip[:2], hole[2] - TOUCH_DEPTH]), 0.0, speed=0.6)
