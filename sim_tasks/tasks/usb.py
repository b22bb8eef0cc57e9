"""USB insertion: insert the held plug into a port whose position and yaw (±30°) are randomized.

Physics: the port is a mocap fixture (placed at reset) with a rectangular slot made of 4 box walls and a floor box;
the plug is a 12 × 4.5 mm box (USB-A size) held by the ``grasp`` weld, with 0.4 mm diametral clearance (0.2 mm per
side) in the slot and a 12 mm insertion depth. Only plug–wall/floor pairs collide (5 explicit pairs).

Success: plug inserted to full depth (plug tip within 0.8 mm of the slot floor, inside the slot). Failures:
``released_early`` (gripper opened before full insertion — the plug drops), ``timeout``. No safety stop.

Randomized: port position (±3 cm) and yaw (±30°), EE start offset (±4 cm, 4-7 cm above), small roll/pitch.
Variants: ``default``; ``color`` (unseen colours); ``size`` (plug and slot ×1.25, same clearance);
``rotation`` (port yaw up to ±50°). ``disturb``: a 4-8 N horizontal push on the plug for 0.5-1.5 s,
0.1-0.8 s after first contact.
"""

from __future__ import annotations

import numpy as np

from sim_tasks import core, robot

PORT_TOP = 0.03  # height of the slot opening above the table
DEPTH = 0.012
CLEAR = 0.0002  # per side
PLUG_HALF = (0.006, 0.00225, 0.0085)  # plug box half sizes (x, y, z): 17 mm long
PLUG_DROP = 0.06  # plug centre below the tool frame
FULL_DEPTH_TOL = 0.0008


def _scale(variant):
    return 1.25 if variant == "size" else 1.0


def plug_half(variant):
    s = _scale(variant)
    return PLUG_HALF[0] * s, PLUG_HALF[1] * s, PLUG_HALF[2]


def build_xml(variant: str, image_size: int) -> str:
    px, py, pz = plug_half(variant)
    ix, iy = px + CLEAR, py + CLEAR  # slot inner half sizes
    t = 0.004
    zc = PORT_TOP - DEPTH / 2
    walls = [
        ("wall_yp", (ix + 2 * t, t, DEPTH / 2), (0, iy + t, zc)),
        ("wall_yn", (ix + 2 * t, t, DEPTH / 2), (0, -iy - t, zc)),
        ("wall_xp", (t, iy, DEPTH / 2), (ix + t, 0, zc)),
        ("wall_xn", (t, iy, DEPTH / 2), (-ix - t, 0, zc)),
        ("slot_floor", (ix + 2 * t, iy + 2 * t, 0.002), (0, 0, PORT_TOP - DEPTH - 0.002)),
    ]
    wall_xml = "".join(
        f'<geom name="{n}" type="box" size="{s[0]:.6f} {s[1]:.6f} {s[2]:.6f}" pos="{p[0]:.6f} {p[1]:.6f} {p[2]:.6f}" '
        f'material="fixture" contype="0" conaffinity="0"/>' for n, s, p in walls)
    housing_h = (PORT_TOP - DEPTH - 0.004) / 2
    worldbody = f"""
    <body name="port" mocap="true" pos="0 0 0">
      {wall_xml}
      <geom type="box" size="{ix + 2*t + 0.01:.5f} {iy + 2*t + 0.01:.5f} {housing_h:.5f}" pos="0 0 {housing_h:.5f}" material="accent" contype="0" conaffinity="0"/>
    </body>
    <body name="plug" pos="0 0 0.2">
      <freejoint name="plug"/>
      <inertial pos="0 0 0" mass="0.02" diaginertia="2e-6 2e-6 2e-6"/>
      <geom name="plug" type="box" size="{px:.6f} {py:.6f} {pz:.6f}" material="robot" contype="0" conaffinity="0"/>
      <geom type="box" size="{px*1.4:.5f} {py*1.8:.5f} 0.012" pos="0 0 {pz + 0.012:.5f}" material="object" contype="0" conaffinity="0"/>
    </body>"""
    pc = 'solref="0.004 1" friction="0.3 0.3 0.005 0.0001 0.0001"'
    pairs = "".join(f'<pair geom1="plug" geom2="{n}" {pc}/>' for n, _, _ in walls)
    extra = f"""<contact>{pairs}</contact>
    <equality><weld name="grasp" body1="tool" body2="plug" relpose="0 0 {-PLUG_DROP} 1 0 0 0" solref="0.004 1" solimp="0.99 0.999 0.001"/></equality>"""
    colors = {}
    if variant == "color":
        colors = {"object": (0.1, 0.5, 0.8), "accent": (0.8, 0.75, 0.2), "fixture": (0.25, 0.25, 0.25)}
    return robot.scene_xml(name="usb", worldbody=worldbody, image_size=image_size, extra=extra, colors=colors)


