"""Shared robot parts for every scene: a compliant floating end effector, a parallel gripper, a wrist F/T sensor.

Robot model (one implementation for all four tasks):

- ``ee`` body with six joints in series — slides ``ee_x, ee_y, ee_z`` (world axes) then hinges ``ee_yaw`` (z),
  ``ee_pitch`` (y), ``ee_roll`` (x) — so the joint vector *is* the end-effector pose
  ``(x, y, z, roll, pitch, yaw)`` with orientation ``Rz(yaw) Ry(pitch) Rx(roll)``.
- Each joint is driven by a MuJoCo ``position`` actuator (``kp``, ``kv``), i.e. a joint-space == Cartesian
  impedance controller evaluated at the physics rate (no mocap teleporting): contact forces are physical and bounded
  by stiffness × tracking error. The robot bodies use ``gravcomp`` (the real arm's controller compensates gravity);
  a held object is *not* compensated, as on a real robot.
- ``tool`` body (rigidly mounted under ``ee``) carries the ``ft`` site with a ``<force>`` and a ``<torque>`` sensor:
  MuJoCo measures the wrench that ``ee`` exerts on the tool subtree, which includes the tool's (and a welded held
  object's) weight; :func:`sim_tasks.core.compensate_ft` subtracts that static load in software so the sensor
  reports the contact wrench (the environment's wrench *on* the tool, sensor frame).
- Two finger bodies on slide joints with position actuators (the gripper width target is the actuator control).
  Fingers are visual/kinematic only (no collisions): objects are held by a soft ``weld`` equality named ``grasp``
  that is switched off (``eq_active``) once the gripper opens past :data:`RELEASE_WIDTH` — opening releases the
  object for good (it is not re-grasped within an episode).
- A ``wrist`` camera looks down past the fingers; scenes add a fixed ``head`` camera.
"""

from __future__ import annotations

import numpy as np

PHYSICS_DT = 1.0 / 600.0
CONTROL_HZ = 30
SUBSTEPS = 20  # physics steps per 30 Hz control step
SENSOR_EVERY = 3  # one F/T sample every 3 substeps = 200 Hz
MAX_SAMPLES = 7  # ceil(20 / 3)
# Newton solver limits (MuJoCo's defaults are 100 / 50). On the experts' rollouts MuJoCo C needs at most 6 Newton
# iterations and 8 line-search cost evaluations per iteration (experiments/gpu/solver_iterations.py), so these caps
# leave its results as they were. They matter for MJX-JAX: under vmap its line search is a fixed-length scan of
# LS_ITERATIONS steps whose per-step cond becomes a select, so every step runs in every substep whether a world
# needs it or not (50 -> 10 made a frame 2.1x (usb) and 2.5x (gear) faster at 32 worlds on the CPU).
SOLVER_ITERATIONS = 10
LS_ITERATIONS = 10
# MJX-JAX's own line-search cap (MuJoCo C and MJX-Warp keep LS_ITERATIONS). Each of its steps evaluates three
# points (lo/hi Newton steps and the midpoint), and under vmap all steps run in every Newton iteration: at 10 the
# line search was ~40 % of the GPU time of a control step (experiments/results/sim_bench_gpu.md). Replaying the
# experts' actions through contact on all four tasks, caps 4 and 5 give results bit-identical to 10's (no search
# reached its 5th step); 3 moves EE positions by up to 7e-6 m and 2 by up to 1.4e-4 m (experiments/gpu/ls_cap.py,
# experiments/results/ls_cap_cpu.md).
MJX_JAX_LS_ITERATIONS = 4

# Impedance gains: translational 1000 N/m (compliant, like a real Cartesian impedance mode), rotational 20 N m/rad.
KP_POS = 1000.0
KP_ROT = 20.0
EE_MASS = 1.0
EE_INERTIA = 0.004
KV_POS = 2.0 * np.sqrt(KP_POS * EE_MASS)  # critically damped for the moving mass
KV_ROT = 2.0 * np.sqrt(KP_ROT * EE_INERTIA) * 1.5
KP_GRIP = 300.0
KV_GRIP = 10.0
MAX_GRIPPER_WIDTH = 0.08
RELEASE_WIDTH = 0.05  # commanded width above which the grasp weld switches off (only for scenes with a held object)

