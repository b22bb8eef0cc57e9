"""Backend-independent pieces: controller, F/T compensation, sensor sampling schedule, metric bookkeeping.

Everything here is written against an array namespace ``xp`` (``numpy`` for the MuJoCo C backend, ``jax.numpy`` for
the MJX backends) so the controller and the task logic are ONE implementation whatever steps the physics.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

if TYPE_CHECKING:  # annotations only: the simulator runs without jaxtyping (e.g. a bare GPU image)
    from jaxtyping import Array, Bool, Float

from sim_tasks import robot

FAILURE_REASONS = ["none", "safety_stop", "timeout", "released_early", "dropped", "slipped", "damage"]
FAIL = {name: i for i, name in enumerate(FAILURE_REASONS)}
GRAVITY = 9.81
# Scene variants: the training distribution, the three generalization shifts (unseen colours, object size,
# fixture rotation) and ``disturb`` (the default scene plus one disturbance per episode while in contact, see
# :class:`Disturbance`). The four tasks implement all of them; a task's ``TaskSpec.variants`` lists what it supports
# (a new task's default is ``("default",)``) and the CLIs refuse the others (``sim_tasks.cli.scene_error``).
VARIANTS = ("default", "color", "size", "rotation", "disturb")


def int_at_least(low: int, unit: str = ""):
    """An argparse ``type``: an integer >= ``low`` (argparse turns the error into one line naming the flag)."""
    import argparse

    what = f"an integer >= {low}" + (f" ({unit})" if unit else "")

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"expected {what}, got {v}")
        return v

    return parse


positive_int = int_at_least(1)
positive_int.__doc__ = "argparse ``type`` for counts (episodes, trials, worlds, steps): an integer >= 1."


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
    tool_body_mass: np.ndarray  # [nbody] mass of each tool-subtree body, 0 elsewhere (F/T compensation)
    tool_mass: float  # total mass carried by the F/T sensor without a held object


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
    if held_body and (hb < 0 or eq < 0):
        missing = f"no body named {held_body!r}" if hb < 0 else "no equality constraint named 'grasp'"
        raise ValueError(f"TaskSpec.held_body={held_body!r}: the scene has {missing}; a held object needs a body "
                         "of that name and a weld <equality><weld name=\"grasp\" .../></equality> to the tool "
                         "(as sim_tasks/tasks/gear.py)")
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
        tool_body_mass=np.bincount(np.asarray(tool_bodies, int), weights=[m.body_mass[b] for b in tool_bodies],
                                   minlength=m.nbody),
        tool_mass=float(sum(m.body_mass[b] for b in tool_bodies)),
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
    weight. Shapes: sensordata [B, nsensordata], xipos [B, nbody, 3], site_xpos [B, 3], site_xmat [B, 9] (or
    [B, 3, 3]).
    Returns [B, 6] = (fx, fy, fz, tx, ty, tz) exerted by the environment on the tool (pushing the tool up => +fz
    when the sensor frame is aligned with the world).

    The static load of bodies k (mass m_k at xipos p_k) held up against gravity is the world force (0, 0, M g) with
    M = sum m_k and the torque about the site s: sum (p_k - s) x (0, 0, m_k g) = g (r_y, -r_x, 0) with
    r = sum m_k p_k - M s; both are rotated into the site frame (rows of ``site_xmat`` are the world axes in site
    coordinates). Written with few array ops: it runs once per control step on tiny arrays on the CPU backend.
    """
    a = ids.ft_sensor_adr
    raw = sensordata[:, a : a + 6]
    mp = xp.asarray(ids.tool_body_mass) @ xipos  # [B, 3] sum_k m_k p_k over the tool subtree
    if ids.held_body >= 0:
        hm = (held * ids.held_mass)[:, None]  # [B, 1] the held object's mass, 0 once released
        mp = mp + hm * xipos[:, ids.held_body, :]
        mass = hm + ids.tool_mass
    else:
        mass = ids.tool_mass
    r = mp - mass * site_xpos
    rot = site_xmat.reshape(-1, 9)  # MJX keeps site_xmat as [3, 3]
    f_s = (mass * GRAVITY) * rot[:, 6:9]
    t_s = GRAVITY * (r[:, 1:2] * rot[:, 0:3] - r[:, 0:1] * rot[:, 3:6])
    return xp.concatenate([f_s, t_s], axis=-1) - raw


