"""Gymnasium-Robotics' Fetch pick-and-place seen by two cameras, its true stages, and a scripted demonstrator with
the failure modes of the lab tasks: the image-based manipulation env from outside this repository on which
``external_reward_check.py`` checks the keyframe reward's whole path.

- ``FetchCameras`` wraps ``FetchPickAndPlace-v4``: observations are a front frame (the scene's
  ``external_camera_0``) and a wrist-like frame (a MuJoCo tracking camera on the gripper link: the model's own
  ``gripper_camera_rgb`` sits inside the gripper's mesh and renders white), ``uint8 [H, W, 3]`` under ``image`` and
  ``wrist_image``, and the gripper's proprioception under ``proprio``. ``info`` holds the env's ``is_success``, the
  true stage (``STAGES``, advanced in order and latched, from the simulator's state) and latched failure flags.
  The episode ends on the env's success (the lab tasks' rule) or at the time limit.
- ``ScriptedPicker`` is a Cartesian demonstrator (Fetch's action is an end-effector delta and a gripper command):
  above the block, down, close, lift, carry to the goal; at the lab's non-expert level (``kf_lab.NON_EXPERT``) with
  a human's jitter, pauses and detours, and taken off course by a ``kf_lab.FailureMode`` (``FAILURES``).

The simulator's state drives the demonstrator and labels the stages for evaluation only; no reward reads it.
"""

from __future__ import annotations

from dataclasses import dataclass

import kf_lab  # first: sets MUJOCO_GL=egl before mujoco is imported (offscreen rendering on a headless host)

import gymnasium as gym
import gymnasium_robotics
import mujoco
import numpy as np
from gymnasium_robotics.utils import mujoco_utils

ENV_ID = "FetchPickAndPlace-v4"
INSTRUCTION = "Pick up the block and place it at the red target."
STAGES = ("approach", "descend", "grasp", "lift", "carry")  # stage index len(STAGES) is done
CONTROL_HZ = 25  # Fetch steps 20 substeps of 2 ms
MOVE = 0.05  # metres per step at a full translation action (Fetch scales its action by 0.05)
SPEED = 0.4  # the fastest translation, a fraction of MOVE: 0.5 m/s at 25 Hz, an operator's pace, not the controller's
OPEN = 0.09  # finger opening (both joints, metres) above which the gripper counts as open
HELD = (0.03, 0.07)  # finger opening that closes on the 5 cm block rather than on air
TABLE_Z = 0.42469  # the block's centre resting on the table


def _patch_joint_accessors() -> None:
    """Makes gymnasium-robotics 1.4.2's joint accessors work with MuJoCo 4.

    They test ``model.jnt_type[j] in (mjJNT_HINGE, mjJNT_SLIDE)``; MuJoCo 4's enums are no longer ints, so that
    membership test is False for every hinge and slide joint (``np.int32(2) == mjJNT_SLIDE`` is True, the
    reflected comparison inside ``in`` is not) and every Fetch env fails its assertion at construction. The same
    four accessors with the joint type read as an int; a no-op where the test works.
    """
    if np.int32(int(mujoco.mjtJoint.mjJNT_SLIDE)) in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
        return
    widths = {"qpos": (7, 4, 1, 1), "qvel": (6, 3, 1, 1)}  # free, ball, slide, hinge

    def span(model, name, field):
        joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if joint < 0:
            raise KeyError(f"joint {name!r} is not part of the model")
        start = int((model.jnt_qposadr if field == "qpos" else model.jnt_dofadr)[joint])
        return slice(start, start + widths[field][int(model.jnt_type[joint])])

    def set_qpos(model, data, name, value):
        data.qpos[span(model, name, "qpos")] = value

    def set_qvel(model, data, name, value):
        data.qvel[span(model, name, "qvel")] = value

    mujoco_utils.set_joint_qpos, mujoco_utils.set_joint_qvel = set_qpos, set_qvel
    mujoco_utils.get_joint_qpos = lambda model, data, name: data.qpos[span(model, name, "qpos")].copy()
    mujoco_utils.get_joint_qvel = lambda model, data, name: data.qvel[span(model, name, "qvel")].copy()


_patch_joint_accessors()
gym.register_envs(gymnasium_robotics)


@dataclass(frozen=True)
class State:
    """What the demonstrator and the stage labels read of the simulator."""

    grip: np.ndarray  # the gripper's centre between the fingers (world, metres)
    block: np.ndarray  # the block's centre
    goal: np.ndarray
    opening: float  # the two finger joints' sum (0 closed, 0.1 open)
    success: bool

    @property
    def held(self) -> bool:
        """Fingers closed on the block, not on air, with the block between them."""
        return HELD[0] < self.opening < HELD[1] and bool(np.linalg.norm(self.block - self.grip) < 0.025)


