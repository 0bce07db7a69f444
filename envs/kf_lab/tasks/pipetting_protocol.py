"""Protocol 1, pipetting: attach a tip, aspirate from the tube, dispense into the dish, eject the tip into a waste bin.

Composed of pipette tip attachment (``TipAttachment`` at its own station, with the bare pipette), precision liquid
transfer (``LiquidTransfer``, here handling liquid with the tip the protocol seated instead of a tip the tool
carries: its ``tip_end`` is that tip's open end, and it draws liquid only while a tip is on) and ``TipDisposal``.

Ejection rule (geometry only, deterministic; the stripper is drawn but has no collision geometry). A stripper plate,
its underside at ``STRIP_Z``, covers the +x half of the waste bin; a slot of half-width ``slot_half_width`` runs
into it along x from its edge (the mouth, over the bin's middle) for ``SLOT_LENGTH``. The nozzle fits the slot, the
tip's collar (its widest part, ``COLLAR_DROP`` below its opening) does not:

1. Strip. A seated tip whose nozzle end is in the slot, with the collar under the plate, is pulled off when the
   command would lift the collar to the plate's underside (judged before the physics step, as the plate holds the
   collar back): the seat is released and the tip falls into the bin. A tip that still holds liquid is stripped
   too, flagging ``dirty_eject`` (the liquid is lost with it).
2. Collision. ``bin_collision`` is flagged when the pipette or its seated tip touches the bin's walls, or crosses
   the plate's height inside its footprint anywhere but along the slot; the collar and the barrel cross it nowhere
   (they are wider than the slot).

The expert lowers the tip into the bin's open half, slides the nozzle along the slot with the collar under the
plate, then rises.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ..scene import FIXTURE, VISUAL
from ..sim import body_id, geom_ids, in_contact
from .base import Plan
from .liquid_transfer import LiquidTransfer, LiquidTransferDifficulty
from .protocol import ProtocolDifficulty, ProtocolStep, ProtocolTask
from .tip_attachment import (
    BOX_HALF,
    BOX_TOP,
    COLLAR_HALF_HEIGHT,
    LIFT_MARGIN,
    TIP_LENGTH,
    TIP_PROTRUSION,
    TipAttachment,
    TipAttachmentDifficulty,
)

# Stations on the bench, left to right in the order the protocol visits them.
BOX_CENTRE = np.array([-0.15, 0.06, 0.0])
TUBE_CENTRE = np.array([-0.06, 0.07, 0.0])
DISH_CENTRE = np.array([0.04, 0.05, 0.0])
BIN_CENTRE = np.array([0.14, 0.06, 0.0])

BIN_HALF = (0.028, 0.022)  # inner half extents (x, y) of the waste bin
BIN_WALL = 0.004
STRIP_Z = 0.07  # underside of the stripper plate, which rests on the bin's walls
PLATE_THICKNESS = 0.003
SLOT_LENGTH = 0.016  # from the plate's edge (over the bin's middle, x = bin centre) into the plate
COLLAR_DROP = TIP_PROTRUSION - 2 * COLLAR_HALF_HEIGHT  # from a tip's opening down to the top of its collar
NOZZLE_LENGTH, BARREL_TOP = 0.03, 0.12  # the bare pipette above its nozzle end (scene._pipette)

# Expert plan, relative to the bin centre (x) and the plate's underside (z).
ENTRY_X = -0.012  # where the tip goes down into the bin's open half
ENGAGE_X = 0.01  # how far along the slot the nozzle slides
UNDER_PLATE = 0.005  # collar top below the plate's underside while sliding in
CLEARANCE = 0.012  # tip end above the plate while travelling to the bin
DONE_Z = 0.15


@dataclass(frozen=True)
class PipettingProtocolDifficulty(ProtocolDifficulty):
    """Difficulty knobs of the pipetting protocol (defaults: the four tasks' settings).

    Args:
        object_range: side of the square in which each station (tip box, tube holder, dish, waste bin) is drawn,
            each on its own; it replaces the ``object_range`` of ``tip`` and ``transfer``.
        tip: the tip attachment knobs (alignment, seating depths, slip height, lift height).
        transfer: the liquid transfer knobs (tube opening, immersion depth, target volume, dispensing zone).
        slot_half_width: how far the nozzle may be off the stripper slot's axis while it is in the slot; further
            out it hits the stripper.

    Examples:
        >>> d = PipettingProtocolDifficulty(tip=TipAttachmentDifficulty(align_tolerance=0.001), slot_half_width=0.003)
        >>> d.tip.align_tolerance, d.transfer.target_volume, d.object_range
        (0.001, 80.0, 0.02)
        >>> PipettingProtocolDifficulty(tip=LiquidTransferDifficulty())
        Traceback (most recent call last):
        ...
        ValueError: PipettingProtocolDifficulty.tip must be a TipAttachmentDifficulty, got LiquidTransferDifficulty
    """

    part_knobs: ClassVar = {"tip": TipAttachmentDifficulty, "transfer": LiquidTransferDifficulty}
    object_range: float = 0.02
    tip: TipAttachmentDifficulty = dataclasses.field(default_factory=TipAttachmentDifficulty)
    transfer: LiquidTransferDifficulty = dataclasses.field(default_factory=LiquidTransferDifficulty)
    slot_half_width: float = 0.005


class SeatedTipTransfer(LiquidTransfer):
    """Liquid transfer with the tip that ``tip`` (a tip attachment part) seats on the bare pipette.

    Args:
        difficulty: a ``LiquidTransferDifficulty``.
        tip: the tip attachment part whose tip handles the liquid.
        tube_centre: nominal position of the tube holder.
        dish_centre: nominal position of the dish.

    Examples:
        >>> tip = TipAttachment(box_centre=BOX_CENTRE)
        >>> transfer = SeatedTipTransfer(None, tip, tube_centre=TUBE_CENTRE, dish_centre=DISH_CENTRE)
        >>> transfer.tip is tip, transfer.stages
        (True, ('Insert', 'Aspirate', 'Lift', 'Spray'))
    """

    def __init__(self, difficulty, tip: TipAttachment, *, tube_centre, dish_centre):
        super().__init__(difficulty, tube_centre=tube_centre, dish_centre=dish_centre)
        self.tip = tip

    def bind(self, model, data, robot) -> None:
        super().bind(model, data, robot)
        self.tip_geom = geom_ids(model, "tip_lower")[0]  # the tip's end takes the liquid's colour
        self.empty_tip_rgba = model.geom_rgba[self.tip_geom].copy()
        self.tool_geoms = np.concatenate(
            [geom_ids(model, "nozzle"), geom_ids(model, "tip_middle"), geom_ids(model, "tip_lower")]
        )

    def expert_plan(self) -> Plan:
        plan = super().expert_plan()  # for the tip's end: the TCP goes where that puts it
        return Plan(plan.target + (self.robot.tcp_pos - self.tip_end()), plan.tool, plan.speed)

    def tip_end(self) -> np.ndarray:
        if not self.tip.seat.active:
            return self.robot.tcp_pos  # the bare nozzle
        tip = self.tip.tip
        return self.data.xpos[tip] - TIP_LENGTH * self.data.xmat[tip].reshape(3, 3)[:, 2]

    def _submerged(self, tip) -> bool:
        return self.tip.seat.active and super()._submerged(tip)  # a bare nozzle draws nothing


class TipDisposal(ProtocolStep):
    """Engage stripper > Eject: strip the used tip off into the waste bin (see the module docstring).

    Failure modes: ``bin_collision`` (the pipette or its tip hits the bin or the stripper), ``dirty_eject`` (a
    tip that still holds liquid is stripped).

    Args:
        difficulty: a ``PipettingProtocolDifficulty``.
        tip: the tip attachment part whose tip is ejected.
        transfer: the liquid transfer part (the liquid still in the tip).
        bin_centre: nominal position of the waste bin.

    Examples:
        >>> tip = TipAttachment()
        >>> disposal = TipDisposal(PipettingProtocolDifficulty(), tip, SeatedTipTransfer(None, tip, tube_centre=TUBE_CENTRE, dish_centre=DISH_CENTRE), BIN_CENTRE)
        >>> disposal.stages, disposal.failure_modes, 'name="waste_bin"' in disposal.objects_xml()
        (('Engage stripper', 'Eject'), ('bin_collision', 'dirty_eject'), True)
    """

    name = "tip_disposal"
    stages = ("Engage stripper", "Eject")
    failure_modes = ("bin_collision", "dirty_eject")

    def __init__(self, difficulty, tip: TipAttachment, transfer: LiquidTransfer, bin_centre):
        super().__init__(difficulty)
        self.tip, self.transfer = tip, transfer
        self.bin_centre = np.asarray(bin_centre, dtype=np.float64)

    def objects_xml(self) -> str:
        (hx, hy), t, w = BIN_HALF, BIN_WALL, self.difficulty.slot_half_width
        x, y, _ = self.bin_centre
        wall = 'rgba="0.3 0.32 0.36 1"'
        plate = 'rgba="0.75 0.2 0.2 1"'  # red stripper, to stand out against the grey bin
        z, pz = STRIP_Z / 2, STRIP_Z + PLATE_THICKNESS / 2
        prong = (hy + t - w) / 2
        return f"""
    <body name="waste_bin" pos="{x} {y} 0">
      <geom name="waste_bin_floor" type="box" pos="0 0 0.0015" size="{hx + t} {hy + t} 0.0015" {wall} {FIXTURE}/>
      <geom name="waste_bin_left" type="box" pos="{-hx - t / 2} 0 {z}" size="{t / 2} {hy + t} {z}" {wall} {FIXTURE}/>
      <geom name="waste_bin_right" type="box" pos="{hx + t / 2} 0 {z}" size="{t / 2} {hy + t} {z}" {wall} {FIXTURE}/>
      <geom name="waste_bin_front" type="box" pos="0 {-hy - t / 2} {z}" size="{hx} {t / 2} {z}" {wall} {FIXTURE}/>
      <geom name="waste_bin_back" type="box" pos="0 {hy + t / 2} {z}" size="{hx} {t / 2} {z}" {wall} {FIXTURE}/>
      <geom name="stripper_end" type="box" pos="{(SLOT_LENGTH + hx + t) / 2} 0 {pz}" size="{(hx + t - SLOT_LENGTH) / 2} {w} {PLATE_THICKNESS / 2}" {plate} {VISUAL}/>
      <geom name="stripper_front" type="box" pos="{(hx + t) / 2} {-w - prong} {pz}" size="{(hx + t) / 2} {prong} {PLATE_THICKNESS / 2}" {plate} {VISUAL}/>
      <geom name="stripper_back" type="box" pos="{(hx + t) / 2} {w + prong} {pz}" size="{(hx + t) / 2} {prong} {PLATE_THICKNESS / 2}" {plate} {VISUAL}/>
    </body>"""

    def bind(self, model, data, robot) -> None:
        super().bind(model, data, robot)
        self.bin = body_id(model, "waste_bin")
        self.bin_geoms = geom_ids(model, "waste_bin")
        self.pipette_geoms = np.concatenate([geom_ids(model, "nozzle"), geom_ids(model, "barrel")])
        self.tip_geoms = np.concatenate(
            [geom_ids(model, "tip_collar"), geom_ids(model, "tip_middle"), geom_ids(model, "tip_lower")]
        )

    def reset_objects(self, rng) -> None:
        self.centre = self.bin_centre + ProtocolTask.random_offset(rng, self.difficulty.object_range)
        self.model.body_pos[self.bin] = self.centre  # a static body: moving it is moving its frame
        self.stripped = False
        self.previous_tcp_z = float(self.robot.target_pos[2])

    # --- geometry ---------------------------------------------------------------------------------------------
    def collar_top(self) -> float:
        return float(self.data.xpos[self.tip.tip][2] - COLLAR_DROP)

    def in_slot(self, point) -> bool:
        along = point[0] - self.centre[0]
        return bool(0.0 <= along <= SLOT_LENGTH and abs(point[1] - self.centre[1]) <= self.difficulty.slot_half_width)

    def _over_plate(self, point) -> bool:
        along = point[0] - self.centre[0]
        return bool(0.0 <= along <= BIN_HALF[0] + BIN_WALL and abs(point[1] - self.centre[1]) <= BIN_HALF[1] + BIN_WALL)

    def tip_in_bin(self) -> bool:
        """Whether the tip lies in the bin, off the pipette."""
        offset = self.data.xpos[self.tip.tip] - self.centre
        return bool(
            not self.tip.seat.active
            and abs(offset[0]) <= BIN_HALF[0]
            and abs(offset[1]) <= BIN_HALF[1]
            and offset[2] < STRIP_Z
        )

    def _ready(self) -> bool:
        """A seated tip, the nozzle along the slot, the collar just under the plate: one rise strips it."""
        return bool(
            self.tip.seat.active and self.in_slot(self.robot.tcp_pos) and STRIP_Z - 0.015 < self.collar_top() < STRIP_Z
        )

    # --- dynamics ---------------------------------------------------------------------------------------------
    def before_physics(self) -> None:
        if not (self.tip.seat.active and self.in_slot(self.robot.tcp_pos)):
            return
        collar, rise = self.collar_top(), self.robot.target_pos[2] - self.robot.tcp_pos[2]
        if collar < STRIP_Z <= collar + rise:  # the plate holds the collar back: the nozzle pulls out of the tip
            self.tip.seat.detach()
            self.tip.loose, self.tip.press = False, None
            self.stripped = True
            if self.transfer.tip_volume > 0:
                self.flag("dirty_eject")
                self.transfer.tip_volume = 0.0  # lost into the bin with the tip

    def after_physics(self) -> None:
        tcp = self.robot.tcp_pos
        hits = in_contact(self.model, self.data, self.pipette_geoms, self.bin_geoms) or (
            self.tip.seat.active and in_contact(self.model, self.data, self.tip_geoms, self.bin_geoms)
        )
        if hits or (self._over_plate(tcp) and self._crosses_plate(tcp)):
            self.flag("bin_collision")
        self.previous_tcp_z = float(tcp[2])

    def _crosses_plate(self, tcp) -> bool:
        """Whether a part of the pipette column that cannot be there swept through the plate's height this step."""
        rise = tcp[2] - self.previous_tcp_z
        thin_low, wide = tcp[2], [(tcp[2] + NOZZLE_LENGTH, tcp[2] + BARREL_TOP)]  # the nozzle is thin, the barrel not
        if self.tip.seat.active:
            collar = self.collar_top()
            thin_low = self.data.xpos[self.tip.tip][2] - TIP_LENGTH
            wide.append((collar - 2 * COLLAR_HALF_HEIGHT, collar))
        thin = [(thin_low, tcp[2] + NOZZLE_LENGTH)] if not self.in_slot(tcp) else []
        low, high = STRIP_Z, STRIP_Z + PLATE_THICKNESS
        return any(min(bottom, bottom - rise) <= high and max(top, top - rise) >= low for bottom, top in wide + thin)

    # --- ground truth -----------------------------------------------------------------------------------------
    def stage_done(self, index: int) -> bool:
        if index == 0:  # Engage stripper
            return self._ready() or self.tip_in_bin()
        return self.tip_in_bin()  # Eject

    def object_state(self) -> np.ndarray:
        """Bin centre (3), whether the tip was stripped off, whether it lies in the bin."""
        return np.array([*self.centre, float(self.stripped), float(self.tip_in_bin())], dtype=np.float32)

    def expert_plan(self) -> Plan:
        tcp = self.robot.tcp_pos
        if not self.tip.seat.active:
            if self._over_plate(tcp) and tcp[2] < STRIP_Z + PLATE_THICKNESS + 0.005:
                along = min(max(tcp[0], self.centre[0]), self.centre[0] + SLOT_LENGTH)
                return Plan(np.array([along, self.centre[1], DONE_Z]), 0.0, speed=0.5)  # up the slot's axis
            return Plan(np.array([*tcp[:2], DONE_Z]), 0.0)
        below = tcp[2] - self.collar_top()  # the TCP's height above the collar's top
        engage_z = STRIP_Z - UNDER_PLATE + below
        travel_z = STRIP_Z + PLATE_THICKNESS + CLEARANCE + tcp[2] - (self.data.xpos[self.tip.tip][2] - TIP_LENGTH)
        entry = self.centre[:2] + [ENTRY_X, 0.0]
        inside = self.centre[:2] + [ENGAGE_X, 0.0]
        offset = tcp[:2] - self.centre[:2]
        in_bin = abs(offset[0]) <= BIN_HALF[0] - 0.004 and abs(offset[1]) <= BIN_HALF[1] - 0.004
        if in_bin and self.collar_top() < STRIP_Z:
            if self._ready() and tcp[0] >= inside[0] - 0.002:
                return Plan(np.array([*inside, tcp[2] + 0.03]), 0.0, speed=0.5)  # rise: the plate strips the tip
            if tcp[0] < self.centre[0] and abs(tcp[2] - engage_z) > 0.003:
                return Plan(np.array([*entry, engage_z]), 0.0, speed=0.6)  # down (or up) beside the plate
            return Plan(np.array([*inside, engage_z]), 0.0, speed=0.5)  # along the slot, the collar under the plate
        # Wider threshold to keep descending beside the plate (1 cm) than to start descending from the travel height.
        high = tcp[2] >= travel_z - 0.005
        if math.dist(tcp[:2], entry) > (0.004 if high else 0.01):
            if not high:
                return Plan(np.array([*tcp[:2], travel_z]), 0.0)  # rise before moving sideways
            return Plan(np.array([*entry, travel_z]), 0.0)
        return Plan(np.array([*entry, engage_z]), 0.0, speed=0.6)  # into the bin's open half


class PipettingProtocol(ProtocolTask):
    """Approach > **Seat** > Lift tip > Immerse > **Aspirate** > Withdraw > Spray > Engage stripper > **Eject**.

    Tip attachment, liquid transfer and tip disposal with one bare pipette (TCP: the nozzle end) on one bench.
    Failure modes: the three of tip attachment (``misalignment``, ``insertion_error``, ``tip_slip``), the three of
    liquid transfer (``misaligned_opening``, ``tube_wall_hit``, ``early_dispense``) and the two of tip disposal
    (``bin_collision``, ``dirty_eject``). Success: the target volume in the dish with nothing spilled, the tip in
    the waste bin, no tip crushed and none ejected with liquid.

    Examples:
        >>> import kf_lab
        >>> env = kf_lab.LabEnv("pipetting_protocol", obs_mode="state")
        >>> obs, info = env.reset(seed=0)
        >>> info["stage_name"], len(PipettingProtocol.stages), obs["object_state"].shape
        ('Approach', 9, (25,))
    """

    name = "pipetting_protocol"
    tool = "pipette"
    stages = (
        "Approach",
        "Seat",
        "Lift tip",
        "Immerse",
        "Aspirate",
        "Withdraw",
        "Spray",
        "Engage stripper",
        "Eject",
    )
    core_stages = ("Seat", "Aspirate", "Eject")
    failure_modes = TipAttachment.failure_modes + LiquidTransfer.failure_modes + TipDisposal.failure_modes
    max_episode_steps = 400
    instruction = (
        "Attach a new tip, transfer the liquid from the tube into the petri dish, then eject the tip into the bin."
    )
    difficulty_class = PipettingProtocolDifficulty

    def make_parts(self) -> tuple:
        d = self.difficulty
        self.tip = TipAttachment(d.of_part("tip"), box_centre=BOX_CENTRE, shaft_contacts=True)
        self.transfer = SeatedTipTransfer(
            d.of_part("transfer"), self.tip, tube_centre=TUBE_CENTRE, dish_centre=DISH_CENTRE
        )
        self.disposal = TipDisposal(d, self.tip, self.transfer, BIN_CENTRE)
        return self.tip, self.transfer, self.disposal

    def bind(self, model, data, robot) -> None:
        super().bind(model, data, robot)
        # Racked, the tip hangs into the (solid) box by its collar: its shaft collides only once it is carried.
        self.shaft_geoms = np.concatenate([geom_ids(model, "tip_middle"), geom_ids(model, "tip_lower")])

    def reset_objects(self, rng) -> None:
        super().reset_objects(rng)
        self._shaft_collides(False)

    def _shaft_collides(self, on: bool) -> None:
        self.model.geom_contype[self.shaft_geoms] = int(on)  # WORLD: the tube, the bin and the bench, not the tool
        self.model.geom_conaffinity[self.shaft_geoms] = int(on)

    def after_physics(self) -> None:
        super().after_physics()
        if self.tip.seated and self.tip.tip_bottom_z() > BOX_TOP + 0.005:
            self._shaft_collides(True)  # carried out of the box; stays on once stripped, so it lands in the bin

    def is_success(self) -> bool:
        return bool(
            self.stage >= len(self.stages)
            and self.transfer.is_success()
            and self.disposal.tip_in_bin()
            and not self.failures["insertion_error"]
            and not self.failures["dirty_eject"]
        )

    def _tip_in_box(self) -> bool:
        """A seated tip not yet lifted clear of its box (tip attachment lifts it)."""
        offset = self.data.xpos[self.tip.tip] - self.tip.hole
        clear = BOX_TOP + self.tip.difficulty.lift_height + LIFT_MARGIN - 0.003
        return bool(abs(offset[0]) <= BOX_HALF[0] and abs(offset[1]) <= BOX_HALF[1] and self.tip.tip_bottom_z() < clear)

    def next_part(self):
        tip, transfer = self.tip, self.transfer
        if not tip.seat.active:
            return self.disposal if self.disposal.stripped else tip
        if tip.loose or self._tip_in_box():
            return tip
        if not transfer._enough(transfer.dish_volume) or transfer.tip_volume > 0:
            return transfer
        return self.disposal