def sample_schedule(frame_index: int) -> list[int]:
    """Substep offsets (1-based, within the frame) after which an F/T sample is taken (global 200 Hz grid)."""
    start = frame_index * robot.SUBSTEPS
    return [k - start for k in range(start + 1, start + robot.SUBSTEPS + 1) if k % robot.SENSOR_EVERY == 0]


def sample_mask(xp, frame_index):
    """bool [SUBSTEPS]: True after the substeps that produce a sensor sample (traceable ``frame_index``)."""
    k = frame_index * robot.SUBSTEPS + xp.arange(1, robot.SUBSTEPS + 1)
    return (k % robot.SENSOR_EVERY) == 0


@dataclasses.dataclass(frozen=True)
class FramePlan:
    """Static schedule of one control step's substeps (depends only on the frame index modulo :data:`PLAN_PERIOD`).

    ``offsets``: 1-based substeps after which an F/T sample is taken; ``chunks``: (nstep, sample slot or -1) runs
    of substeps between samples (the last chunk ends at ``SUBSTEPS``), each with the ramp fraction ``chunk_fracs``
    (end substep / SUBSTEPS: the controller target is constant within a chunk); ``substep_fracs`` [SUBSTEPS]: the
    same fraction per substep (MJX); ``sample_idx``: 0-based substep indices of the samples.
    """

    offsets: tuple[int, ...]
    chunks: tuple[tuple[int, int], ...]
    chunk_fracs: np.ndarray
    substep_fracs: np.ndarray
    sample_idx: np.ndarray

    @property
    def n(self) -> int:
        return len(self.offsets)


PLAN_PERIOD = robot.SENSOR_EVERY // math.gcd(robot.SUBSTEPS, robot.SENSOR_EVERY)  # 3: the 6/7/7 pattern


@functools.lru_cache(maxsize=None)
def _frame_plan(phase: int) -> FramePlan:
    offsets = tuple(sample_schedule(phase))
    ends = list(offsets)
    if not ends or ends[-1] != robot.SUBSTEPS:
        ends.append(robot.SUBSTEPS)
    chunks, done, slot = [], 0, 0
    substep_fracs = np.zeros(robot.SUBSTEPS)
    for e in ends:
        sampled = e in offsets
        chunks.append((e - done, slot if sampled else -1))
        slot += sampled
        substep_fracs[done:e] = e / robot.SUBSTEPS
        done = e
    chunk_fracs = np.array([e / robot.SUBSTEPS for e in ends])
    for x in (chunk_fracs, substep_fracs):
        x.flags.writeable = False
    idx = np.asarray(offsets, int) - 1
    idx.flags.writeable = False
    return FramePlan(offsets, tuple(chunks), chunk_fracs, substep_fracs, idx)


def frame_plan(frame_index: int) -> FramePlan:
    """The (cached) :class:`FramePlan` of control step ``frame_index``."""
    return _frame_plan(int(frame_index) % PLAN_PERIOD)


def update_targets(xp, target: Float[Array, "b 6"], pose: Float[Array, "b 6"],
                   delta: Float[Array, "b 6"]) -> Float[Array, "b 6"]:
    """New controller target: previous target + delta, clamped to a max tracking error around the measured pose.

    target, pose: [B, 6]; delta: [B, 6]. The clamp mimics an impedance controller's error saturation: pushing against
    a wall cannot wind up an unbounded force (max quasi-static force = KP_POS * MAX_POS_ERR).
    """
    err = xp.asarray(_MAX_ERR)
    new = target + delta
    return xp.minimum(xp.maximum(new, pose - err), pose + err)  # = clip (lo < hi); np.clip is slow on tiny arrays


_MAX_ERR = np.array([robot.MAX_POS_ERR] * 3 + [robot.MAX_ROT_ERR] * 3)


