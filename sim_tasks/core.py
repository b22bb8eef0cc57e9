"""Backend-independent pieces: controller, F/T compensation, sensor sampling schedule, metric bookkeeping.

Everything here is written against an array namespace ``xp`` (``numpy`` for the MuJoCo C backend, ``jax.numpy`` for
the MJX backends) so the controller and the task logic are ONE implementation whatever steps the physics.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import numpy as np
from jaxtyping import Array, Bool, Float

from sim_tasks import robot

FAILURE_REASONS = ["none", "safety_stop", "timeout", "released_early", "dropped", "slipped", "damage"]
FAIL = {name: i for i, name in enumerate(FAILURE_REASONS)}
GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class ModelIds:
    """Static indices into a compiled model (shared by all backends)."""

    ee_qpos: np.ndarray  # [6] qpos addresses of (x, y, z, roll, pitch, yaw)
    ee_dof: np.ndarray  # [6]
    finger_qpos: np.ndarray  # [2]
    ft_site: int
    ft_sensor_adr: int  # sensordata address of force (3) followed by torque (3)
    tool_bodies: np.ndarray  # bodies of the tool subtree (carried by the F/T sensor)
    tool_masses: np.ndarray
    held_body: int  # -1 when the task holds nothing
    held_mass: float
    grasp_eq: int  # -1 when no grasp weld
    bodies: dict[str, int]
    geoms: dict[str, int]
    free_dof: dict[str, int]  # body name -> dof address of its free joint
    free_qpos: dict[str, int]  # body name -> qpos address of its free joint


def model_ids(m, held_body: str | None) -> ModelIds:
    import mujoco

    def jid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)

    ee_j = [jid(n) for n in robot.EE_JOINTS]
    fj = [jid(n) for n in robot.FINGER_JOINTS]
    tool = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tool")
    tool_bodies = [b for b in range(m.nbody) if _is_descendant(m, b, tool)]
    f_sensor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")
    t_sensor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")
    assert m.sensor_adr[t_sensor] == m.sensor_adr[f_sensor] + 3
    hb = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, held_body) if held_body else -1
    eq = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, "grasp") if held_body else -1
    bodies = {m.body(i).name: i for i in range(m.nbody)}
    geoms = {m.geom(i).name: i for i in range(m.ngeom) if m.geom(i).name}
    free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    free_dof = {m.body(m.jnt_bodyid[j]).name: int(m.jnt_dofadr[j]) for j in free}
    free_qpos = {m.body(m.jnt_bodyid[j]).name: int(m.jnt_qposadr[j]) for j in free}
    return ModelIds(
        ee_qpos=np.array([m.jnt_qposadr[j] for j in ee_j]),
        ee_dof=np.array([m.jnt_dofadr[j] for j in ee_j]),
        finger_qpos=np.array([m.jnt_qposadr[j] for j in fj]),
        ft_site=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ft"),
        ft_sensor_adr=int(m.sensor_adr[f_sensor]),
        tool_bodies=np.array(tool_bodies),
        tool_masses=np.array([m.body_mass[b] for b in tool_bodies]),
        held_body=hb,
        held_mass=float(m.body_mass[hb]) if hb >= 0 else 0.0,
        grasp_eq=eq,
        bodies=bodies,
        geoms=geoms,
        free_dof=free_dof,
        free_qpos=free_qpos,
    )


def _is_descendant(m, b: int, root: int) -> bool:
    while b > 0:
        if b == root:
            return True
        b = m.body_parentid[b]
    return root == 0


def compensate_ft(xp, ids: ModelIds, sensordata: Float[Array, "b ns"], xipos: Float[Array, "b nbody 3"],
                  site_xpos: Float[Array, "b 3"], site_xmat: Float[Array, "b 9"],
                  held: Bool[Array, " b"]) -> Float[Array, "b 6"]:
    """Contact wrench on the tool in the sensor frame: static load of tool (+held object) minus the raw reading.

    MuJoCo's force/torque sensor reports the wrench the parent (``ee``) applies to the tool subtree, expressed in the
    site frame; at rest that equals the subtree weight (+ welded object). ``held`` (bool [B]) adds the held object's
    weight. Shapes: sensordata [B, nsensordata], xipos [B, nbody, 3], site_xpos [B, 3], site_xmat [B, 9].
    Returns f32 [B, 6] = (fx, fy, fz, tx, ty, tz) exerted by the environment on the tool (pushing the tool up => +fz
    when the sensor frame is aligned with the world).
    """
    a = ids.ft_sensor_adr
    raw = sensordata[:, a : a + 6]
    masses = xp.asarray(ids.tool_masses)[None, :]  # [1, nb]
    pos = xipos[:, ids.tool_bodies, :]  # [B, nb, 3]
    if ids.held_body >= 0:
        hm = xp.where(held, ids.held_mass, 0.0)[:, None]
        masses = xp.concatenate([xp.broadcast_to(masses, (hm.shape[0], masses.shape[1])), hm], axis=1)
        pos = xp.concatenate([pos, xipos[:, ids.held_body, :][:, None, :]], axis=1)
    else:
        masses = xp.broadcast_to(masses, (pos.shape[0], masses.shape[1]))
    up = xp.asarray([0.0, 0.0, GRAVITY])
    f_w = masses[..., None] * up  # [B, nb, 3] force that holds each body up (world)
    r = pos - site_xpos[:, None, :]
    t_w = _cross(xp, r, f_w).sum(axis=1)
    f_w = f_w.sum(axis=1)
    rot = site_xmat.reshape(-1, 3, 3)  # columns = site axes in world
    f_s = xp.einsum("bji,bj->bi", rot, f_w)
    t_s = xp.einsum("bji,bj->bi", rot, t_w)
    static = xp.concatenate([f_s, t_s], axis=-1)
    return static - raw


def _cross(xp, a, b):
    """Cross product over the last axis (explicit: numpy's np.cross is slow on tiny arrays)."""
    return xp.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def sample_schedule(frame_index: int) -> list[int]:
    """Substep offsets (1-based, within the frame) after which an F/T sample is taken (global 200 Hz grid)."""
    start = frame_index * robot.SUBSTEPS
    return [k - start for k in range(start + 1, start + robot.SUBSTEPS + 1) if k % robot.SENSOR_EVERY == 0]


def sample_mask(xp, frame_index):
    """bool [SUBSTEPS]: True after the substeps that produce a sensor sample (traceable ``frame_index``)."""
    k = frame_index * robot.SUBSTEPS + xp.arange(1, robot.SUBSTEPS + 1)
    return (k % robot.SENSOR_EVERY) == 0


def update_targets(xp, target: Float[Array, "b 6"], pose: Float[Array, "b 6"],
                   delta: Float[Array, "b 6"]) -> Float[Array, "b 6"]:
    """New controller target: previous target + delta, clamped to a max tracking error around the measured pose.

    target, pose: [B, 6]; delta: [B, 6]. The clamp mimics an impedance controller's error saturation: pushing against
    a wall cannot wind up an unbounded force (max quasi-static force = KP_POS * MAX_POS_ERR).
    """
    err = xp.asarray([robot.MAX_POS_ERR] * 3 + [robot.MAX_ROT_ERR] * 3)
    new = target + delta
    return xp.clip(new, pose - err, pose + err)


def clip_action(xp, action):
    return xp.clip(action, xp.asarray(robot.ACTION_LOW), xp.asarray(robot.ACTION_HIGH))


def init_metrics(xp, b: int) -> dict[str, Any]:
    return {
        "success": xp.zeros(b, bool),
        "failed": xp.zeros(b, bool),
        "failure_reason": xp.zeros(b, np.int32),
        "peak_force": xp.zeros(b, np.float32),
        "safety_stop": xp.zeros(b, bool),
        "done": xp.zeros(b, bool),
        "time": xp.zeros(b, np.float32),
    }


def merge_metrics(xp, prev, *, success, fail_code, frame_peak, time, safety_limit, max_time):
    """Latch success/failure (first event wins), track peak force, apply the safety stop and the time limit.

    success: bool [B] (task condition this frame); fail_code: int [B] (0 = none) from the task; frame_peak: [B].
    """
    done0 = prev["done"]
    peak = xp.maximum(prev["peak_force"], frame_peak)
    safety = (frame_peak > safety_limit) if safety_limit is not None else xp.zeros_like(done0)
    code = xp.where(safety, FAIL["safety_stop"], fail_code)
    fail_now = (code > 0) & ~success
    timeout = (time >= max_time - 1e-6) & ~success & ~fail_now
    code = xp.where(timeout, FAIL["timeout"], code)
    fail_now = fail_now | timeout
    new_success = xp.where(done0, prev["success"], success)
    new_failed = xp.where(done0, prev["failed"], fail_now & ~success)
    new_code = xp.where(done0, prev["failure_reason"], xp.where(new_failed, code, 0)).astype(np.int32)
    return {
        "success": new_success,
        "failed": new_failed,
        "failure_reason": new_code,
        "peak_force": xp.where(done0, prev["peak_force"], peak).astype(np.float32),
        "safety_stop": xp.where(done0, prev["safety_stop"], safety & ~success),
        "done": done0 | new_success | new_failed,
        "time": xp.where(done0, prev["time"], time).astype(np.float32),
    }


def quat_to_yaw(xp, q):
    """Yaw (rotation about world z) of quaternions [..., 4] (w, x, y, z)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_up_z(xp, q):
    """World z component of the body's local z axis (1 = upright)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return 1 - 2 * (x * x + y * y)


def wrap_angle(xp, a, period=2 * np.pi):
    return (a + period / 2) % period - period / 2


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Everything task-specific. Functions take ``xp`` so every backend runs the same code."""

    name: str
    instruction: str
    max_episode_steps: int
    held_body: str | None
    safety_limit: float | None  # N on the F/T force magnitude; None = no safety stop
    build_xml: Callable[[str, int], str]  # (variant, image_size) -> MJCF
    sample_init: Callable[[np.random.Generator, str], dict]  # (rng, variant) -> initial state spec
    evaluate: Callable[..., tuple]  # (xp, ids, view, info, params) -> (success, fail_code, new_info)
    init_info: Callable[..., dict] = lambda xp, b, params: {}
    variants: tuple[str, ...] = ("default",)
    params: Callable[[str], dict] = lambda variant: {}
    privileged: Callable[..., dict] | None = None  # (xp, ids, view) -> expert-only quantities
    render_hook: Callable[..., None] | None = None  # (model, ids, info, world) -> set per-world visuals