def _yaw_quat(yaw):
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def sample_init(rng: np.random.Generator, variant: str) -> dict:
    ymax = np.deg2rad(50 if variant == "rotation" else 30)
    bx, by = rng.uniform(-0.03, 0.03, size=2)
    yaw = rng.uniform(-ymax, ymax)
    ex, ey = bx + rng.uniform(-0.04, 0.04), by + rng.uniform(-0.04, 0.04)
    ez = PORT_TOP + PLUG_DROP + PLUG_HALF[2] + rng.uniform(0.04, 0.07)
    roll, pitch = rng.uniform(-0.03, 0.03, size=2)
    return {
        "ee": np.array([ex, ey, ez, roll, pitch, rng.uniform(-0.3, 0.3)]),
        "gripper": 0.02,
        "mocap": {"port": (np.array([bx, by, 0.0]), _yaw_quat(yaw))},
        "held": True,
    }


def _port(xp, view):
    """The port fixture's position [B, 3] and the cosine and sine of its yaw [B]."""
    yaw = core.quat_to_yaw(xp, view["mocap_quat"][:, 0])
    return view["mocap_pos"][:, 0], xp.cos(yaw), xp.sin(yaw)


def _plug_tip_xyz(xp, ids, view, port=None, variant_half_z=PLUG_HALF[2]):
    """Plug tip position in the port frame as three [B] arrays (x, y, z)."""
    p = view["xpos"][:, ids.bodies["plug"]]
    bpos, c, s = port if port is not None else _port(xp, view)
    d = p - bpos
    d0, d1 = d[:, 0], d[:, 1]
    return c * d0 + s * d1, c * d1 - s * d0, d[:, 2] - variant_half_z


def _plug_tip_local(xp, ids, view, variant_half_z=PLUG_HALF[2]):
    """Plug tip position expressed in the port frame [B, 3]."""
    return xp.stack(_plug_tip_xyz(xp, ids, view, variant_half_z=variant_half_z), axis=-1)


def evaluate(xp, ids: core.ModelIds, view: dict, info: dict, params: dict):
    port, info = core.fixture(info, lambda: _port(xp, view))
    tx, ty, tz = _plug_tip_xyz(xp, ids, view, port)
    inside = (xp.abs(tx) < 0.002) & (xp.abs(ty) < 0.002)
    full = tz < PORT_TOP - DEPTH + FULL_DEPTH_TOL
    success = inside & full
    fail = ~(view["held"] | success) * core.FAIL["released_early"]
    return success, fail, info


def privileged(xp, ids, view):
    return {
        "port_pos": view["mocap_pos"][:, 0],
        "port_yaw": core.quat_to_yaw(xp, view["mocap_quat"][:, 0]),
        "plug_pos": view["xpos"][:, ids.bodies["plug"]],
        "plug_yaw": core.quat_to_yaw(xp, view["xquat"][:, ids.bodies["plug"]]),
        "tip_local": _plug_tip_local(xp, ids, view),
    }


DISTURBANCE = core.Disturbance(kind="push", body="plug", magnitude=(4.0, 8.0), delay=(0.1, 0.8), duration=(0.5, 1.5))

SPEC = core.TaskSpec(
    name="usb",
    instruction="insert the usb plug fully into the port",
    max_episode_steps=300,
    held_body="plug",
    safety_limit=None,
    build_xml=build_xml,
    sample_init=sample_init,
    evaluate=evaluate,
    variants=core.VARIANTS,
    privileged=privileged,
    disturbance=DISTURBANCE,
)
