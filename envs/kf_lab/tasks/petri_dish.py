"""Task 1, petri dish de-lidding: grasp the lid, lift it clear of the dish, put it down on the mat beside the dish."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..scene import FIXTURE, GRIPPER_MAX_HALF_OPENING, VISUAL, WORLD, ring
from ..sim import Attachment, body_id, geom_ids, in_contact, set_free_body_pose, tilt
from .base import Difficulty, LabTask, Plan

DISH_CENTRE = np.array([-0.04, 0.04, 0.0])
MAT_OFFSET = np.array([0.14, 0.0, 0.0])  # the mat is beside the dish, on the +x side
BASE_RADIUS, WALL, WALL_HEIGHT = 0.045, 0.003, 0.014
LID_RADIUS, LID_HALF_HEIGHT = 0.05, 0.003
LID_REST_Z = WALL_HEIGHT + LID_HALF_HEIGHT  # lid centre height while it sits on the dish
TABLE_REST_Z = LID_HALF_HEIGHT  # lid centre height while it lies on the bench
LID_CLOSURE = 1.0 - LID_RADIUS / GRIPPER_MAX_HALF_OPENING  # gripper closure at which the fingers touch the lid


@dataclass(frozen=True)
class PetriDishDifficulty(Difficulty):
    """Difficulty knobs of petri dish de-lidding (defaults: the paper's setting).

    Args:
        object_range: side of the square in which the dish centre is drawn (3 cm).
        grasp_tolerance: largest horizontal TCP-to-lid-centre distance at which closing the gripper grasps the
            lid; also the vertical band around the lid's mid-plane.
        min_lift: height above its resting place the lid must be raised before it may leave the dish's footprint.
        place_tolerance: largest distance of the released lid from the mat centre that counts as relocated.
        max_base_push: how far the dish base may be pushed before the episode cannot succeed.
    """

    object_range: float = 0.03
    grasp_tolerance: float = 0.006
    min_lift: float = 0.04
    place_tolerance: float = 0.02
    max_base_push: float = 0.01


class PetriDishDelidding(LabTask):
    """Reach > Grasp > Lift > Relocate with a parallel gripper.

    Failure modes: ``premature_release`` (the lid let go of away from the mat after being lifted),
    ``base_collision`` (the gripper or the carried lid hits the dish base and pushes it), ``insufficient_lift``
    (the lid leaves the dish's footprint below ``min_lift``, dragging over the rim), ``missed_grasp`` (the
    gripper closes near the lid without holding it).

    Args:
        difficulty: a ``PetriDishDifficulty``.
        dish_centre: nominal position of the dish on the bench (the mat is ``MAT_OFFSET`` beside it); a protocol
            that shares the bench with other stations places it elsewhere.
        weld: name of the grasp weld (unique in a scene that holds several graspable objects).

    Examples:
        >>> task = PetriDishDelidding(dish_centre=(-0.1, -0.04, 0.0), weld="lid_grasp")
        >>> task.dish_centre.tolist(), task.weld, task.core_stages
        ([-0.1, -0.04, 0.0], 'lid_grasp', ('Grasp',))
    """

    name = "petri_dish_delidding"
    tool = "gripper"
    stages = ("Reach", "Grasp", "Lift", "Relocate")
    core_stages = ("Grasp",)
    failure_modes = ("premature_release", "base_collision", "insufficient_lift", "missed_grasp")
    max_episode_steps = 150
    instruction = "Remove the lid of the petri dish and place it on the mat beside the dish."
    difficulty_class = PetriDishDifficulty

    def __init__(self, difficulty: PetriDishDifficulty | None = None, *, dish_centre=DISH_CENTRE, weld: str = "grasp"):
        super().__init__(difficulty)
        self.dish_centre = np.asarray(dish_centre, dtype=np.float64)
        self.weld = weld

    def objects_xml(self) -> str:
        x, y, _ = self.dish_centre
        wall = ring(
            "dish_wall", (0, 0, 0.003), BASE_RADIUS - WALL, WALL, WALL_HEIGHT - 0.003, "0.75 0.85 0.9 0.7", VISUAL, 16
        )
        mat = self.dish_centre + MAT_OFFSET
        return f"""
    <geom name="mat" type="box" pos="{mat[0]} {mat[1]} 0.0005" size="0.035 0.035 0.0005" rgba="0.2 0.6 0.3 1" {VISUAL}/>
    <body name="dish_base" pos="{x} {y} 0">
      <freejoint name="dish_base"/>
      <geom name="dish_base" type="cylinder" pos="0 0 {WALL_HEIGHT / 2}" size="{BASE_RADIUS} {WALL_HEIGHT / 2}" rgba="0 0 0 0" {FIXTURE} mass="0.08"/>
      <geom name="dish_bottom" type="cylinder" pos="0 0 0.0015" size="{BASE_RADIUS} 0.0015" rgba="0.75 0.85 0.9 0.8" {VISUAL}/>
      <geom name="dish_agar" type="cylinder" pos="0 0 0.004" size="{BASE_RADIUS - WALL} 0.002" rgba="0.95 0.75 0.35 1" {VISUAL} mass="0.001"/>
{wall}
    </body>
    <body name="lid" pos="{x} {y} {LID_REST_Z}">
      <freejoint name="lid"/>
      <geom name="lid" type="cylinder" size="{LID_RADIUS} {LID_HALF_HEIGHT}" rgba="0.55 0.7 0.95 0.85" {WORLD} mass="0.02"/>
    </body>"""

    def equalities_xml(self) -> str:
        return f'    <weld name="{self.weld}" body1="ee" body2="lid" active="false" solref="0.01 1"/>'

    def bind(self, model, data, robot) -> None:
        super().bind(model, data, robot)
        self.lid, self.base = body_id(model, "lid"), body_id(model, "dish_base")
        self.mat_geom = geom_ids(model, "mat")[0]
        self.grasp = Attachment(model, data, self.weld)
        self.tool_geoms = np.concatenate(
            [geom_ids(model, "finger_left"), geom_ids(model, "finger_right"), geom_ids(model, "palm")]
        )
        self.base_geoms = geom_ids(model, "dish_base")
        self.lid_geoms = geom_ids(model, "lid")

    def reset_objects(self, rng) -> None:
        centre = self.dish_centre + self.random_offset(rng, self.difficulty.object_range)
        self.grasp.detach()
        self.robot.set_tool_limit(None)
        set_free_body_pose(self.model, self.data, self.base, centre)
        set_free_body_pose(self.model, self.data, self.lid, centre + [0, 0, LID_REST_Z])
        self.base_start = centre.copy()
        self.target = centre + MAT_OFFSET
        self.model.geom_pos[self.mat_geom, :2] = self.target[:2]
        self.lifted = False

    # --- dynamics ---------------------------------------------------------------------------------------------
    def _lid_in_grasp_zone(self) -> bool:
        offset = self.data.xpos[self.lid] - self.robot.tcp_pos
        return bool(
            np.linalg.norm(offset[:2]) <= self.difficulty.grasp_tolerance
            and abs(offset[2]) <= self.difficulty.grasp_tolerance
        )

    def before_physics(self) -> None:
        robot, closing = self.robot, self.robot.tool_command > LID_CLOSURE
        if not self.grasp.active and closing and robot.previous_tool_state < LID_CLOSURE:
            # The fingers close from outside the lid's width: a grasp if the lid is between them.
            if self._lid_in_grasp_zone():
                self.grasp.attach()
                robot.set_tool_limit(LID_CLOSURE)
            elif np.linalg.norm(self.data.xpos[self.lid] - robot.tcp_pos) < 0.04:
                self.flag("missed_grasp")
        elif self.grasp.active and not closing:
            self.grasp.detach()
            robot.set_tool_limit(None)
            lid = self.data.xpos[self.lid]
            if self.lifted and np.linalg.norm(lid[:2] - self.target[:2]) > self.difficulty.place_tolerance:
                self.flag("premature_release")

    def after_physics(self) -> None:
        lid, base = self.data.xpos[self.lid], self.data.xpos[self.base]
        height = lid[2] - (base[2] + LID_REST_Z)
        self.lifted |= height > 0.005
        # Sliding off sideways while still low drags the lid over the rim: flag it while the two overlap.
        apart = np.linalg.norm(lid[:2] - base[:2])
        if self.grasp.active and 0.01 < apart < BASE_RADIUS + LID_RADIUS and height < self.difficulty.min_lift:
            self.flag("insufficient_lift")
        touching = in_contact(self.model, self.data, self.tool_geoms, self.base_geoms) or (
            self.grasp.active and self.lifted and in_contact(self.model, self.data, self.lid_geoms, self.base_geoms)
        )
        if touching or self.base_push() > 0.003:
            self.flag("base_collision")

    def base_push(self) -> float:
        return float(np.linalg.norm(self.data.xpos[self.base][:2] - self.base_start[:2]))

    # --- ground truth -----------------------------------------------------------------------------------------
    def _lid_on_mat(self) -> bool:
        lid = self.data.xpos[self.lid]
        return bool(
            not self.grasp.active
            and np.linalg.norm(lid[:2] - self.target[:2]) <= self.difficulty.place_tolerance
            and lid[2] < TABLE_REST_Z + 0.004
            and tilt(self.data, self.lid) < 0.3
        )

    def stage_done(self, index: int) -> bool:
        lid, tcp = self.data.xpos[self.lid], self.robot.tcp_pos
        if index == 0:  # Reach: open gripper around the lid's rim
            return bool(
                not self.grasp.active
                and self.robot.tool_state < 0.3
                and np.linalg.norm(tcp[:2] - lid[:2]) <= 1.5 * self.difficulty.grasp_tolerance
                and tcp[2] < lid[2] + 0.015
            )
        if index == 1:  # Grasp
            return self.grasp.active
        if index == 2:  # Lift
            return self.grasp.active and lid[2] - LID_REST_Z >= self.difficulty.min_lift
        return self._lid_on_mat()  # Relocate

    def is_success(self) -> bool:
        return (
            self.stage >= len(self.stages) and self._lid_on_mat() and self.base_push() <= self.difficulty.max_base_push
        )

    def object_state(self) -> np.ndarray:
        return np.concatenate(
            [self.data.xpos[self.lid], self.data.xpos[self.base], self.target[:2], [float(self.grasp.active)]]
        ).astype(np.float32)

    def expert_plan(self) -> Plan:
        lid, tcp = self.data.xpos[self.lid].copy(), self.robot.tcp_pos
        carry_z = LID_REST_Z + self.difficulty.min_lift + 0.03
        if not self.grasp.active:
            if self._lid_on_mat():
                return Plan(np.array([*tcp[:2], carry_z]), -1.0)
            off_axis = np.linalg.norm(tcp[:2] - lid[:2])
            if off_axis > 0.012:
                if tcp[2] < lid[2] + 0.02:
                    return Plan(np.array([*tcp[:2], lid[2] + 0.04]), -1.0)  # rise before moving sideways
                return Plan(np.array([*lid[:2], lid[2] + 0.04]), -1.0)
            if tcp[2] > lid[2] + 0.002 or off_axis > 0.6 * self.difficulty.grasp_tolerance:
                return Plan(lid, -1.0, speed=0.6)
            return Plan(lid, 1.0)
        if np.linalg.norm(lid[:2] - self.target[:2]) > 0.01:
            if lid[2] < carry_z - 0.01:
                return Plan(np.array([*tcp[:2], carry_z + 0.005]), 1.0)
            return Plan(np.array([*self.target[:2], carry_z]), 1.0)
        # Aim slightly below the resting height so the lid is pressed onto the bench before letting go.
        down = np.array([*self.target[:2], TABLE_REST_Z - 0.003])
        if lid[2] > TABLE_REST_Z + 0.005:
            return Plan(down, 1.0, speed=0.5)
        return Plan(down, -1.0)
