"""Gear assembly: put the held gear's hub onto the central pillar so its teeth mesh with two fixed neighbour gears.

Physics (cheap contact geometry, 33 explicit contact pairs, no other collisions):
- ``base`` (a mocap body = a fixture placed once at reset, never moved afterwards) carries a plate (top at
  z = 1 cm), a capsule pillar of radius 4.0 mm and two neighbour gears at ±4 cm; of each neighbour only the two teeth
  next to the mesh point collide (boxes).
- The held gear: a hexagonal hub of 6 box walls with inscribed radius 4.2 mm (0.4 mm diametral clearance on the
  pillar), 6 box teeth (60° pitch) at a 2 cm radius. Its hub walls collide with the pillar and (3 of them) with the
  plate; its teeth collide with the neighbours' teeth. A misaligned gear stops 8 mm above its seat on the neighbour
  teeth; it only drops in when its yaw is within ≈ ±9° of a mesh phase (every 60°).
- The gear is held by the ``grasp`` weld (see :mod:`sim_tasks.robot`); opening the gripper releases it.

Success: gear seated (bottom within 1.5 mm of the plate top, hub within 1.5 mm of the pillar axis, tilt < 5°) and
meshed (yaw within 10° of a mesh phase). Failures: ``safety_stop`` (F/T force magnitude > 30 N — the paper's main
failure mode), ``released_early`` (gripper opened before the gear is seated), ``timeout``.

Randomized per episode: base position (±3 cm) and yaw (±0.3 rad), EE start offset (±4 cm, 5-8 cm above), gear mesh
phase (±30°), small roll/pitch. Variants: ``default``; ``color`` (unseen colours); ``size`` (gear teeth/neighbours
scaled ×1.15 about the pillar: wider mesh spacing, same hole); ``rotation`` (base yaw up to ±0.8 rad). ``disturb``: a 6-12 N horizontal push on the gear for
0.5-1.2 s, 0-0.5 s after first contact.
"""

from __future__ import annotations

import numpy as np

from sim_tasks import core, robot

PLATE_TOP = 0.01
PILLAR_R = 0.004
HOLE_R = 0.0042  # inscribed radius of the hexagonal hub: 0.4 mm diametral clearance
PILLAR_TOP = 0.044
GEAR_DROP = 0.055  # gear bottom below the tool frame
TOOTH_R = 0.02
N_TEETH = 6
PITCH = 2 * np.pi / N_TEETH
MESH_TOL = np.deg2rad(9.0)  # collision-free mesh window is +-7.5 deg; margin for contact softness
SAFETY_LIMIT = 30.0
GEAR_MASS = 0.04


def _scale(variant: str) -> float:
    return 1.15 if variant == "size" else 1.0


def build_xml(variant: str, image_size: int) -> str:
    s = _scale(variant)
    tr = TOOTH_R * s
    dist = 2 * tr  # neighbour centre distance
    # hub walls: hexagon around the hole
    t = 0.0015
    walls = []
    for k in range(6):
        a = k * np.pi / 3 + np.pi / 6
        c = (HOLE_R + t)
        walls.append(
            f'<geom name="hub{k}" type="box" size="{t} 0.0032 0.005" pos="{c*np.cos(a):.6f} {c*np.sin(a):.6f} 0.005" '
            f'euler="0 0 {a:.6f}" material="object" contype="0" conaffinity="0"/>'
        )
    teeth = []
    for k in range(N_TEETH):
        a = k * PITCH
        teeth.append(
            f'<geom name="tooth{k}" type="box" size="{0.004*s:.5f} {0.003*s:.5f} 0.004" '
            f'pos="{tr*np.cos(a):.6f} {tr*np.sin(a):.6f} 0.005" euler="0 0 {a:.6f}" material="object" '
            'contype="0" conaffinity="0"/>'
        )
    nteeth = []
    nvis = []
    for side, cx in (("r", dist), ("l", -dist)):
        base_a = np.pi if side == "r" else 0.0
        for j, da in enumerate((-PITCH / 2, PITCH / 2)):
            a = base_a + da
            px, py = cx + tr * np.cos(a), tr * np.sin(a)
            nteeth.append(
                f'<geom name="n{side}{j}" type="box" size="{0.004*s:.5f} {0.003*s:.5f} 0.004" '
                f'pos="{px:.6f} {py:.6f} {PLATE_TOP + 0.005}" euler="0 0 {a:.6f}" material="accent" '
                'contype="0" conaffinity="0"/>'
            )
        for k in range(N_TEETH):
            a = base_a + PITCH / 2 + k * PITCH
            if k in (0, N_TEETH - 1):
                continue  # the two colliding teeth above
            nvis.append(
                f'<geom type="box" size="{0.004*s:.5f} {0.003*s:.5f} 0.004" pos="{cx + tr*np.cos(a):.6f} '
                f'{tr*np.sin(a):.6f} {PLATE_TOP + 0.005}" euler="0 0 {a:.6f}" material="accent" contype="0" '
                'conaffinity="0"/>'
            )
        nvis.append(
            f'<geom type="cylinder" size="{0.017*s:.5f} 0.0035" pos="{cx} 0 {PLATE_TOP + 0.005}" material="accent" '
            'contype="0" conaffinity="0"/>'
        )
    plate_half_x = dist + 0.03 * s
    worldbody = f"""
    <body name="base" mocap="true" pos="0 0 0">
      <geom name="plate" type="box" size="{plate_half_x:.4f} 0.035 {PLATE_TOP/2}" pos="0 0 {PLATE_TOP/2}" material="fixture" contype="0" conaffinity="0"/>
      <geom name="pillar" type="capsule" fromto="0 0 {PLATE_TOP} 0 0 {PILLAR_TOP - PILLAR_R}" size="{PILLAR_R}" material="robot" contype="0" conaffinity="0"/>
      {''.join(nteeth)}
      {''.join(nvis)}
    </body>
    <body name="gear" pos="0 0 0.2">
      <freejoint name="gear"/>
      <inertial pos="0 0 0.005" mass="{GEAR_MASS}" diaginertia="6e-6 6e-6 1.2e-5"/>
      <geom type="cylinder" size="{0.017*s:.5f} 0.004" pos="0 0 0.005" material="object" contype="0" conaffinity="0"/>
      {''.join(walls)}
      {''.join(teeth)}
    </body>"""
    # Stiff contacts (time constant 4 ms = 2.4 dt) and low metal-on-metal friction.
    pc = 'solref="0.004 1" friction="0.4 0.4 0.005 0.0001 0.0001"'
    pairs = [f'<pair geom1="hub{k}" geom2="pillar" {pc}/>' for k in range(6)]
    pairs += [f'<pair geom1="hub{k}" geom2="plate" {pc}/>' for k in (0, 2, 4)]
    pairs += [f'<pair geom1="tooth{k}" geom2="n{side}{j}" {pc}/>' for k in range(N_TEETH) for side in "rl"
              for j in range(2)]
    extra = f"""<contact>{''.join(pairs)}</contact>
    <equality><weld name="grasp" body1="tool" body2="gear" relpose="0 0 {-GEAR_DROP} 1 0 0 0" solref="0.004 1" solimp="0.99 0.999 0.001"/></equality>"""
    colors = {}
    if variant == "color":
        colors = {"object": (0.2, 0.3, 0.9), "accent": (0.85, 0.8, 0.1), "fixture": (0.6, 0.2, 0.5)}
    return robot.scene_xml(name="gear", worldbody=worldbody, image_size=image_size, extra=extra, colors=colors)