def clip_action(xp, action):
    return xp.minimum(xp.maximum(action, xp.asarray(robot.ACTION_LOW)), xp.asarray(robot.ACTION_HIGH))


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

    success: bool [B] (task condition this frame); fail_code: int [B] (0 = none) from the task; frame_peak: [B];
    time: [B] or scalar. A frame's outcome: success if the task condition holds; else a failure with the code
    ``safety_stop`` (frame peak above ``safety_limit``), else the task's code, else ``timeout`` at ``max_time``.
    Worlds that are already ``done`` keep their metrics. ``prev`` must come from :func:`init_metrics` / this
    function (success, failed and safety_stop imply done; failure_reason is 0 unless failed), which lets the latch
    be an ``or`` instead of a select (a few array ops: it runs every control step on tiny arrays).
    """
    done0 = prev["done"]
    safety = (frame_peak > safety_limit) if safety_limit is not None else None
    code = fail_code if safety is None else xp.where(safety, FAIL["safety_stop"], fail_code)
    timeout = time >= max_time - 1e-6
    peak = xp.where(done0, prev["peak_force"], xp.maximum(prev["peak_force"], frame_peak)).astype(np.float32,
                                                                                                 copy=False)
    new_time = xp.where(done0, prev["time"], time).astype(np.float32, copy=False)
    if isinstance(code, np.ndarray) and not (timeout.any() or (code > 0).any() or success.any()):
        # NumPy fast path (most frames): no world reached an outcome, so only the peak force and the time change
        return {**prev, "peak_force": peak, "time": new_time}
    live = ~done0
    code = xp.where((code <= 0) & timeout, FAIL["timeout"], code)
    success_new = success & live
    failed_new = (code > 0) & ~success & live
    safety_new = prev["safety_stop"] if safety is None else prev["safety_stop"] | (safety & ~success & live)
    return {
        "success": prev["success"] | success_new,
        "failed": prev["failed"] | failed_new,
        "failure_reason": xp.where(failed_new, code, prev["failure_reason"]).astype(np.int32, copy=False),
        "peak_force": peak,
        "safety_stop": safety_new,
        "done": done0 | success_new | failed_new,
        "time": new_time,
    }


def finish_frame(xp, spec: TaskSpec, ids: ModelIds, params: dict, *, view: dict, ft: Float[Array, "b s 6"], n,
                 held: Bool[Array, " b"], info: dict, metrics: dict, time, settle, noise=None, max_time: float):
    """Everything of a control step after the physics, for every backend: frame force statistics, task logic
    (``spec.evaluate``), metric latching (:func:`merge_metrics`) and the observation's state and force arrays.

    ft: compensated F/T samples [B, MAX_SAMPLES, 6], zero beyond the frame's ``n`` samples (``n``: int, or a traced
    scalar on the device); noise: None or an array like ``ft`` (zero beyond ``n``) added to the observed force only;
    settle: bool, or a traced bool (reset's settle frame: metrics unchanged); time: episode time after the frame.
    Zero padding leaves the statistics exact (norms are >= 0 and zeros add nothing), so one formulation serves a
    NumPy frame with a static ``n`` and a jitted one whose ``n`` follows the traced frame index.
    Returns (view with the frame statistics added, info, metrics, state f32[B, 7], force f32[B, MAX_SAMPLES, 6]).
    """
    if isinstance(n, (int, np.integer)):
        last, count = max(int(n) - 1, 0), max(int(n), 1)
    else:
        last, count = xp.maximum(n - 1, 0), xp.maximum(n, 1)
    f3 = ft[..., :3]
    fnorm = xp.sqrt((f3 * f3).sum(-1))  # [B, S]
    view = {**view, "held": held, "frame_peak": fnorm.max(axis=1), "frame_force": fnorm[:, last], "ft": ft,
            "frame_fz": ft[:, :, 2].sum(axis=1) / count}
    qpos = view["qpos"]
    view["ee_pose"] = ee_pose = qpos[:, ids.ee_qpos]
    success, fail, info = spec.evaluate(xp, ids, view, info, params)
    if not (isinstance(settle, bool) and settle):
        merged = merge_metrics(xp, metrics, success=xp.asarray(success), fail_code=xp.asarray(fail),
                               frame_peak=view["frame_peak"], time=time, safety_limit=spec.safety_limit,
                               max_time=max_time)
        metrics = merged if isinstance(settle, bool) else {k: xp.where(settle, metrics[k], merged[k]) for k in merged}
    width = qpos[:, ids.finger_qpos[0]] + qpos[:, ids.finger_qpos[1]]
    state = xp.concatenate([ee_pose, width[:, None]], axis=-1).astype(np.float32)
    force = xp.array(ft) if noise is None else ft + noise  # a copy: the observation must not alias view["ft"]
    return view, info, metrics, state, force


def fixture(info: dict, compute: Callable[[], Any]):
    """Per-episode constants of a task's fixture (a mocap body placed at reset and never moved afterwards, e.g. the
    USB port or the gear base): ``compute()`` on the first (settle) frame, afterwards ``info["fixture"]``. The
    task's ``evaluate`` returns the info with the key, so it stays in the episode state; saves recomputing the
    fixture's yaw etc. every control step."""
    value = info.get("fixture")
    if value is None:
        value = compute()
        info = {**info, "fixture": value}
    return value, info


