"""MJCF text for the shared laboratory bench and the two tools.

Everything is built from primitive geometry: MuJoCo's CPU (llvmpipe) renderer is 5-10x slower on meshes, and
robot-model packages download their assets at run time, which this project may not do.

Frames: the table top is the plane z = 0. The end effector (body ``ee``, gravity-compensated as a real arm's
controller would be) is a free body welded to the mocap body ``ee_target``, so a commanded pose is tracked by the
physics and the wrapper needs no per-substep Python. The ``ee`` frame's origin is the tool centre point (TCP): between
the fingertips for the gripper, at the nozzle end for the bare pipette and at the tip end for a pipette that carries a
tip.

Collision geometry is kept simpler than what the cameras see (a petri dish collides as one cylinder, its wall and
agar are visual only): contacts dominate the physics cost, and a ring of boxes resting on the bench makes dozens.

Collision classes (MuJoCo bitmasks: two geoms collide if ``contype`` of one ANDs ``conaffinity`` of the other):
``WORLD`` (1) table and graspable objects, ``TOOL`` (2) fingers and pipette, ``FIXTURE`` (3) objects that both the
tool and graspable objects can hit (dish base, rack, centrifuge, tube walls). Graspable objects do not collide with
the fingers: grasping is a weld that is switched on by the task (see ``sim.Attachment``), which is far cheaper and
more repeatable on a CPU than friction grasps at a 2 ms timestep.
"""

from __future__ import annotations

import math

WORLD = 'contype="1" conaffinity="1"'
TOOL = 'contype="2" conaffinity="2"'
FIXTURE = 'contype="3" conaffinity="3"'
VISUAL = 'contype="0" conaffinity="0"'

TIMESTEP = 0.004
SUBSTEPS = 25  # 25 x 4 ms = 0.1 s: one 10 Hz control step
# numstacks="4" (MuJoCo's default is 16): the scene's cylinders dominate software rendering; 4 stacks make the pixel
# env step 1.2-2.0x faster and move the 64 px images by at most 0.003 grey levels on average
# (benchmarks/render_tessellation.py).
QUALITY = '<quality offsamples="0" shadowsize="0" numstacks="4"/>'

GRIPPER_MAX_HALF_OPENING = 0.056
PIPETTE_TIP_LENGTH = 0.05
PLUNGER_STROKE = 0.02

_GRIPPER = f"""
      <geom name="palm" type="box" pos="0 0 0.075" size="0.065 0.014 0.012" rgba="0.25 0.25 0.28 1" {TOOL} mass="0.3"/>
      <geom name="wrist" type="cylinder" pos="0 0 0.11" size="0.02 0.025" rgba="0.6 0.6 0.65 1" {VISUAL} mass="0.1"/>
      <body name="finger_left" pos="0 0 0" gravcomp="1">
        <joint name="finger_left" type="slide" axis="1 0 0" range="0 {GRIPPER_MAX_HALF_OPENING}" damping="5"/>
        <geom name="finger_left" type="box" pos="0.004 0 0.032" size="0.004 0.011 0.032" rgba="0.85 0.45 0.1 1" {TOOL} mass="0.02"/>
      </body>
      <body name="finger_right" pos="0 0 0" gravcomp="1">
        <joint name="finger_right" type="slide" axis="-1 0 0" range="0 {GRIPPER_MAX_HALF_OPENING}" damping="5"/>
        <geom name="finger_right" type="box" pos="-0.004 0 0.032" size="0.004 0.011 0.032" rgba="0.85 0.45 0.1 1" {TOOL} mass="0.02"/>
      </body>"""

_GRIPPER_ACTUATORS = f"""
    <position name="finger_left" joint="finger_left" kp="300" ctrlrange="0 {GRIPPER_MAX_HALF_OPENING}"/>
    <position name="finger_right" joint="finger_right" kp="300" ctrlrange="0 {GRIPPER_MAX_HALF_OPENING}"/>"""


def _pipette(with_tip: bool) -> str:
    # With a tip the TCP is the tip end, so the whole pipette body sits one tip length higher.
    lift = PIPETTE_TIP_LENGTH if with_tip else 0.0
    tip = (
        f'<geom name="tip" type="cylinder" pos="0 0 {PIPETTE_TIP_LENGTH / 2}" size="0.0018 {PIPETTE_TIP_LENGTH / 2}"'
        f' rgba="0.92 0.92 0.85 0.9" {TOOL} mass="0.002"/>'
        if with_tip
        else ""
    )
    return f"""
      {tip}
      <geom name="nozzle" type="cylinder" pos="0 0 {lift + 0.015}" size="0.0025 0.015" rgba="0.75 0.75 0.8 1" {TOOL} mass="0.01"/>
      <geom name="barrel" type="cylinder" pos="0 0 {lift + 0.075}" size="0.011 0.045" rgba="0.2 0.45 0.8 1" {TOOL} mass="0.2"/>
      <body name="plunger" pos="0 0 {lift + 0.13}" gravcomp="1">
        <joint name="plunger" type="slide" axis="0 0 -1" range="0 {PLUNGER_STROKE}" damping="2"/>
        <geom name="plunger" type="cylinder" size="0.006 0.012" rgba="0.9 0.2 0.2 1" {VISUAL} mass="0.01"/>
      </body>"""


