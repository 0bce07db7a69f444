"""Task 3, precision liquid transfer: aspirate liquid from a tube with a tipped pipette and dispense it into a dish.

Liquid is task state, not physics: volumes in microlitres are kept on the task and moved by the plunger, following
an air-displacement pipette. Releasing the plunger (its position decreasing) while the tip end is immersed in the
tube draws ``decrease * PLUNGER_CAPACITY`` of liquid, while released elsewhere it draws air. Pressing it while the
tip holds liquid expels that much: into the dish when the tip is over the dish, back into the tube when the tip is
inside the tube, and otherwise onto the bench (a spill, flagged as ``early_dispense`` once more than the difficulty's
``spill_tolerance`` is spilled: by default any spill). The volumes are made
visible to the cameras: the liquid column in the tube shrinks, the tip takes the liquid's colour and a puddle
grows in the dish.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..scene import FIXTURE, VISUAL, ring
from ..sim import body_id, geom_ids, in_contact
from .base import Difficulty, LabTask, Plan

TUBE_CENTRE = np.array([-0.06, 0.045, 0.0])
DISH_CENTRE = np.array([0.06, 0.045, 0.0])  # 12 cm from the tube
TUBE_BOTTOM_Z, TUBE_FLOOR_Z, TUBE_RIM_Z = 0.004, 0.008, 0.04  # the tube stands on its holder's base plate
TUBE_WALL = 0.006  # thickness of the collision proxies: thick, so that a pushed tip does not tunnel through them
PLUNGER_CAPACITY = 100.0  # microlitres drawn by releasing a full plunger stroke
TIP_RADIUS = 0.0018  # radius of the "tip" geom in scene.py
DISH_FLOOR_Z = 0.004  # top of the dish's agar layer
PUDDLE_FILM = 0.0002  # thickness of the dispensed puddle: its radius follows from the dish volume
LIQUID_RGBA = np.array([0.55, 0.12, 0.75, 1.0])  # crystal-violet, unlike anything else on the bench
MISALIGN_RADIUS = 0.025  # descents past the rim height closer than this to the tube axis are tube approaches
PLUNGER_DEADBAND = 0.01  # plunger motion smaller than this (1 uL) is not yet liquid: it is actuator jitter
BLOW_OUT = 0.98  # pressing the plunger to the bottom of its stroke empties the tip whatever it held


@dataclass(frozen=True)
class LiquidTransferDifficulty(Difficulty):
    """Difficulty knobs of precision liquid transfer (defaults: the paper's setting).

    Args:
        object_range: side of the squares in which the tube holder and the dish centres are drawn (3 cm each).
        opening_radius: inner radius of the tube; the tip end may deviate from the tube axis by
            ``align_tolerance = opening_radius - TIP_RADIUS`` when it passes the rim.
        immersion_depth: how far below the liquid surface the tip end must be for releasing the plunger to draw
            liquid (and for the Insert stage).
        tube_volume: microlitres in the tube at reset; the column's height is ``tube_volume`` over the opening's
            area (3000 uL: 19.5 mm at the default opening radius).
        target_volume: microlitres to transfer (at most ``PLUNGER_CAPACITY``).
        target_fraction: share of the target volume that counts as aspirated (the Aspirate and Lift stages) and as
            dispensed (Spray and success): 90% of it must end up in the dish by default.
        lift_clearance: height above the rim the tip end must reach, still holding the liquid, for the Lift stage.
        dish_radius: inner radius of the petri dish; the tip must be inside it horizontally to dispense there.
        dispense_height: largest height of the tip end above the dish floor at which it dispenses into the dish.
        spill_tolerance: microlitres that may be spilled before ``early_dispense`` is flagged and success is lost
            (0: any spill; a policy's plunger that creeps by a hair while it carries the liquid spills a drop).
    """

    object_range: float = 0.03
    opening_radius: float = 0.007
    immersion_depth: float = 0.003
    tube_volume: float = 3000.0
    target_volume: float = 80.0
    target_fraction: float = 0.9
    lift_clearance: float = 0.01
    dish_radius: float = 0.035
    dispense_height: float = 0.03
    spill_tolerance: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        if self.opening_radius <= TIP_RADIUS:
            raise ValueError(f"opening_radius must exceed the tip radius {TIP_RADIUS}, got {self.opening_radius}")
        if not 0 < self.target_fraction <= 1:
            raise ValueError(f"target_fraction must be in (0, 1], got {self.target_fraction}")
        if not 0 < self.target_volume <= PLUNGER_CAPACITY:
            raise ValueError(f"target_volume must be in (0, {PLUNGER_CAPACITY}], got {self.target_volume}")
        if self.dish_radius < 0.01:
            raise ValueError(f"dish_radius must be at least 0.01, got {self.dish_radius}")
        column = self.tube_volume * 1e-9 / (math.pi * self.opening_radius**2)
        if not (self.target_volume <= self.tube_volume and column < TUBE_RIM_Z - TUBE_FLOOR_Z):
            raise ValueError(
                f"tube_volume must hold the target volume and stay below the rim: {self.tube_volume} uL fill "
                f"{column * 1000:.1f} mm of the {(TUBE_RIM_Z - TUBE_FLOOR_Z) * 1000:.0f} mm tube"
            )

    @property
    def align_tolerance(self) -> float:
        """Largest distance of the tip end from the tube axis at which the tip passes the opening."""
        return self.opening_radius - TIP_RADIUS


class LiquidTransfer(LabTask):
    """Insert > Aspirate > Lift > Spray with a pipette that carries a tip.

    Failure modes: ``misaligned_opening`` (the tip end descends past the rim height near the tube but outside its
    opening), ``tube_wall_hit`` (the tip or nozzle touches the tube's wall or floor), ``early_dispense`` (liquid
    is expelled from the tip anywhere but over the dish or back into the tube).

    Args:
        difficulty: a ``LiquidTransferDifficulty``.
        tube_centre: nominal position of the tube holder on the bench.
        dish_centre: nominal position of the dish.

    Examples:
        >>> task = LiquidTransfer(tube_centre=(-0.02, 0.1, 0.0), dish_centre=(0.1, -0.02, 0.0))
        >>> task.tube_centre.tolist(), task.core_stages
        ([-0.02, 0.1, 0.0], ('Aspirate',))
    """

    name = "liquid_transfer"
    tool = "pipette_with_tip"
    stages = ("Insert", "Aspirate", "Lift", "Spray")
    core_stages = ("Aspirate",)
    failure_modes = ("misaligned_opening", "tube_wall_hit", "early_dispense")
    max_episode_steps = 120
    instruction = "Aspirate liquid from the tube and dispense it into the petri dish."
    difficulty_class = LiquidTransferDifficulty

    def __init__(
        self, difficulty: LiquidTransferDifficulty | None = None, *, tube_centre=TUBE_CENTRE, dish_centre=DISH_CENTRE
    ):
        super().__init__(difficulty)
        self.tube_centre = np.asarray(tube_centre, dtype=np.float64)
        self.dish_centre = np.asarray(dish_centre, dtype=np.float64)

    def objects_xml(self) -> str:
        d = self.difficulty
        tx, ty, _ = self.tube_centre
        dx, dy, _ = self.dish_centre
        radius, rim_height = d.opening_radius, TUBE_RIM_Z - TUBE_FLOOR_Z
        glass_half = (TUBE_RIM_Z - TUBE_BOTTOM_Z) / 2
        collar = ring("tube_collar", (0, 0, 0.012), radius + 0.001, 0.003, 0.004, "0.35 0.4 0.5 1", VISUAL, 12)
        rim = ring("tube_rim", (0, 0, TUBE_RIM_Z - 0.002), radius, 0.0012, 0.002, "0.95 0.95 1 1", VISUAL, 12)
        wall = ring("tube_wall", (0, 0, TUBE_FLOOR_Z), radius, TUBE_WALL, rim_height, "0 0 0 0", FIXTURE, 8)
        dish_wall = ring("dish_wall", (0, 0, 0.002), d.dish_radius, 0.002, 0.01, "0.75 0.85 0.9 0.6", VISUAL, 16)
        grey, liquid = 'rgba="0.35 0.4 0.5 1"', " ".join(map(str, LIQUID_RGBA[:3]))
        post_x = radius + 0.0055
        floor_half = (TUBE_FLOOR_Z - TUBE_BOTTOM_Z) / 2
        agar_half = (DISH_FLOOR_Z - 0.002) / 2
        return f"""
    <body name="tube" pos="{tx} {ty} 0">
      <geom name="tube_holder" type="box" pos="0 0 {TUBE_BOTTOM_Z / 2}" size="0.018 0.018 {TUBE_BOTTOM_Z / 2}" {grey} {VISUAL}/>
      <geom name="tube_post_left" type="box" pos="{-post_x} 0 0.01" size="0.0025 0.0025 0.006" {grey} {VISUAL}/>
      <geom name="tube_post_right" type="box" pos="{post_x} 0 0.01" size="0.0025 0.0025 0.006" {grey} {VISUAL}/>
{collar}
      <geom name="tube_glass" type="cylinder" pos="0 0 {TUBE_BOTTOM_Z + glass_half}" size="{radius + 0.001} {glass_half}"
            rgba="0.85 0.92 1 0.3" {VISUAL}/>
{rim}
      <geom name="tube_liquid" type="cylinder" pos="0 0 {TUBE_FLOOR_Z}" size="{radius - 0.0003} 0.001" rgba="{liquid} 1" {VISUAL}/>
{wall}
      <geom name="tube_floor" type="cylinder" pos="0 0 {TUBE_BOTTOM_Z + floor_half}" size="{radius} {floor_half}" rgba="0 0 0 0" {FIXTURE}/>
    </body>
    <body name="dish" pos="{dx} {dy} 0">
      <geom name="dish_base" type="cylinder" pos="0 0 0.001" size="{d.dish_radius + 0.002} 0.001" rgba="0.75 0.85 0.9 0.8" {FIXTURE}/>
      <geom name="dish_agar" type="cylinder" pos="0 0 {0.002 + agar_half}" size="{d.dish_radius} {agar_half}" rgba="0.95 0.92 0.78 1" {VISUAL}/>
{dish_wall}
      <geom name="dish_puddle" type="cylinder" pos="0 0 {DISH_FLOOR_Z + 0.0003}" size="0.001 0.0003" rgba="{liquid} 0" {VISUAL}/>
    </body>"""

    def bind(self, model, data, robot) -> None:
        super().bind(model, data, robot)
        self.tube, self.dish = body_id(model, "tube"), body_id(model, "dish")
        self.column_geom = geom_ids(model, "tube_liquid")[0]
        self.puddle_geom = geom_ids(model, "dish_puddle")[0]
        self.tip_geom = geom_ids(model, "tip")[0]
        self.empty_tip_rgba = model.geom_rgba[self.tip_geom].copy()
        self.tool_geoms = np.concatenate([geom_ids(model, "tip"), geom_ids(model, "nozzle")])
        self.wall_geoms = np.concatenate([geom_ids(model, "tube_wall"), geom_ids(model, "tube_floor")])
        self.column_area = math.pi * self.difficulty.opening_radius**2

    def reset_objects(self, rng) -> None:
        d = self.difficulty
        self.tube_pos = self.tube_centre + self.random_offset(rng, d.object_range)
        self.dish_pos = self.dish_centre + self.random_offset(rng, d.object_range)
        # Both are static bodies (no joint, so no contacts with the bench): moving them is moving their frame.
        self.model.body_pos[self.tube] = self.tube_pos
        self.model.body_pos[self.dish] = self.dish_pos
        self.tube_volume, self.tip_volume, self.dish_volume, self.spilled_volume = d.tube_volume, 0.0, 0.0, 0.0
        self._shown_volumes = None
        self.plunger_ref = self.robot.tool_state
        self.previous_tip_z = float(self.robot.target_pos[2])
        self._show_liquid()

    # --- liquid -----------------------------------------------------------------------------------------------
    def tip_end(self) -> np.ndarray:
        """Where the tip's open end is: the TCP of a pipette that carries its tip (a protocol that seats a tip on a
        bare pipette says where that tip's end is)."""
        return self.robot.tcp_pos

    def surface_z(self) -> float:
        """Height of the liquid surface in the tube."""
        return TUBE_FLOOR_Z + self.tube_volume * 1e-9 / self.column_area

    def _tube_lateral(self, tip) -> float:
        return math.hypot(tip[0] - self.tube_pos[0], tip[1] - self.tube_pos[1])

    def _inside_tube(self, tip) -> bool:
        return tip[2] <= TUBE_RIM_Z and self._tube_lateral(tip) < self.difficulty.opening_radius

    def _submerged(self, tip) -> bool:
        return self._inside_tube(tip) and self.surface_z() - tip[2] >= self.difficulty.immersion_depth

    def _over_dish(self, tip) -> bool:
        height = tip[2] - DISH_FLOOR_Z
        return (
            math.hypot(tip[0] - self.dish_pos[0], tip[1] - self.dish_pos[1]) <= self.difficulty.dish_radius
            and 0.0 <= height <= self.difficulty.dispense_height
        )

    def _move_liquid(self, tip) -> None:
        """Turns the plunger's travel since the last processed position into moved liquid.

        Travel is accumulated against ``plunger_ref`` and processed once it exceeds ``PLUNGER_DEADBAND``: a slow
        release still draws liquid, while the plunger's small wobble as the arm accelerates never counts as a
        spill.
        """
        plunger = self.robot.tool_state
        stroke = plunger - self.plunger_ref
        if abs(stroke) < PLUNGER_DEADBAND:
            return
        self.plunger_ref = plunger
        if stroke < 0:  # released: the tip draws liquid if immersed, air otherwise
            if self._submerged(tip):
                drawn = min(-stroke * PLUNGER_CAPACITY, self.tube_volume)
                self.tube_volume -= drawn
                self.tip_volume += drawn
            return
        expelled = self.tip_volume if plunger >= BLOW_OUT else min(stroke * PLUNGER_CAPACITY, self.tip_volume)
        if expelled <= 0:
            return
        self.tip_volume -= expelled
        if self._over_dish(tip):
            self.dish_volume += expelled
        elif self._inside_tube(tip):
            self.tube_volume += expelled
        else:
            self.spilled_volume += expelled
            if self._spilled():
                self.flag("early_dispense")

    def _show_liquid(self) -> None:
        """Makes the cameras see the volumes: tube column height, tip colour, dish puddle radius."""
        volumes = (self.tube_volume, self.tip_volume, self.dish_volume)
        if volumes == self._shown_volumes:
            return  # nothing moved: most steps, and this runs every step
        self._shown_volumes = volumes
        model = self.model
        height = max(self.tube_volume * 1e-9 / self.column_area, 1e-5)
        model.geom_size[self.column_geom, 1] = height / 2
        model.geom_pos[self.column_geom, 2] = TUBE_FLOOR_Z + height / 2
        # geom_xpos is only recomputed at the next physics step; the static tube has no rotation, so set it here
        # to render this step's column.
        self.data.geom_xpos[self.column_geom] = self.data.xpos[self.tube] + model.geom_pos[self.column_geom]
        fill = min(self.tip_volume / self.difficulty.target_volume, 1.0)
        model.geom_rgba[self.tip_geom] = (1 - fill) * self.empty_tip_rgba + fill * LIQUID_RGBA
        radius = math.sqrt(self.dish_volume * 1e-9 / (math.pi * PUDDLE_FILM))
        model.geom_size[self.puddle_geom, 0] = min(max(radius, 0.001), self.difficulty.dish_radius)
        model.geom_rgba[self.puddle_geom, 3] = 1.0 if self.dish_volume > 0 else 0.0

    # --- dynamics ---------------------------------------------------------------------------------------------
    def after_physics(self) -> None:
        tip = self.tip_end()
        self._move_liquid(tip)
        lateral = self._tube_lateral(tip)
        if self.previous_tip_z > TUBE_RIM_Z >= tip[2] and self.difficulty.align_tolerance < lateral < MISALIGN_RADIUS:
            self.flag("misaligned_opening")
        if in_contact(self.model, self.data, self.tool_geoms, self.wall_geoms):
            self.flag("tube_wall_hit")
        self.previous_tip_z = float(tip[2])
        self._show_liquid()

    # --- ground truth -----------------------------------------------------------------------------------------
    def _enough(self, volume: float) -> bool:
        return volume >= self.difficulty.target_fraction * self.difficulty.target_volume

    def stage_done(self, index: int) -> bool:
        tip = self.tip_end()
        if index == 0:  # Insert: tip end immersed in the tube's liquid
            return self._submerged(tip)
        if index == 1:  # Aspirate
            return self._enough(self.tip_volume)
        if index == 2:  # Lift: out of the tube with the liquid
            return self._enough(self.tip_volume) and tip[2] >= TUBE_RIM_Z + self.difficulty.lift_clearance
        return self._enough(self.dish_volume)  # Spray

    def is_success(self) -> bool:
        return self.stage >= len(self.stages) and self._enough(self.dish_volume) and not self._spilled()

    def _spilled(self) -> bool:
        return self.spilled_volume > self.difficulty.spill_tolerance

    def object_state(self) -> np.ndarray:
        """Tube position (3), dish position (3), then the volumes in the tube (as a fraction of its volume at
        reset), the tip, the dish and spilled (as fractions of the target volume)."""
        target = self.difficulty.target_volume
        volumes = [
            self.tube_volume / self.difficulty.tube_volume,
            self.tip_volume / target,
            self.dish_volume / target,
            self.spilled_volume / target,
        ]
        return np.concatenate([self.tube_pos, self.dish_pos, volumes]).astype(np.float32)

    def expert_plan(self) -> Plan:
        d, tip, plunger = self.difficulty, self.tip_end(), self.robot.tool_state
        # Plunger "potential": what the tip would hold after releasing the plunger fully while immersed.
        potential = self.tip_volume + plunger * PLUNGER_CAPACITY
        releasing = self.robot.tool_command > 0  # the commanded plunger has not reached the top of its stroke
        still_drawing = self._submerged(tip) and releasing and potential >= 0.95 * d.target_volume
        if self.tip_volume > 0 and self._enough(self.tip_volume + self.dish_volume) and not still_drawing:
            return self._dispense_plan(tip)
        return self._aspirate_plan(tip, plunger, potential)

    def _aspirate_plan(self, tip, plunger: float, potential: float) -> Plan:
        d = self.difficulty
        first_stop = d.target_volume / PLUNGER_CAPACITY
        press_to_first_stop = min(max((first_stop - plunger) / self.robot.scale.plunger, 0.0), 1.0)
        # Pressing an empty tip only pushes air out, so the plunger is set on the way to the tube.
        tool = press_to_first_stop if self.tip_volume == 0 else 0.0
        if self._inside_tube(tip):
            if self._submerged(tip):
                if potential >= 0.95 * d.target_volume:
                    tool = -1.0
                else:  # a short draw: return it to the tube and start again from the first stop
                    tool = press_to_first_stop
            immersed_z = max(self.surface_z() - d.immersion_depth - 0.003, TUBE_FLOOR_Z + 0.002)
            return Plan(self._along_axis(tip, immersed_z), tool, speed=0.7)
        axis, lateral = self.tube_pos[:2], self._tube_lateral(tip)
        # Enter the opening when well centred; once below the approach height keep going with a wider tolerance.
        centred = 0.0035 if tip[2] < TUBE_RIM_Z + 0.008 else 0.002
        if lateral <= centred:
            return Plan(self._along_axis(tip, TUBE_RIM_Z - 0.01), tool, speed=0.7)
        if lateral > 0.02:
            if tip[2] < self.carry_z - 0.01:
                return Plan(np.array([*tip[:2], self.carry_z]), tool)  # rise before moving sideways
            return Plan(np.array([*axis, self.carry_z]), tool)
        if tip[2] < TUBE_RIM_Z + 0.004:
            return Plan(np.array([*tip[:2], TUBE_RIM_Z + 0.01]), tool, speed=0.5)  # beside the tube: clear the rim
        return Plan(np.array([*axis, max(tip[2], TUBE_RIM_Z + 0.008)]), tool, speed=0.5)

    @property
    def carry_z(self) -> float:
        """Height of the tip end while travelling between the tube and the dish."""
        return TUBE_RIM_Z + self.difficulty.lift_clearance + 0.015

    def _along_axis(self, tip, goal_z: float, step: float = 0.006) -> np.ndarray:
        """A target on the tube axis at most ``step`` above or below the tip end.

        Keeping the vertical part of each move short leaves the speed limit to the lateral correction, so the tip
        stays centred in the opening instead of drifting with the jitter while it travels along the tube.
        """
        dz = min(max(goal_z - tip[2], -step), step)
        return np.array([*self.tube_pos[:2], tip[2] + dz])

    def _dispense_plan(self, tip) -> Plan:
        d, carry_z = self.difficulty, self.carry_z
        if self._inside_tube(tip):
            return Plan(self._along_axis(tip, carry_z), 0.0, speed=0.7)  # straight up the axis
        dish_lateral = math.hypot(tip[0] - self.dish_pos[0], tip[1] - self.dish_pos[1])
        high = tip[2] >= carry_z - 0.008
        if dish_lateral > (0.4 if high else 0.7) * d.dish_radius:
            if not high:
                return Plan(np.array([*tip[:2], carry_z]), 0.0)
            return Plan(np.array([*self.dish_pos[:2], carry_z]), 0.0)
        # Press only well inside the dispensing zone, so that jitter cannot carry the tip out of it mid-stroke.
        press = 1.0 if tip[2] <= DISH_FLOOR_Z + d.dispense_height - 0.01 else 0.0
        return Plan(np.array([*self.dish_pos[:2], DISH_FLOOR_Z + 0.012]), press, speed=0.7)