def quat_to_yaw(xp, q):
    """Yaw (rotation about world z) of quaternions [..., 4] (w, x, y, z)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_up_z(xp, q):
    """World z component of the body's local z axis (1 = upright)."""
    x, y = q[..., 1], q[..., 2]
    return 1 - 2 * (x * x + y * y)


def wrap_angle(xp, a, period=2 * np.pi):
    return (a + period / 2) % period - period / 2


DISTURB_KINDS = ("push", "lift")
DISTURB_STREAM = 2_000_003  # world i of seed s draws its disturbance from default_rng([s, i, DISTURB_STREAM])


@dataclasses.dataclass(frozen=True)
class Disturbance:
    """The one disturbance per episode of a task's ``disturb`` variant (``TaskSpec.disturbance``).

    - ``kind``: ``"push"``, an external force on ``body`` (``xfrc_applied``, at its centre of mass, horizontal);
      ``"lift"``, the mocap fixture ``body`` moved along world z (a step of its height).
    - ``magnitude``: (lo, hi) of the uniform |force| (N, push) or |height offset| (m, lift; the sign is up or down
      with equal odds).
    - ``heading``: (lo, hi) of the uniform push direction (rad), measured from the x axis of the mocap fixture
      ``frame``'s yaw (None: the world's); unused by a lift.
    - ``delay``: (lo, hi) seconds from first contact to the start; ``duration``: (lo, hi) seconds, or None for a
      step that lasts until the episode ends. Both are drawn as whole control steps (30 Hz).
    - ``rise``: seconds over which the force or offset ramps up linearly from the start (0: at once); a lift's
      fixture then moves in whole-control-step increments instead of teleporting into a pressing tool.
    - ``contact_force``: N; first contact is the first control step whose noise-free frame peak F/T force
      (``view["frame_peak"]``, what the task logic sees) exceeds it; it must stay above the inertial load of free
      motion (up to ~1.6 N).

    Everything is drawn at reset from the episode's seed (:func:`sample_disturbance`) into ``info["disturb"]``;
    the start is fixed once contact is seen (:func:`track_disturbance`) and the backends apply
    :func:`disturbance_vector` before each control step's physics, so MuJoCo C and MJX run the same schedule.
    """

    kind: str
    body: str
    magnitude: tuple[float, float]
    delay: tuple[float, float]
    duration: tuple[float, float] | None
    heading: tuple[float, float] = (-np.pi, np.pi)
    frame: str | None = None
    contact_force: float = 2.5
    rise: float = 0.0

    def __post_init__(self):
        if self.kind not in DISTURB_KINDS:
            raise ValueError(f"Disturbance.kind={self.kind!r}; expected one of {DISTURB_KINDS}")
        for name in ("magnitude", "delay") + (("duration",) if self.duration is not None else ()):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"Disturbance.{name}=({lo}, {hi}): expected 0 <= lo <= hi")
        if not self.rise >= 0:
            raise ValueError(f"Disturbance.rise={self.rise}: expected seconds >= 0")

    def describe(self) -> dict:
        """The disturbance's static description (JSON-ready), e.g. for a dataset's ``info.json``."""
        unit = "N" if self.kind == "push" else "m"
        return {"kind": self.kind, "body": self.body, f"magnitude_{unit}": list(self.magnitude),
                "delay_s": list(self.delay), "duration_s": None if self.duration is None else list(self.duration),
                "contact_force_n": self.contact_force, "rise_s": self.rise,
                **({"heading_rad": list(self.heading), "heading_frame": self.frame} if self.kind == "push" else {})}


