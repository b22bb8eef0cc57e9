"""Board wiping: erase the marker ink on a board with the held eraser, pressing with a force inside a band.

Physics: the board is a mocap fixture (a 18 × 12 cm box, top at 1 cm) placed at reset; the eraser (5 × 3 × 2 cm)
is held by the ``grasp`` weld; one explicit contact pair (eraser–board, friction 0.5).

Ink: a grid of 8 × 5 cells (1.25 cm) on the board; each episode inks a random subset (a random blob of >= 60 % of
the cells). A cell is erased when, in one control step, its centre lies under the eraser's footprint, the eraser
is in contact with the board (bottom within 1.5 mm of the board top) and the F/T normal force is inside the band
[3, 15] N (too light does not erase, pressing harder than 15 N smears rather than erases). Erased cells disappear in
the images (per-world geom colours are applied just before each world is rendered).

Success: >= 90 % of the inked cells erased. Failures: ``released_early`` (the eraser was dropped), ``timeout``.
Variants: ``default``; ``color`` (unseen ink/board colours); ``size`` (larger 10 × 8 ink grid, 1 cm cells);
``rotation`` (board yaw up to ±0.9 rad). ``disturb``: the board's height steps by ±5-10 mm (ramped over
0.2 s, kept to the end) 0.2-1.2 s after first contact; the erase rule reads the board's current height.
"""

from __future__ import annotations

import numpy as np

from sim_tasks import core, robot

BOARD_TOP = 0.01
BOARD_HALF = (0.09, 0.06, 0.005)
ERASER_HALF = (0.015, 0.025, 0.01)  # long side along the tool y axis
ERASER_DROP = 0.065
BAND = (3.0, 15.0)
SUCCESS_FRACTION = 0.9


def grid(variant: str):
    nx, ny, cell = (10, 8, 0.01) if variant == "size" else (8, 5, 0.0125)
    xs = (np.arange(nx) - (nx - 1) / 2) * cell
    ys = (np.arange(ny) - (ny - 1) / 2) * cell
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], -1), cell, (nx, ny)


def params(variant: str) -> dict:
    centers, cell, shape = grid(variant)
    # cells_x / cells_y: [1, n] cell centre coordinates (precomputed for evaluate, which runs every control step)
    return {"cells": centers, "cell": cell, "grid_shape": shape, "cells_x": centers[None, :, 0].copy(),
            "cells_y": centers[None, :, 1].copy()}


def build_xml(variant: str, image_size: int) -> str:
    centers, cell, _ = grid(variant)
    bx, by, bz = BOARD_HALF
    ink_rgb = "0.7 0.05 0.05" if variant == "color" else "0.05 0.05 0.4"
    # plain geom rgba (no material) so the renderer can hide erased cells per world via geom_rgba alpha
    ink = "".join(
        f'<geom name="ink{k}" type="box" size="{cell/2*0.96:.5f} {cell/2*0.96:.5f} 0.0004" '
        f'pos="{c[0]:.5f} {c[1]:.5f} {BOARD_TOP + 0.0004:.5f}" rgba="{ink_rgb} 1" contype="0" conaffinity="0"/>'
        for k, c in enumerate(centers))
    ex, ey, ez = ERASER_HALF
    worldbody = f"""
    <body name="board" mocap="true" pos="0 0 0">
      <geom name="board" type="box" size="{bx} {by} {bz}" pos="0 0 {BOARD_TOP - bz}" material="board" contype="0" conaffinity="0"/>
      <geom type="box" size="{bx + 0.005} {by + 0.005} {bz * 0.8}" pos="0 0 {BOARD_TOP - bz - 0.001}" material="fixture" contype="0" conaffinity="0"/>
      {ink}
    </body>
    <body name="eraser" pos="0 0 0.2">
      <freejoint name="eraser"/>
      <inertial pos="0 0 0" mass="0.03" diaginertia="5e-6 5e-6 5e-6"/>
      <geom name="eraser" type="box" size="{ex} {ey} {ez}" material="object" contype="0" conaffinity="0"/>
      <geom type="box" size="{ex * 1.02:.4f} {ey * 1.02:.4f} 0.004" pos="0 0 {ez + 0.003}" material="accent" contype="0" conaffinity="0"/>
    </body>"""
    pc = 'solref="0.01 1" friction="0.5 0.5 0.005 0.0001 0.0001"'  # soft rubber eraser: 10 ms contact time
    extra = f"""<contact><pair geom1="eraser" geom2="board" {pc}/></contact>
    <equality><weld name="grasp" body1="tool" body2="eraser" relpose="0 0 {-ERASER_DROP} 1 0 0 0" solref="0.004 1" solimp="0.99 0.999 0.001"/></equality>"""
    colors = {"object": (0.95, 0.85, 0.3), "accent": (0.2, 0.3, 0.7)}
    if variant == "color":
        colors = {"object": (0.9, 0.4, 0.6), "accent": (0.1, 0.6, 0.4), "ink": (0.7, 0.05, 0.05), "board": (0.85, 0.9, 0.8)}
    return robot.scene_xml(name="wipe", worldbody=worldbody, image_size=image_size, extra=extra, colors=colors)