def sample_init(rng: np.random.Generator, variant: str) -> dict:
    yaw_range = 0.8 if variant == "rotation" else 0.3
    bx, by = rng.uniform(-0.03, 0.03, size=2)
    byaw = rng.uniform(-yaw_range, yaw_range)
    phase = rng.uniform(-np.deg2rad(30), np.deg2rad(30))
    ex, ey = bx + rng.uniform(-0.04, 0.04), by + rng.uniform(-0.04, 0.04)
    ez = PLATE_TOP + GEAR_DROP + rng.uniform(0.05, 0.08) + PILLAR_TOP
    roll, pitch = rng.uniform(-0.04, 0.04, size=2)
    return {
        "ee": np.array([ex, ey, ez, roll, pitch, byaw + phase]),
        "gripper": 0.034,
        "mocap": {"base": (np.array([bx, by, 0.0]), _yaw_quat(byaw))},
        "held": True,
    }


def _yaw_quat(yaw):
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


COS_UPRIGHT = np.cos(np.deg2rad(5.0))  # seated: tilt below 5 deg


def _base(xp, view):
    """The base fixture's x, y, plate top z and yaw [B] each."""
    bpos = view["mocap_pos"][:, 0]
    return bpos[:, 0], bpos[:, 1], bpos[:, 2] + PLATE_TOP, core.quat_to_yaw(xp, view["mocap_quat"][:, 0])


def evaluate(xp, ids: core.ModelIds, view: dict, info: dict, params: dict):
    g = ids.bodies["gear"]
    gpos = view["xpos"][:, g]
    gq = view["xquat"][:, g]
    (bx, by, plate_z, byaw), info = core.fixture(info, lambda: _base(xp, view))
    dz = gpos[:, 2] - plate_z
    dx, dy = gpos[:, 0] - bx, gpos[:, 1] - by
    dxy = xp.sqrt(dx * dx + dy * dy)
    upright = core.quat_up_z(xp, gq) > COS_UPRIGHT
    seated = (dz < 0.0015) & (dxy < 0.0015) & upright
    yaw_err = core.wrap_angle(xp, core.quat_to_yaw(xp, gq) - byaw, PITCH)
    meshed = xp.abs(yaw_err) < MESH_TOL
    success = seated & meshed
    fail = ~(view["held"] | success) * core.FAIL["released_early"]
    return success, fail, info


def privileged(xp, ids, view):
    """Privileged quantities the scripted expert may use (numpy)."""
    g = ids.bodies["gear"]
    byaw = core.quat_to_yaw(xp, view["mocap_quat"][:, 0])
    return {
        "base_pos": view["mocap_pos"][:, 0],
        "base_yaw": byaw,
        "gear_pos": view["xpos"][:, g],
        "gear_yaw": core.quat_to_yaw(xp, view["xquat"][:, g]),
    }


DISTURBANCE = core.Disturbance(kind="push", body="gear", magnitude=(6.0, 12.0), delay=(0.0, 0.5), duration=(0.5, 1.2))

SPEC = core.TaskSpec(
    name="gear",
    instruction="mesh the gear onto the central pillar",  # <= 46 bytes: fits the byte tokenizer (see tests)
    max_episode_steps=300,
    held_body="gear",
    safety_limit=SAFETY_LIMIT,
    build_xml=build_xml,
    sample_init=sample_init,
    evaluate=evaluate,
    variants=core.VARIANTS,
    privileged=privileged,
    disturbance=DISTURBANCE,
)