def disturbance_of(spec, variant: str) -> Disturbance | None:
    """The task's :class:`Disturbance` under ``variant`` (None outside ``disturb``); a task that lists ``disturb``
    without a ``TaskSpec.disturbance`` fails here in one line."""
    if variant != "disturb":
        return None
    if spec.disturbance is None:
        raise ValueError(f"variant='disturb': task {spec.name!r} has no TaskSpec.disturbance; give it a "
                         "core.Disturbance or drop 'disturb' from its variants")
    return spec.disturbance


def disturbance_target(m, ids: ModelIds, spec, variant: str) -> tuple[Disturbance | None, int]:
    """The scene's disturbance for ``variant`` and the index it acts on: (None, -1) outside ``disturb``; a push's
    body id, a lift's mocap index. A task without one, or a name the scene lacks, fails here in one line."""
    dist = disturbance_of(spec, variant)
    if dist is None:
        return None, -1
    for role, name in (("body", dist.body), ("frame", dist.frame)):
        if name is None:
            continue
        if name not in ids.bodies:
            raise ValueError(f"{spec.name}: Disturbance.{role}={name!r}: the scene has no body of that name")
        if (role == "frame" or dist.kind == "lift") and m.body_mocapid[ids.bodies[name]] < 0:
            raise ValueError(f"{spec.name}: Disturbance.{role}={name!r} must be a mocap fixture "
                             f"(<body mocap=\"true\">): {'a lift moves it' if role == 'body' else 'its yaw orients the push'}")
    body = ids.bodies[dist.body]
    return dist, int(body if dist.kind == "push" else m.body_mocapid[body])


def sample_disturbance(dist: Disturbance, rng: np.random.Generator, init: dict, max_steps: int) -> dict:
    """One world's disturbance state (host arrays), from its own Generator and its ``sample_init`` result.

    Returns ``delay``, ``duration`` (a step change lasts ``max_steps + 1``) and ``rise`` (>= 1), all in control
    steps, ``vec`` (3,) (the
    world-frame force in N of a push, the height offset (0, 0, dz) in m of a lift), ``origin`` (3,) (a lift's
    fixture position at reset, zeros for a push) and ``start`` = -1 (the first disturbed control step, set once
    contact is seen)."""
    delay = max(int(round(rng.uniform(*dist.delay) * robot.CONTROL_HZ)), 1)
    if dist.duration is None:
        duration = max_steps + 1
    else:
        duration = max(int(round(rng.uniform(*dist.duration) * robot.CONTROL_HZ)), 1)
    mag = rng.uniform(*dist.magnitude)
    origin = np.zeros(3)
    if dist.kind == "push":
        heading = rng.uniform(*dist.heading)
        if dist.frame is not None:
            heading += float(quat_to_yaw(np, np.asarray(init["mocap"][dist.frame][1], float)))
        vec = mag * np.array([np.cos(heading), np.sin(heading), 0.0])
    else:
        vec = np.array([0.0, 0.0, mag * rng.choice([-1.0, 1.0])])
        origin = np.asarray(init["mocap"][dist.body][0], float)
    rise = max(int(round(dist.rise * robot.CONTROL_HZ)), 1)
    return {"delay": np.int32(delay), "duration": np.int32(duration), "rise": np.int32(rise), "vec": vec,
            "origin": origin, "start": np.int32(-1)}


def disturbance_vector(xp, state: dict, steps) -> Float[Array, "b 3"]:
    """``info["disturb"]["vec"]`` [B, 3] where the control step numbered ``steps`` (steps since reset after it; int or
    traced) is disturbed, else zeros: from ``start`` for ``duration`` steps once contact fixed ``start``, scaled by
    (steps - start + 1) / rise up to 1 over the first ``rise`` steps."""
    start = state["start"]
    on = (start >= 0) & (steps >= start) & (steps < start + state["duration"])
    ramp = xp.minimum((steps - start + 1) / state["rise"], 1.0)
    return state["vec"] * (on * ramp)[:, None]


