"""Box flipping: tip a flat-lying box upright by pushing its back face (pivoting over its front bottom edge).

Physics: a free 10 × 7 × 4 cm, 120 g box lies flat; its front (+x, box frame) bottom edge touches a 0.8 mm lip
(a mocap fixture placed at reset) that keeps it from sliding, so a push on the back face above the pivot tips it
over the front edge (the lip is low enough that the end face lands flat once upright; a light rotational damping
on the box models cardboard's energy loss, so an upright box stops rocking). The tool carries a capsule pusher pad (the closed fingertips) that collides only with the box.
Contacts (4 explicit pairs): box–floor, box–lip, pusher–box, box–lip-top.

Success: upright and stable — tilt within 80-100°, box speed < 2 cm/s and < 0.3 rad/s, robot not touching it
(F/T force < 1 N). Failures: ``damage`` (F/T force above 25 N: crushed cardboard), ``slipped`` (the box fell back
after rising > 20°, or slid > 2.5 cm away from the lip), ``dropped`` (tipped over past 115°), ``timeout``.

Randomized: lip/box position (±3 cm) and yaw (±0.3 rad), EE start pose. Variants: ``default``, ``color``,
``size`` (box 12 × 8 × 4.8 cm, 170 g), ``rotation`` (yaw up to ±0.8 rad). ``disturb``: a 3-6 N push on the
box back toward the pusher (±0.5 rad) for 0.2-0.5 s, 0.1-0.8 s after first contact (> 1.5 N).
"""

from __future__ import annotations

import numpy as np

from sim_tasks import core, robot

LIP_H = 0.0008
DAMAGE_LIMIT = 25.0
PUSHER_Z = -0.065  # pusher capsule centre in the tool frame
PUSHER_R = 0.006


def box_half(variant):
    return (0.06, 0.04, 0.024) if variant == "size" else (0.05, 0.035, 0.02)


def build_xml(variant: str, image_size: int) -> str:
    hx, hy, hz = box_half(variant)
    mass = 0.17 if variant == "size" else 0.12
    worldbody = f"""
    <body name="lip" mocap="true" pos="0 0 0">
      <geom name="lip" type="box" size="0.002 {hy + 0.02} {LIP_H/2}" pos="0.002 0 {LIP_H/2}" material="fixture" contype="0" conaffinity="0"/>
    </body>
    <body name="box" pos="{-hx} 0 {hz}">
      <joint name="box" type="free" damping="0.001"/>
      <inertial pos="0 0 0" mass="{mass}" diaginertia="{mass*(hy*hy+hz*hz)/3:.3e} {mass*(hx*hx+hz*hz)/3:.3e} {mass*(hx*hx+hy*hy)/3:.3e}"/>
      <geom name="box" type="box" size="{hx} {hy} {hz}" material="object" contype="0" conaffinity="0"/>
      <geom type="box" size="{hx*0.6:.4f} {hy*0.15:.4f} 0.0005" pos="0 0 {hz}" material="accent" contype="0" conaffinity="0"/>
    </body>"""
    tool_geoms = (f'<geom name="pusher" type="capsule" fromto="0 -0.018 {PUSHER_Z} 0 0.018 {PUSHER_Z}" '
                  f'size="{PUSHER_R}" material="finger" contype="0" conaffinity="0"/>')
    pc = 'solref="0.004 1"'
    pairs = (f'<pair geom1="box" geom2="floor" friction="0.8 0.8 0.005 0.0001 0.0001" {pc}/>'
             f'<pair geom1="box" geom2="lip" friction="0.8 0.8 0.005 0.0001 0.0001" {pc}/>'
             f'<pair geom1="pusher" geom2="box" friction="0.9 0.9 0.005 0.0001 0.0001" {pc}/>')
    extra = f"<contact>{pairs}</contact>"
    colors = {"object": (0.72, 0.55, 0.35)}
    if variant == "color":
        colors = {"object": (0.3, 0.55, 0.75), "accent": (0.9, 0.2, 0.2), "fixture": (0.2, 0.2, 0.2)}
    return robot.scene_xml(name="box", worldbody=worldbody, image_size=image_size, extra=extra, colors=colors,
                           tool_geoms=tool_geoms)