def stage_done(index: int, state: State) -> bool:
    """Whether stage ``index`` is completed in ``state`` (evaluated only once the earlier ones are)."""
    xy = float(np.linalg.norm(state.grip[:2] - state.block[:2]))
    if index == 0:  # approach: open, above the block
        return xy < 0.02 and state.opening > OPEN and state.grip[2] - state.block[2] > 0.015
    if index == 1:  # descend: the fingers around the block
        return xy < 0.02 and abs(state.grip[2] - state.block[2]) < 0.015
    if index == 2:  # grasp: closed on it
        return state.held
    if index == 3:  # lift: off the table in the gripper
        return state.held and state.block[2] > TABLE_Z + 0.04
    return state.success  # carry: at the goal


class FetchCameras(gym.Wrapper):
    """``FetchPickAndPlace-v4`` from a front and a wrist-like camera, with true stages and failure flags.

    Args:
        image_size: the front frame's side in pixels.
        wrist_image_size: the wrist frame's side in pixels.
        max_episode_steps: the time limit (Fetch's own is 50 steps, short for a demonstrator that pauses).
    """

    def __init__(self, image_size: int = 256, wrist_image_size: int = 128, max_episode_steps: int = 120):
        super().__init__(gym.make(ENV_ID, max_episode_steps=max_episode_steps))
        self.max_episode_steps = max_episode_steps
        fetch = self.env.unwrapped
        self.model, self.data = fetch.model, fetch.data
        self.front = mujoco.Renderer(self.model, image_size, image_size)
        self.wrist = mujoco.Renderer(self.model, wrist_image_size, wrist_image_size)
        # a camera that follows the gripper, behind and above its fingers (the gripper keeps its orientation: the
        # mocap weld holds it), sees what a wrist mount would: the fingers, the block below them once close
        self.wrist_camera = mujoco.MjvCamera()
        self.wrist_camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.wrist_camera.distance, self.wrist_camera.azimuth, self.wrist_camera.elevation = 0.35, 0.0, -40.0
        self.stage, self.flags, self.lifted = 0, {}, False

    def state(self) -> State:
        """The simulator's state as the demonstrator and the stage labels read it."""
        fetch, site = self.env.unwrapped, mujoco_utils.get_site_xpos
        block = site(self.model, self.data, "object0").copy()
        fingers = sum(
            float(mujoco_utils.get_joint_qpos(self.model, self.data, f"robot0:{side}_gripper_finger_joint")[0])
            for side in "lr"
        )
        success = bool(fetch._is_success(block, fetch.goal))
        return State(site(self.model, self.data, "robot0:grip").copy(), block, fetch.goal.copy(), fingers, success)

    def reset(self, *, seed: int | None = None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        # a goal drawn within reach of the block's start makes no task: draw again from the seeded generator
        while np.linalg.norm(obs["desired_goal"] - obs["achieved_goal"]) < 0.1:
            obs, info = self.env.reset(options=options)
        self.stage, self.lifted = 0, False
        self.flags = {"dropped": False, "missed_grasp": False}
        return self._observation(obs), self._info(self.state())

    def step(self, action):
        obs, _, _, truncated, info = self.env.step(np.asarray(action, dtype=np.float32))
        state = self.state()
        info = self._info(state)
        return self._observation(obs), float(info["is_success"]), info["is_success"], truncated, info

    def _info(self, state: State) -> dict:
        while self.stage < len(STAGES) and stage_done(self.stage, state):
            self.stage += 1
        lifted_now = state.held and state.block[2] > TABLE_Z + 0.04
        self.lifted |= lifted_now
        if self.lifted and not state.held and not state.success:
            self.flags["dropped"] = True
        near = np.linalg.norm(state.grip[:2] - state.block[:2]) < 0.06
        if near and state.opening < HELD[0] and state.grip[2] < TABLE_Z + 0.03:  # closed on air beside it
            self.flags["missed_grasp"] = True
        flags = {f"failure_{name}": value for name, value in self.flags.items()}
        return {"is_success": state.success, "stage": np.int64(self.stage), **flags}

    def _observation(self, obs: dict) -> dict:
        # the env draws its goal marker only in its own render(): place it so both cameras see the goal
        self.env.unwrapped._render_callback()
        self.front.update_scene(self.data, camera="external_camera_0")
        self.wrist_camera.lookat[:] = mujoco_utils.get_site_xpos(self.model, self.data, "robot0:grip") - (0, 0, 0.03)
        self.wrist.update_scene(self.data, camera=self.wrist_camera)
        proprio = obs["observation"][[0, 1, 2, 9, 10, 20, 21, 22, 23, 24]]  # gripper position, fingers, velocities
        return {
            "image": self.front.render().copy(),
            "wrist_image": self.wrist.render().copy(),
            "proprio": proprio.astype(np.float32),
        }

    def close(self):
        self.front.close()
        self.wrist.close()
        super().close()


# The reward benchmark's kinds but ``up``. ``tool``: the gripper command held at ``value`` (+1 opens: a release too
# early); ``offset``: it closes on air beside the block, opens and tries again.
FAILURES = (
    kf_lab.FailureMode("premature_release", "tool", stage=4, delay=2, value=1.0),
    kf_lab.FailureMode("misjudged_position", "offset", value=0.05),  # the block is 5 cm wide, a finger 2.7 cm
    kf_lab.FailureMode("stall_while_lifting", "stall", stage=3, delay=1),
)


class ScriptedPicker:
    """A Cartesian pick-and-place demonstrator acting from the simulator's state, the current one only, so its
    plan recovers from what its imperfections do (a missed grasp is tried again).

    Args:
        env: a ``FetchCameras``.
        level: ``"expert"``, ``"non_expert"`` or a ``kf_lab.ExpertConfig`` (its noise on the translation only).
        mode: a ``kf_lab.FailureMode`` that takes it off course (not ``up``), or None.
        seed: seed of its imperfections.
    """

    def __init__(self, env: FetchCameras, level="non_expert", mode: kf_lab.FailureMode | None = None, seed: int = 0):
        if mode is not None and mode.kind == "up":
            raise ValueError(f"the Fetch demonstrator has no 'up' failure ({mode.name})")
        self.env, self.mode = env, mode
        self.config = kf_lab.EXPERT_LEVELS[level] if isinstance(level, str) else level
        self.rng = np.random.default_rng(seed)
        self.offset = np.array([mode.value, 0.0, 0.0]) if mode is not None and mode.kind == "offset" else np.zeros(3)
        self.closing, self.pause, self.detour, self.detour_shift = 0, 0, 0, np.zeros(3)
        self.gripper, self.steps_in_stage = 1.0, 0

    def plan(self, state: State) -> tuple[np.ndarray, float]:
        """Where the gripper's centre should go next and the gripper command (+1 open, -1 close)."""
        block = state.block + self.offset  # where it believes the block is
        if state.held:
            self.closing = 0
            if state.block[2] < TABLE_Z + 0.05 and np.linalg.norm(state.block[:2] - state.goal[:2]) > 0.03:
                return np.r_[state.grip[:2], TABLE_Z + 0.1], -1.0  # lift straight up
            return state.goal + state.grip - state.block, -1.0  # carry the block's centre to the goal
        if self.closing:  # closing takes a few steps: hold still meanwhile
            self.closing -= 1
            return state.grip, -1.0
        if state.opening < OPEN:  # closed on air (or not yet opened): open above the block
            return np.r_[block[:2], max(state.grip[2], block[2] + 0.05)], 1.0
        if np.linalg.norm(state.grip[:2] - block[:2]) > 0.01:
            return block + (0, 0, 0.05), 1.0  # above the block
        if state.grip[2] - block[2] > 0.008:
            return block, 1.0  # down around it
        self.closing = 4
        return state.grip, -1.0

    def act(self) -> np.ndarray:
        """The next action: the plan as a proportional move, with the level's imperfections and the failure mode."""
        state, config = self.env.state(), self.config
        target, gripper = self.plan(state)
        if self.detour == 0 and self.rng.random() < config.detour_prob:
            self.detour = int(self.rng.integers(config.detour_steps[0], config.detour_steps[1] + 1))
            self.detour_shift = self.rng.uniform(-config.detour_size, config.detour_size, 3)
        if self.detour:
            self.detour -= 1
            target = target + self.detour_shift
        move = np.clip(config.gain * (target - state.grip) / MOVE, -SPEED, SPEED) + self.rng.normal(0, config.noise, 3)
        if self.pause == 0 and self.rng.random() < config.pause_prob:
            self.pause = int(self.rng.integers(config.pause_steps[0], config.pause_steps[1] + 1))
        if self.pause:
            self.pause -= 1
            move, gripper = np.zeros(3), self.gripper
        self.gripper = gripper
        action = np.r_[np.clip(move, -1.0, 1.0), gripper].astype(np.float32)
        return self._off_course(action)

    def _off_course(self, action: np.ndarray) -> np.ndarray:
        mode = self.mode
        if mode is None or mode.kind == "offset":
            return action
        self.steps_in_stage += self.env.stage == mode.stage
        if self.env.stage >= mode.stage and self.steps_in_stage > mode.delay:
            if mode.kind == "tool":
                action[3] = mode.value
            else:
                action[:3] = 0.0
        return action
