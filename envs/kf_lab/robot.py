"""The simulated robot: how an action moves the end effector and the tool, and what proprioception reads back.

This is the robot-interface half of an environment; the task half (scene, stages, success) lives in
``kf_lab.tasks``. A hardware environment replaces this class and keeps ``conventions`` unchanged.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from .conventions import ActionScale, Workspace
from .scene import GRIPPER_MAX_HALF_OPENING, PLUNGER_STROKE, SUBSTEPS
from .sim import body_id, set_free_body_pose


# Scalar ``math`` rather than numpy: on 4-vectors numpy's per-call overhead costs more than the arithmetic, and these
# run every step.
def quat_to_rpy(quat) -> np.ndarray:
    """(w, x, y, z) quaternion to roll, pitch, yaw (extrinsic x-y-z)."""
    w, x, y, z = (float(v) for v in quat)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(min(max(2 * (w * y - z * x), -1.0), 1.0))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def rpy_to_quat(rpy) -> np.ndarray:
    """Roll, pitch, yaw (extrinsic x-y-z) to a (w, x, y, z) quaternion."""
    roll, pitch, yaw = (float(v) / 2 for v in rpy)
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


class SimRobot:
    """A floating end effector driven through a mocap weld, with a gripper or a pipette.

    Args:
        model: the compiled scene.
        data: its data.
        tool: ``"gripper"``, ``"pipette"`` or ``"pipette_with_tip"``.
        scale: action scaling.
        workspace: bounds for the commanded pose.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, tool: str, scale: ActionScale, workspace: Workspace):
        self.model, self.data, self.tool = model, data, tool
        self.scale, self.workspace = scale, workspace
        self.ee = body_id(model, "ee")
        self.low, self.high = np.asarray(workspace.low), np.asarray(workspace.high)
        self.target_pos = np.zeros(3)
        self.target_rpy = np.zeros(3)
        self.tool_command = 0.0  # gripper: target closure in [0, 1]; pipette: plunger target in [0, 1]
        self.previous_tool_state = 0.0
        self._closure_limit: float | None = None
        joints = ("finger_left", "finger_right") if tool == "gripper" else ("plunger",)
        self._tool_qpos = [int(model.jnt_qposadr[model.joint(name).id]) for name in joints]

    @property
    def is_gripper(self) -> bool:
        return self.tool == "gripper"

    def reset(self, home) -> None:
        """Puts the end effector at ``home`` (TCP position, tool down), tool open / plunger released."""
        self.target_pos = np.clip(np.asarray(home, dtype=np.float64), self.low, self.high)
        self.target_rpy = np.zeros(3)
        self.tool_command = 0.0
        self.data.mocap_pos[0] = self.target_pos
        self.data.mocap_quat[0] = (1.0, 0.0, 0.0, 0.0)
        set_free_body_pose(self.model, self.data, self.ee, self.target_pos)
        self._closure_limit = None
        self.data.qpos[self._tool_qpos] = GRIPPER_MAX_HALF_OPENING if self.is_gripper else 0.0
        self._write_tool_control()
        self.previous_tool_state = self.tool_state

    def apply(self, action: np.ndarray) -> None:
        """Turns a validated, clipped action into the mocap target and tool control (see ``conventions``)."""
        self.previous_tool_state = self.tool_state
        self.target_pos = np.minimum(
            np.maximum(self.target_pos + action[:3] * self.scale.translation, self.low), self.high
        )
        rpy = self.target_rpy + action[3:6] * self.scale.rotation
        tilt = self.workspace.max_tilt
        rpy[0] = min(max(rpy[0], -tilt), tilt)
        rpy[1] = min(max(rpy[1], -tilt), tilt)
        rpy[2] = (rpy[2] + np.pi) % (2 * np.pi) - np.pi
        self.target_rpy = rpy
        if self.is_gripper:
            self.tool_command = (float(action[6]) + 1.0) / 2.0
        else:
            self.tool_command = min(max(self.tool_command + float(action[6]) * self.scale.plunger, 0.0), 1.0)
        self.data.mocap_pos[0] = self.target_pos
        self.data.mocap_quat[0] = rpy_to_quat(self.target_rpy)
        self._write_tool_control()

    def set_tool_limit(self, closure: float | None) -> None:
        """Stops the fingers at ``closure`` (the held object's width) so they do not pass through it."""
        self._closure_limit = closure
        self._write_tool_control()

    def _write_tool_control(self) -> None:
        if self.is_gripper:
            closure = self.tool_command if self._closure_limit is None else min(self.tool_command, self._closure_limit)
            half_opening = (1.0 - closure) * GRIPPER_MAX_HALF_OPENING
            self.data.ctrl[0] = half_opening
            self.data.ctrl[1] = half_opening
        else:
            self.data.ctrl[0] = self.tool_command * PLUNGER_STROKE

    def step_physics(self) -> None:
        mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)

    @property
    def tcp_pos(self) -> np.ndarray:
        return self.data.xpos[self.ee].copy()

    @property
    def tool_state(self) -> float:
        """Gripper: closure in [0, 1] measured from the fingers. Pipette: plunger position in [0, 1]."""
        position = float(self.data.qpos[self._tool_qpos[0]])
        state = 1.0 - position / GRIPPER_MAX_HALF_OPENING if self.is_gripper else position / PLUNGER_STROKE
        return min(max(state, 0.0), 1.0)  # plain floats: np.clip on a scalar costs microseconds per call

    def proprioception(self) -> np.ndarray:
        """End-effector position, roll-pitch-yaw and tool state, as ``conventions`` defines them."""
        state = np.empty(7, dtype=np.float32)
        state[:3] = self.data.xpos[self.ee]
        state[3:6] = quat_to_rpy(self.data.xquat[self.ee])
        state[6] = self.tool_state
        return state