def _yaw_quat(yaw):
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def sample_init(rng: np.random.Generator, variant: str) -> dict:
    hx, hy, hz = box_half(variant)
    ymax = 0.8 if variant == "rotation" else 0.3
    px, py = rng.uniform(0.02, 0.06), rng.uniform(-0.03, 0.03)
    yaw = rng.uniform(-ymax, ymax)
    c, s = np.cos(yaw), np.sin(yaw)
    box_c = np.array([px - c * (hx + 0.0002), py - s * (hx + 0.0002), hz])
    ex, ey = box_c[0] + rng.uniform(-0.05, 0.0), box_c[1] + rng.uniform(-0.04, 0.04)
    return {
        "ee": np.array([ex, ey, rng.uniform(0.14, 0.18), 0.0, 0.0, yaw + rng.uniform(-0.2, 0.2)]),
        "gripper": 0.0,
        "mocap": {"lip": (np.array([px, py, 0.0]), _yaw_quat(yaw))},
        "free": {"box": (box_c, _yaw_quat(yaw))},
        "held": False,
    }


def box_tilt(xp, q):
    """Rotation of the box about its pivot axis: 0 flat, pi/2 upright (from the body z axis' world z component)."""
    up = xp.minimum(xp.maximum(core.quat_up_z(xp, q), -1.0), 1.0)  # = clip to [-1, 1]
    return xp.arccos(up)


def init_info(xp, b, params):
    return {"max_tilt": xp.zeros(b)}


_UP_LO, _UP_HI = np.deg2rad(80), np.deg2rad(100)  # upright window
_RISEN, _FALLEN, _DROPPED = np.deg2rad(20), np.deg2rad(60), np.deg2rad(115)


def evaluate(xp, ids: core.ModelIds, view: dict, info: dict, params: dict):
    bid = ids.bodies["box"]
    q = view["xquat"][:, bid]
    tilt = box_tilt(xp, q)
    max_tilt = xp.maximum(info["max_tilt"], tilt)
    adr = ids.free_dof["box"]
    sq = view["qvel"][:, adr : adr + 6] ** 2  # free joint: linear then angular velocity
    speed = xp.sqrt(sq[:, 0] + sq[:, 1] + sq[:, 2])
    spin = xp.sqrt(sq[:, 3] + sq[:, 4] + sq[:, 5])
    still = (speed < 0.02) & (spin < 0.3)
    touching = view["frame_force"] > 1.0
    upright = (tilt > _UP_LO) & (tilt < _UP_HI)
    success = upright & still & ~touching
    bpos = view["xpos"][:, bid]
    (lx, ly), info = core.fixture(info, lambda: (view["mocap_pos"][:, 0, 0], view["mocap_pos"][:, 0, 1]))  # lip
    dx, dy = bpos[:, 0] - lx, bpos[:, 1] - ly
    dist = xp.sqrt(dx * dx + dy * dy)
    fell_back = (max_tilt > _RISEN) & (tilt < max_tilt - _RISEN) & (tilt < _FALLEN)
    slid = dist > params["slide_limit"]
    fail = xp.where(view["frame_peak"] > DAMAGE_LIMIT, core.FAIL["damage"],
                    xp.where(tilt > _DROPPED, core.FAIL["dropped"], (fell_back | slid) * core.FAIL["slipped"]))
    return success, fail, {**info, "max_tilt": max_tilt}


def params(variant):
    hx = box_half(variant)[0]
    return {"slide_limit": hx + 0.025 + 0.01}


def privileged(xp, ids, view):
    bid = ids.bodies["box"]
    return {
        "lip_pos": view["mocap_pos"][:, 0],
        "lip_yaw": core.quat_to_yaw(xp, view["mocap_quat"][:, 0]),
        "box_pos": view["xpos"][:, bid],
        "box_tilt": box_tilt(xp, view["xquat"][:, bid]),
    }


DISTURBANCE = core.Disturbance(kind="push", body="box", magnitude=(3.0, 6.0), delay=(0.1, 0.8), duration=(0.2, 0.5),
                               heading=(np.pi - 0.5, np.pi + 0.5), frame="lip", contact_force=1.5)

SPEC = core.TaskSpec(
    name="box",
    instruction="flip the box upright by pushing it",
    max_episode_steps=300,
    held_body=None,
    safety_limit=None,
    build_xml=build_xml,
    sample_init=sample_init,
    evaluate=evaluate,
    init_info=init_info,
    variants=core.VARIANTS,
    params=params,
    privileged=privileged,
    disturbance=DISTURBANCE,
)