def track_disturbance(xp, dist: Disturbance, state: dict, frame_peak: Float[Array, " b"], steps, settle) -> dict:
    """``info["disturb"]`` after a control step: a world's ``start`` becomes ``steps + delay`` on its first frame whose
    peak force exceeds ``dist.contact_force`` (never on reset's settle frame; ``settle``: bool or traced bool)."""
    if isinstance(settle, bool) and settle:
        return state
    first = (state["start"] < 0) & (frame_peak > dist.contact_force)
    if not isinstance(settle, bool):
        first = first & xp.logical_not(settle)
    start = xp.where(first, steps + state["delay"], state["start"]).astype(np.int32)
    return {**state, "start": start}


def disturbance_record(dist: Disturbance, state: dict, world: int, steps: int) -> dict:
    """World ``world``'s disturbance as a JSON-ready dict (a dataset's ``episodes.jsonl`` entry, a result file), from
    a host copy of ``info["disturb"]`` after ``steps`` control steps of the episode.

    ``contact_step``: the control step of first contact (None: never); ``start_step`` / ``start_time_s``: the first
    disturbed step and its end time (None without contact); ``duration_steps``: how long it lasts once started
    (``max_episode_steps + 1`` for a step change); ``applied``: it started within the ``steps`` run; ``vector``: the
    world-frame force (N, a push) or height offset (m, a lift)."""
    start = int(state["start"][world])
    delay = int(state["delay"][world])
    fired = start >= 0
    vec = [float(v) for v in np.asarray(state["vec"][world], float)]
    return {"kind": dist.kind, "body": dist.body, "contact_step": start - delay if fired else None,
            "delay_steps": delay, "rise_steps": int(state["rise"][world]), "start_step": start if fired else None,
            "start_time_s": start / robot.CONTROL_HZ if fired else None,
            "duration_steps": int(state["duration"][world]), "applied": bool(fired and start <= steps),
            ("force_n" if dist.kind == "push" else "offset_m"): vec}


INIT_KEYS = ("ee", "gripper", "held", "mocap", "free", "qpos", "info")  # what TaskSpec.sample_init may return


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Everything task-specific. Functions take ``xp`` (``numpy`` or ``jax.numpy``) so every backend runs the same
    code; ``evaluate`` runs inside the jitted MJX step, so it must be traceable (no Python branches on values).

    - ``instruction``: the language prompt; keep it within the models' ``max_token_len`` (48 byte tokens incl.
      BOS/EOS), or the model sees it truncated.
    - ``held_body``: the body the gripper starts holding, or None. The scene must weld it to the tool with
      ``<equality><weld name="grasp" body1="tool" body2=...>`` (see ``tasks/gear.py``); the weld switches off for
      good when the commanded width passes ``robot.RELEASE_WIDTH``.
    - ``build_xml(variant, image_size)``: the scene MJCF, from ``robot.scene_xml`` (robot, F/T sensor, cameras).
      Fixtures are mocap bodies (``view["mocap_pos"][:, k]``), loose objects have a free joint.
    - ``sample_init(rng, variant)``: one world's initial state, a dict with keys from :data:`INIT_KEYS`: ``ee``
      (6,) pose target and ``gripper`` width (required); ``held`` (bool); ``mocap`` / ``free`` {body: (pos, quat)};
      ``qpos`` {joint: value}; ``info`` {key: array}, per-world task state stacked into the episode info.
    - ``evaluate(xp, ids, view, info, params) -> (success, fail_code, new_info)`` per frame, all [B]: ``view`` has
      ``qpos``, ``qvel``, ``xpos``, ``xquat``, ``mocap_pos``, ``mocap_quat``, ``held``, ``ee_pose``, ``ft`` and the
      frame's force statistics ``frame_peak`` / ``frame_force`` / ``frame_fz``; ``fail_code`` indexes
      :data:`FAILURE_REASONS`. The keys ``new_info`` adds on the first frame must stay the same afterwards.
    - ``render_hook(model, ids, info, world)``: per-world visuals (geom colours) written into the renderer's model.
    - ``disturbance``: the :class:`Disturbance` of the ``disturb`` variant (required when ``variants`` has it).
    - A new task also needs its name in ``sim_tasks.tasks.TASK_NAMES``, a scripted expert in
      ``sim_tasks.experts._EXPERTS`` (for collect / view) and, to train on it, its name in
      ``favla.training.config.Task`` (see ``sim_tasks/tasks/__init__.py``).
    """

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
    disturbance: Disturbance | None = None  # what the ``disturb`` variant adds to the default scene