# Tracking-error clamp of the controller target (a real impedance controller saturates the error so that a blocked
# robot does not wind up). Max quasi-static force = KP_POS * MAX_POS_ERR = 60 N: enough to break things.
MAX_POS_ERR = 0.06
MAX_ROT_ERR = 0.15

# Action limits per 30 Hz step: (dx, dy, dz) m, (droll, dpitch, dyaw) rad, gripper width m (absolute).
ACTION_LOW = np.array([-0.01, -0.01, -0.01, -0.05, -0.05, -0.05, 0.0], np.float32)
ACTION_HIGH = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05, MAX_GRIPPER_WIDTH], np.float32)

EE_JOINTS = ("ee_x", "ee_y", "ee_z", "ee_roll", "ee_pitch", "ee_yaw")  # pose order of state/action
FINGER_JOINTS = ("finger_l", "finger_r")


CAMERAS = ("head", "wrist")  # every scene's cameras, in the order datasets and policies list them


def look_at(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """``xyaxes`` attribute for a camera at ``pos`` looking at ``target`` (same frame)."""
    pos, target, up = (np.asarray(v, float) for v in (pos, target, up))
    f = target - pos
    f /= np.linalg.norm(f)
    x = np.cross(f, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(f, (1.0, 0.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return " ".join(f"{v:.5f}" for v in (*x, *y))


def head_camera(pos=(0.34, 0.0, 0.3), target=(0.0, 0.0, 0.05), fovy=45) -> str:
    return f'<camera name="head" pos="{pos[0]} {pos[1]} {pos[2]}" xyaxes="{look_at(pos, target)}" fovy="{fovy}"/>'


def robot_xml(*, tool_geoms: str = "", ee_pos=(0.0, 0.0, 0.0), finger_len: float = 0.05) -> str:
    """MJCF <body> of the robot (goes into <worldbody>). ``tool_geoms`` adds geoms rigidly fixed to the tool."""
    x, y, z = ee_pos
    fl = finger_len
    return f"""
    <body name="ee" pos="{x} {y} {z}" gravcomp="1">
      <joint name="ee_x" type="slide" axis="1 0 0" damping="0" armature="0"/>
      <joint name="ee_y" type="slide" axis="0 1 0"/>
      <joint name="ee_z" type="slide" axis="0 0 1"/>
      <joint name="ee_yaw" type="hinge" axis="0 0 1"/>
      <joint name="ee_pitch" type="hinge" axis="0 1 0"/>
      <joint name="ee_roll" type="hinge" axis="1 0 0"/>
      <inertial pos="0 0 0.03" mass="{EE_MASS}" diaginertia="{EE_INERTIA} {EE_INERTIA} {EE_INERTIA}"/>
      <geom name="flange" type="cylinder" size="0.03 0.02" pos="0 0 0.04" material="robot" contype="0" conaffinity="0"/>
      <camera name="wrist" pos="0.07 0 0.02" xyaxes="{look_at((0.07, 0, 0.02), (0, 0, -0.09), up=(1, 0, 0))}" fovy="70"/>
      <body name="tool" pos="0 0 0" gravcomp="1">
        <site name="ft" pos="0 0 0" size="0.005"/>
        <inertial pos="0 0 -0.01" mass="0.3" diaginertia="2e-4 2e-4 2e-4"/>
        <geom name="palm" type="box" size="0.015 0.045 0.01" pos="0 0 0.0" material="robot" contype="0" conaffinity="0"/>
        {tool_geoms}
        <body name="finger_l" pos="0 0 -0.01" gravcomp="1">
          <joint name="finger_l" type="slide" axis="0 1 0" range="0 0.04"/>
          <inertial pos="0 0 {-fl/2}" mass="0.02" diaginertia="1e-5 1e-5 1e-5"/>
          <geom type="box" size="0.008 0.004 {fl/2}" pos="0 0.004 {-fl/2}" material="finger" contype="0" conaffinity="0"/>
        </body>
        <body name="finger_r" pos="0 0 -0.01" gravcomp="1">
          <joint name="finger_r" type="slide" axis="0 -1 0" range="0 0.04"/>
          <inertial pos="0 0 {-fl/2}" mass="0.02" diaginertia="1e-5 1e-5 1e-5"/>
          <geom type="box" size="0.008 0.004 {fl/2}" pos="0 -0.004 {-fl/2}" material="finger" contype="0" conaffinity="0"/>
        </body>
      </body>
    </body>"""


def actuators_xml() -> str:
    """Impedance (position) actuators for the six pose joints and the two fingers."""
    rows = []
    for j in ("ee_x", "ee_y", "ee_z"):
        rows.append(f'<position name="a_{j}" joint="{j}" kp="{KP_POS}" kv="{KV_POS:.3f}" ctrlrange="-2 2"/>')
    for j in ("ee_roll", "ee_pitch", "ee_yaw"):
        rows.append(f'<position name="a_{j}" joint="{j}" kp="{KP_ROT}" kv="{KV_ROT:.4f}" ctrlrange="-7 7"/>')
    for j in FINGER_JOINTS:
        rows.append(f'<position name="a_{j}" joint="{j}" kp="{KP_GRIP}" kv="{KV_GRIP}" ctrlrange="0 0.04"/>')
    return "<actuator>" + "\n".join(rows) + "</actuator>"


def sensors_xml() -> str:
    return '<sensor><force name="ft_force" site="ft"/><torque name="ft_torque" site="ft"/></sensor>'


def assets_xml(colors: dict[str, tuple[float, float, float]] | None = None) -> str:
    """Materials shared by all scenes; ``colors`` overrides named material colours (generalization variants)."""
    base = {
        "robot": (0.75, 0.75, 0.78),
        "finger": (0.2, 0.2, 0.22),
        "table": (0.55, 0.42, 0.3),
        "fixture": (0.3, 0.35, 0.45),
        "object": (0.85, 0.35, 0.1),
        "accent": (0.15, 0.6, 0.25),
        "ink": (0.05, 0.05, 0.4),
        "board": (0.95, 0.95, 0.95),
    }
    base.update(colors or {})
    mats = "\n".join(f'<material name="{k}" rgba="{r} {g} {b} 1"/>' for k, (r, g, b) in base.items())
    return f"""<asset>
      <texture name="grid" type="2d" builtin="checker" rgb1="0.45 0.35 0.25" rgb2="0.5 0.4 0.3" width="64" height="64"/>
      <material name="floor" texture="grid" texrepeat="4 4"/>
      {mats}
    </asset>"""


def scene_xml(*, name: str, worldbody: str, image_size: int, extra: str = "", colors=None,
              head_cam: str | None = None,
              tool_geoms: str = "", ee_pos=(0.0, 0.0, 0.0), option_extra: str = "") -> str:
    """Assemble one task MJCF from the shared parts. Physics dt = 1/600 s, implicitfast integrator."""
    return f"""<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{PHYSICS_DT!r}" integrator="implicitfast" cone="pyramidal" iterations="{SOLVER_ITERATIONS}"
          ls_iterations="{LS_ITERATIONS}" {option_extra}>
    <flag warmstart="enable"/>
  </option>
  <visual>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>
  </visual>
  {assets_xml(colors)}
  <worldbody>
    <light pos="0.3 0.3 1.0" dir="-0.3 -0.3 -1" diffuse="0.8 0.8 0.8" castshadow="false"/>
    <light pos="-0.3 -0.2 1.0" dir="0.3 0.2 -1" diffuse="0.4 0.4 0.4" castshadow="false"/>
    <geom name="floor" type="plane" size="0.6 0.6 0.01" material="floor" contype="1" conaffinity="1"/>
    {head_cam or head_camera()}
    {robot_xml(tool_geoms=tool_geoms, ee_pos=ee_pos)}
    {worldbody}
  </worldbody>
  {extra}
  {actuators_xml()}
  {sensors_xml()}
</mujoco>"""