def _yaw_quat(yaw):
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def sample_init(rng: np.random.Generator, variant: str) -> dict:
    centers, cell, (nx, ny) = grid(variant)
    ymax = 0.9 if variant == "rotation" else 0.3
    bx, by = rng.uniform(-0.03, 0.03, size=2)
    yaw = rng.uniform(-ymax, ymax)
    # random ink blob: cells within a random ellipse, at least 60 % of the grid
    while True:
        cx, cy = rng.uniform(-0.3, 0.3) * nx * cell / 2, rng.uniform(-0.3, 0.3) * ny * cell / 2
        rx, ry = rng.uniform(0.5, 0.9) * nx * cell, rng.uniform(0.5, 0.9) * ny * cell
        inked = (((centers[:, 0] - cx) / rx) ** 2 + ((centers[:, 1] - cy) / ry) ** 2) < 1.0
        inked &= rng.uniform(size=len(centers)) > 0.05
        if inked.mean() >= 0.6:
            break
    ex, ey = bx + rng.uniform(-0.04, 0.04), by + rng.uniform(-0.04, 0.04)
    ez = BOARD_TOP + ERASER_DROP + ERASER_HALF[2] + rng.uniform(0.04, 0.07)
    return {
        "ee": np.array([ex, ey, ez, *rng.uniform(-0.03, 0.03, size=2), yaw + rng.uniform(-0.3, 0.3)]),
        "gripper": 0.03,
        "mocap": {"board": (np.array([bx, by, 0.0]), _yaw_quat(yaw))},
        "held": True,
        "info": {"inked": inked},
    }


def init_info(xp, b, params):
    n = len(params["cells"])
    return {"erased": xp.zeros((b, n), bool), "inked": xp.ones((b, n), bool)}


def _board(xp, view):
    """The board fixture's position [B, 3], yaw and the yaw's cosine and sine [B]."""
    byaw = core.quat_to_yaw(xp, view["mocap_quat"][:, 0])
    return view["mocap_pos"][:, 0], byaw, xp.cos(byaw), xp.sin(byaw)


def _episode(xp, view, info):
    """Per-episode constants: the board fixture (:func:`_board`) and the number of inked cells (>= 1) [B]."""
    return _board(xp, view), xp.maximum(info["inked"].sum(-1), 1)


def eraser_in_board(xp, ids, view, board=None):
    """Eraser centre (x, y), yaw and bottom height in the board frame. The height is taken from the board's
    current position (the ``disturb`` variant steps it; otherwise it equals the cached fixture's)."""
    e = view["xpos"][:, ids.bodies["eraser"]]
    eyaw = core.quat_to_yaw(xp, view["xquat"][:, ids.bodies["eraser"]])
    bpos, byaw, c, s = board if board is not None else _board(xp, view)
    d = e - bpos
    d0, d1 = d[:, 0], d[:, 1]
    lx, ly = c * d0 + s * d1, c * d1 - s * d0
    return lx, ly, eyaw - byaw, e[:, 2] - view["mocap_pos"][:, 0, 2] - ERASER_HALF[2]


def evaluate(xp, ids: core.ModelIds, view: dict, info: dict, params: dict):
    (board, n_inked), info = core.fixture(info, lambda: _episode(xp, view, info))
    lx, ly, rel_yaw, bottom = eraser_in_board(xp, ids, view, board)
    dx = xp.asarray(params["cells_x"]) - lx[:, None]  # [B, n]
    dy = xp.asarray(params["cells_y"]) - ly[:, None]
    c, s = xp.cos(rel_yaw)[:, None], xp.sin(rel_yaw)[:, None]
    ux, uy = c * dx + s * dy, c * dy - s * dx  # cell centre in the eraser frame
    under = (xp.abs(ux) < ERASER_HALF[0]) & (xp.abs(uy) < ERASER_HALF[1])
    fz = view["frame_fz"]
    pressing = (bottom < BOARD_TOP + 0.0015) & (fz >= BAND[0]) & (fz <= BAND[1])
    erased = info["erased"] | (under & pressing[:, None] & info["inked"])  # only inked cells are ever erased
    frac = erased.sum(-1) / n_inked
    success = frac >= SUCCESS_FRACTION
    fail = ~(view["held"] | success) * core.FAIL["released_early"]
    return success, fail, {**info, "erased": erased, "erased_fraction": frac}


def privileged(xp, ids, view):
    lx, ly, rel_yaw, bottom = eraser_in_board(xp, ids, view)
    return {
        "board_pos": view["mocap_pos"][:, 0],
        "board_yaw": core.quat_to_yaw(xp, view["mocap_quat"][:, 0]),
        "eraser_pos": view["xpos"][:, ids.bodies["eraser"]],
        "eraser_local": xp.stack([lx, ly], -1),
        "eraser_bottom": bottom,
    }


def render_hook(model, ids, info, i):
    """Per-world ink colours: erased or un-inked cells become transparent."""
    n = info["inked"].shape[1]
    visible = info["inked"][i] & ~info["erased"][i]
    for k in range(n):
        model.geom_rgba[ids.geoms[f"ink{k}"], 3] = 1.0 if visible[k] else 0.0


DISTURBANCE = core.Disturbance(kind="lift", body="board", magnitude=(0.005, 0.01), delay=(0.2, 1.2), duration=None,
                               rise=0.2)

SPEC = core.TaskSpec(
    name="wipe",
    instruction="wipe the marker ink off the board",
    max_episode_steps=360,
    held_body="eraser",
    safety_limit=None,
    build_xml=build_xml,
    sample_init=sample_init,
    evaluate=evaluate,
    init_info=init_info,
    variants=core.VARIANTS,
    params=params,
    privileged=privileged,
    render_hook=render_hook,
    disturbance=DISTURBANCE,
)
