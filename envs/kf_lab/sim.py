"""Small MuJoCo helpers shared by the tasks: name look-ups, poses, contacts and weld attachments."""

from __future__ import annotations

import mujoco
import numpy as np


def body_id(model: mujoco.MjModel, name: str) -> int:
    index = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if index < 0:
        raise KeyError(f"no body named {name!r} in the model")
    return index


def geom_ids(model: mujoco.MjModel, prefix: str) -> np.ndarray:
    """Ids of every geom whose name is ``prefix`` or starts with ``prefix + '_'``."""
    ids = []
    for i in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or ""
        if name == prefix or name.startswith(prefix + "_"):
            ids.append(i)
    if not ids:
        raise KeyError(f"no geom named {prefix!r} (or {prefix}_*) in the model")
    return np.asarray(ids)


def free_joint_qpos_address(model: mujoco.MjModel, body: int) -> int:
    joint = model.body_jntadr[body]
    if joint < 0 or int(model.jnt_type[joint]) != int(mujoco.mjtJoint.mjJNT_FREE):
        raise ValueError(f"body {body} has no free joint")
    return int(model.jnt_qposadr[joint])


def set_free_body_pose(model, data, body: int, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    """Places a free body and zeroes its velocity."""
    address = free_joint_qpos_address(model, body)
    data.qpos[address : address + 3] = pos
    data.qpos[address + 3 : address + 7] = quat
    dof = model.jnt_dofadr[model.body_jntadr[body]]
    data.qvel[dof : dof + 6] = 0.0


def tilt(data, body: int) -> float:
    """Angle in radians between a body's z axis and the world's z axis."""
    z_axis = data.xmat[body].reshape(3, 3)[:, 2]
    return float(np.arccos(np.clip(z_axis[2], -1.0, 1.0)))


def in_contact(model, data, geoms_a: np.ndarray, geoms_b: np.ndarray) -> bool:
    """Whether any geom of ``geoms_a`` touches any geom of ``geoms_b`` in the current contact list."""
    if data.ncon == 0:
        return False
    # Boolean look-up tables: ``np.isin`` costs more than a whole physics step on these small arrays.
    in_a = np.zeros(model.ngeom, dtype=bool)
    in_a[geoms_a] = True
    in_b = np.zeros(model.ngeom, dtype=bool)
    in_b[geoms_b] = True
    g1 = data.contact.geom1[: data.ncon]
    g2 = data.contact.geom2[: data.ncon]
    return bool(np.any((in_a[g1] & in_b[g2]) | (in_b[g1] & in_a[g2])))


class Attachment:
    """A weld between the end effector and an object, switched on and off at run time.

    Switching on records the current relative pose, so the object stays where it was in the tool's frame (a grasp
    that does not snap the object). The equality must be declared inactive in the MJCF as
    ``<weld name=NAME body1="ee" body2=OBJECT active="false"/>``.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, name: str):
        self.model, self.data = model, data
        self.eq = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, name)
        if self.eq < 0:
            raise KeyError(f"no equality named {name!r} in the model")
        self.body1 = int(model.eq_obj1id[self.eq])
        self.body2 = int(model.eq_obj2id[self.eq])

    @property
    def active(self) -> bool:
        return bool(self.data.eq_active[self.eq])

    def attach(self) -> None:
        d = self.data
        inverse = np.zeros(4)
        mujoco.mju_negQuat(inverse, d.xquat[self.body1])
        relative_pos = np.zeros(3)
        mujoco.mju_rotVecQuat(relative_pos, d.xpos[self.body2] - d.xpos[self.body1], inverse)
        relative_quat = np.zeros(4)
        mujoco.mju_mulQuat(relative_quat, inverse, d.xquat[self.body2])
        # eq_data layout for a weld: anchor (3), relative position (3), relative quaternion (4), torque scale.
        self.model.eq_data[self.eq, 0:3] = 0.0
        self.model.eq_data[self.eq, 3:6] = relative_pos
        self.model.eq_data[self.eq, 6:10] = relative_quat
        d.eq_active[self.eq] = 1

    def detach(self) -> None:
        self.data.eq_active[self.eq] = 0