_PIPETTE_ACTUATORS = f"""
    <position name="plunger" joint="plunger" kp="200" ctrlrange="0 {PLUNGER_STROKE}"/>"""

TOOLS = ("gripper", "pipette", "pipette_with_tip")


def tool_xml(tool: str) -> tuple[str, str]:
    """Returns the (geometry, actuators) MJCF of a tool mounted on the ``ee`` body."""
    if tool == "gripper":
        return _GRIPPER, _GRIPPER_ACTUATORS
    if tool in ("pipette", "pipette_with_tip"):
        return _pipette(tool == "pipette_with_tip"), _PIPETTE_ACTUATORS
    raise ValueError(f"unknown tool {tool!r}; expected one of {TOOLS}")


def ring(
    name: str, pos, inner_radius: float, thickness: float, height: float, rgba: str, classes: str, segments: int = 12
) -> str:
    """A hollow cylinder (tube wall, slot, rim) as a ring of thin boxes, centred at ``pos`` (its base centre)."""
    x0, y0, z0 = pos
    radius = inner_radius + thickness / 2
    half_chord = radius * math.tan(math.pi / segments) + thickness / 2
    geoms = []
    for i in range(segments):
        angle = 2 * math.pi * i / segments
        geoms.append(
            f'<geom name="{name}_{i}" type="box" pos="{x0 + radius * math.cos(angle):.5f} '
            f'{y0 + radius * math.sin(angle):.5f} {z0 + height / 2:.5f}" size="{thickness / 2:.5f} '
            f'{half_chord:.5f} {height / 2:.5f}" euler="0 0 {angle:.5f}" rgba="{rgba}" {classes}/>'
        )
    return "\n".join(geoms)


def scene_xml(tool: str, objects: str, equalities: str = "", home=(0.0, -0.05, 0.2), offscreen=(256, 256)) -> str:
    """The full model: bench, lights, cameras, the tool on a mocap-welded end effector, and the task's objects.

    Args:
        tool: one of ``TOOLS``.
        objects: MJCF bodies and geoms placed in the world body.
        equalities: extra MJCF equality constraints (e.g. the task's inactive attachment welds).
        home: initial TCP position.
        offscreen: (width, height) of the offscreen framebuffer; must cover the largest camera image.
    """
    geometry, actuators = tool_xml(tool)
    hx, hy, hz = home
    width, height = offscreen
    return f"""
<mujoco model="kf_lab">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast"/>
  <visual>
    {QUALITY}
    <global offwidth="{width}" offheight="{height}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
  </visual>
  <default>
    <geom friction="1 0.005 0.0001" condim="3"/>
  </default>
  <asset>
    <texture name="bench" type="2d" builtin="checker" rgb1="0.78 0.8 0.82" rgb2="0.72 0.74 0.76" width="64" height="64"/>
    <material name="bench" texture="bench" texrepeat="6 6"/>
  </asset>
  <worldbody>
    <light name="key" pos="0.3 -0.4 0.9" dir="-0.3 0.4 -0.9" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="table" type="plane" size="0.45 0.35 0.01" material="bench" {WORLD}/>
    <camera name="front" pos="0.03 -0.42 0.3" xyaxes="1 0 0 0 0.506 0.862" fovy="45"/>
    <body name="ee_target" mocap="true" pos="{hx} {hy} {hz}"/>
    <body name="ee" pos="{hx} {hy} {hz}" gravcomp="1">
      <freejoint name="ee"/>
      <site name="tcp" size="0.002" rgba="1 0 0 0"/>
      <camera name="wrist" pos="0 -0.09 0.1" xyaxes="1 0 0 0 0.8 0.6" fovy="75"/>
{geometry}
    </body>
{objects}
  </worldbody>
  <equality>
    <weld name="ee_mocap" body1="ee_target" body2="ee" solref="0.01 1"/>
{equalities}
  </equality>
  <actuator>{actuators}
  </actuator>
</mujoco>
"""
