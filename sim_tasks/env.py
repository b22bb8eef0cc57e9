"""Batched environment API shared by all backends (see :func:`sim_tasks.make_env`).

Backends
--------
- ``cpu``: MuJoCo C physics (``mujoco.mj_step``) on one ``MjData`` per world, optionally split over threads
  (``num_threads``; ``mj_step`` releases the GIL). Fastest on a CPU-only machine and the default when JAX has no GPU.
- ``mjx_jax`` / ``mjx_warp``: MJX (``mjx.put_model(impl=...)``); a whole control step of all worlds (controller,
  20 physics substeps as a ``lax.scan`` over ``vmap``-ed worlds, F/T, task logic, metrics) is one jitted program and
  the episode state stays on the device, see :mod:`sim_tasks.mjx_backend`. ``env.metrics`` / ``env.privileged``
  return host copies.

All backends share the scene MJCF, the controller (:func:`sim_tasks.core.update_targets` + per-substep target
ramp), F/T compensation, sampling schedule, the task logic (``TaskSpec.evaluate``) and the frame bookkeeping
(:func:`sim_tasks.core.finish_frame`), written over ``xp``.

Rendering
---------
- CPU: :class:`sim_tasks.render.BatchRenderer` (EGL offscreen, ``MUJOCO_GL=egl``; Mesa llvmpipe on a CPU-only
  machine) draws every world's two cameras as tiles of one framebuffer and reads the pixels back once per frame,
  only at 30 Hz, at ``image_size`` (default 96) with shadows/reflections off. With ``num_threads > 1`` the worlds
  are split into that many shards, which render in parallel as they step.
- GPU/MJX: the MJX state is copied back to an ``MjData`` per world and rendered with the same renderer; with
  ``warp-lang`` installed, ``mjx.create_render_context`` / ``mjx.render`` can render all worlds on the device
  (optional extra ``pip install -e .[warp]``), not required by the core.

Step semantics
--------------
``step(state, action)``: action f32[B,7] = (dx, dy, dz, droll, dpitch, dyaw) world-frame delta of the EE pose target
(rotation deltas act on the (roll, pitch, yaw) Euler angles) + absolute gripper width target (m), clipped to
``env.action_limits``. The controller target moves by the delta (clamped to a max tracking error) and is ramped
linearly over the 20 physics substeps; the F/T sensor is sampled after every 3rd substep on a global 200 Hz grid
(6 or 7 samples per frame, zero padded to 7). The CPU state is advanced in place (do not reuse an old state).
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # annotations only
    from jaxtyping import Float

from sim_tasks import core, robot


@dataclasses.dataclass
class EnvState:
    """Batched episode state. ``data``: list of MjData (cpu) or a batched mjx.Data (MJX)."""

    data: Any
    target: np.ndarray  # [B, 6] controller pose target
    grip_target: np.ndarray  # [B]
    held: np.ndarray  # [B] bool: grasp weld active
    frame: int  # control steps since reset (+1 settle frame)
    steps: int
    metrics: dict[str, np.ndarray]
    info: dict[str, Any]
    noise_rng: np.random.Generator
    view: dict[str, np.ndarray] | None = None
    noise_key: Any = None  # MJX: the device noise stream (a jax.random key), derived from noise_rng on first use


class Env:
    """Batched task environment (see module docstring)."""

    def __init__(self, spec: core.TaskSpec, *, num_worlds: int = 1, backend: str = "cpu", image_size: int = 96,
                 variant: str = "default", render: bool = True, ft_noise: tuple[float, float] = (0.05, 0.002),
                 num_threads: int = 1, naconmax: int | None = None, njmax: int | None = None,
                 model_xml: str | None = None, mjx_fast_compile: bool = False, warp_graph_mode: str = "jax",
                 mjx_ls_iterations: int | None = None):
        import mujoco

        if variant not in spec.variants:
            raise ValueError(f"variant={variant!r} unknown for task {spec.name!r}; expected one of {spec.variants}")
        if backend not in ("cpu", "mjx_jax", "mjx_warp"):
            raise ValueError(f"backend={backend!r}; expected 'cpu', 'mjx_jax' or 'mjx_warp'")
        if backend == "mjx_warp":  # checked before any scene is built (the warp import comes later)
            from sim_tasks.mjx_backend import check_warp_graph_mode

            check_warp_graph_mode(warp_graph_mode)
        if num_worlds < 1:
            raise ValueError(f"num_worlds={num_worlds} must be >= 1")
        if mjx_ls_iterations is not None and (isinstance(mjx_ls_iterations, bool)
                                              or not isinstance(mjx_ls_iterations, int) or mjx_ls_iterations < 1):
            raise ValueError(f"mjx_ls_iterations={mjx_ls_iterations!r}: expected None (the backend's default) or an "
                             "int >= 1")
        if image_size < 8:
            raise ValueError(f"image_size={image_size} must be >= 8")
        self.spec = spec
        self.task = spec.name
        self.num_worlds = num_worlds
        self.backend = backend
        self.image_size = image_size
        self.variant = variant
        self.render_enabled = render
        self.ft_noise = ft_noise
        self.num_threads = num_threads
        # model_xml overrides the scene MJCF (tests/debugging, e.g. a tiny <size memory> to provoke an overflow)
        self.xml = model_xml if model_xml is not None else spec.build_xml(variant, image_size)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.ids = core.model_ids(self.model, spec.held_body)
        self.params = spec.params(variant)
        # the disturb variant's disturbance and the body (push) or mocap (lift) index it acts on
        self.disturbance, self.disturb_index = core.disturbance_target(self.model, self.ids, spec, variant)
        self.failure_reasons = list(core.FAILURE_REASONS)
        self.instruction = spec.instruction
        self.max_episode_steps = spec.max_episode_steps
        self.action_limits = (robot.ACTION_LOW.copy(), robot.ACTION_HIGH.copy())
        self._renderer = None
        self._pool = ThreadPoolExecutor(num_threads) if num_threads > 1 else None
        # static per-step quantities, computed once (the step is cheap Python around MuJoCo C at 1 world)
        m = self.model
        if m.nu < 8:
            raise ValueError(f"scene has {m.nu} actuators; the robot needs its 6 pose + 2 finger actuators first")
        self._view_keys = ("qpos", "qvel", "xpos", "xquat", "mocap_pos", "mocap_quat")
        self._view_shapes = ((m.nq,), (m.nv,), (m.nbody, 3), (m.nbody, 4), (m.nmocap, 3), (m.nmocap, 4))
        self._sizes = (m.nsensordata, m.nbody)
        self._warn_full = (int(mujoco.mjtWarning.mjWARN_CONTACTFULL), int(mujoco.mjtWarning.mjWARN_CNSTRFULL))
        self._max_time = self.max_episode_steps / robot.CONTROL_HZ
        self._counts = {n: np.full(num_worlds, n, np.int32) for n in range(robot.MAX_SAMPLES + 1)}
        self._noise_sd = None
        if ft_noise is not None and (ft_noise[0] > 0 or ft_noise[1] > 0):
            self._noise_sd = np.array([ft_noise[0]] * 3 + [ft_noise[1]] * 3, np.float32)
        self._mjx = None
        if backend != "cpu":
            from sim_tasks import mjx_backend

            self._mjx = mjx_backend.MjxStepper(self, impl=backend.split("_")[1], naconmax=naconmax, njmax=njmax,
                                               fast_compile=mjx_fast_compile, warp_graph_mode=warp_graph_mode,
                                               ls_iterations=mjx_ls_iterations)

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int) -> tuple[EnvState, dict]:
        """Randomize B worlds from ``seed`` (world i uses ``np.random.default_rng([seed, i])``) and settle one frame."""
        import mujoco

        m, b = self.model, self.num_worlds
        datas, inits = [], []
        for i in range(b):
            rng = np.random.default_rng([int(seed), i])
            init = self.spec.sample_init(rng, self.variant)
            if i == 0:
                self._check_init(init)
            d = mujoco.MjData(m)
            self._apply_init(d, init)
            datas.append(d)
            inits.append(init)
        target = np.stack([np.asarray(x["ee"], np.float64) for x in inits])
        grip = np.array([x["gripper"] for x in inits], np.float64)
        held = np.array([bool(x.get("held", False)) for x in inits])
        info = self.spec.init_info(np, b, self.params) if self.spec.init_info else {}
        for key in inits[0].get("info", {}):  # per-world task state sampled with the initial state
            info[key] = np.stack([np.asarray(x["info"][key]) for x in inits])
        if self.disturbance is not None:  # its own stream: the scene is the default one of the same seed
            drawn = [core.sample_disturbance(self.disturbance, np.random.default_rng([int(seed), i, core.DISTURB_STREAM]),
                                             init, self.max_episode_steps) for i, init in enumerate(inits)]
            info["disturb"] = {k: np.stack([x[k] for x in drawn]) for k in drawn[0]}
        info = {**info, "init": inits}
        state = EnvState(data=datas, target=target, grip_target=grip, held=held, frame=0, steps=0,
                         metrics=core.init_metrics(np, b), info=info,
                         noise_rng=np.random.default_rng([int(seed), 1_000_003]))
        if self._mjx is not None:
            state.data = self._mjx.put(datas)
            state.info = self._prime_info(datas, held, state.info)
        # One settle frame with the targets held: lets the weld/contacts settle and yields the first F/T window.
        state, obs = self._advance(state, np.zeros((b, 6)), grip, settle=True)
        return state, obs

    def _prime_info(self, datas, held, info: dict) -> dict:
        """The episode info with the keys the task's ``evaluate`` adds on its first frame (its fixture, ...), computed
        on the host from the reset state: the jitted MJX step needs the info's final structure from its first call
        (mocap fixtures never move, so the settle frame would compute the same values); existing keys are kept."""
        b, ids = self.num_worlds, self.ids
        view = {k: np.stack([np.asarray(getattr(d, k)) for d in datas]) for k in self._view_keys}
        zeros = np.zeros(b)
        view.update(held=held, frame_peak=zeros, frame_force=zeros, frame_fz=zeros, ee_pose=view["qpos"][:, ids.ee_qpos],
                    ft=np.zeros((b, robot.MAX_SAMPLES, 6), np.float32))
        _, _, primed = self.spec.evaluate(np, ids, view, info, self.params)
        return {**primed, **info}

    def _check_init(self, init: dict) -> None:
        """A ``sample_init`` result with an unknown key, a missing required one or a name the scene lacks fails
        here, naming it (unknown keys would otherwise be ignored, unknown names index -1)."""
        import mujoco

        where = f"{self.task}: sample_init"
        unknown = sorted(set(init) - set(core.INIT_KEYS))
        if unknown or not {"ee", "gripper"} <= set(init):
            raise ValueError(f"{where} returned keys {sorted(init)}; expected 'ee' and 'gripper', optionally "
                             f"{[k for k in core.INIT_KEYS if k not in ('ee', 'gripper')]} (unknown: {unknown})")
        for kind in ("mocap", "free"):
            for name in init.get(kind, {}):
                if name not in self.ids.bodies:
                    raise ValueError(f"{where}[{kind!r}]: the scene has no body {name!r}")
        for name in init.get("qpos", {}):
            if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name) < 0:
                raise ValueError(f"{where}['qpos']: the scene has no joint {name!r}")

    def _apply_init(self, d, init: dict) -> None:
        import mujoco

        m, ids = self.model, self.ids
        d.qpos[ids.ee_qpos] = init["ee"]
        d.qpos[ids.finger_qpos] = init["gripper"] / 2
        for name, (pos, quat) in init.get("mocap", {}).items():
            mid = m.body_mocapid[ids.bodies[name]]
            d.mocap_pos[mid] = pos
            d.mocap_quat[mid] = quat
        for name, (pos, quat) in init.get("free", {}).items():
            adr = m.jnt_qposadr[m.body_jntadr[ids.bodies[name]]]
            d.qpos[adr : adr + 3] = pos
            d.qpos[adr + 3 : adr + 7] = quat
        for name, val in init.get("qpos", {}).items():
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            d.qpos[m.jnt_qposadr[jid]] = val
        d.ctrl[:6] = init["ee"]
        d.ctrl[6:8] = init["gripper"] / 2
        mujoco.mj_forward(m, d)
        if ids.held_body >= 0:
            held = bool(init.get("held", False))
            d.eq_active[ids.grasp_eq] = held
            if held:  # place the object exactly at its grasp pose (weld relpose) relative to the tool
                tool = ids.bodies["tool"]
                rel = m.eq_data[ids.grasp_eq]
                # MuJoCo weld data layout: anchor(3), relpose pos(3), relpose quat(4), torquescale(1)
                rpos, rquat = rel[3:6], rel[6:10]
                pos = d.xpos[tool] + d.xmat[tool].reshape(3, 3) @ rpos
                quat = np.zeros(4)
                mujoco.mju_mulQuat(quat, d.xquat[tool], rquat)
                adr = m.jnt_qposadr[m.body_jntadr[ids.held_body]]
                d.qpos[adr : adr + 3] = pos
                d.qpos[adr + 3 : adr + 7] = quat
            mujoco.mj_forward(m, d)

    # ------------------------------------------------------------------ step
    def step(self, state: EnvState, action: Float[np.ndarray, "b 7"], *, render: bool = True
             ) -> tuple[EnvState, dict]:
        """Advance all worlds by one 30 Hz control step (20 physics substeps).

        ``render=False`` skips this frame's images (``obs["images"]`` is ``{}``, as for an env made with
        ``render=False``); the physics, force and metrics are the same. A fast-slow policy reads images only when
        a visual cycle starts (``FastSlowPolicy.needs_images``)."""
        a = np.asarray(action, np.float64)
        if a.shape != (self.num_worlds, 7):
            raise ValueError(f"action has shape {a.shape}; expected ({self.num_worlds}, 7) = [num_worlds, 7]")
        if not np.isfinite(a).all():
            raise ValueError("action contains NaN/inf")
        a = core.clip_action(np, a)
        return self._advance(state, a[:, :6], a[:, 6], render=render)

    def _advance(self, state: EnvState, delta, grip, settle: bool = False, render: bool = True):
        # Runs once per control step for all worlds. At 1 world its Python/NumPy overhead competes with ~0.6 ms of
        # physics (every NumPy call on a tiny array costs ~1 us), so everything static (sampling plan, index arrays,
        # noise scale) is precomputed and the per-step array ops are kept few; see sim_tasks.bench.
        if self._mjx is not None:  # the whole control step is one jitted program (sim_tasks.mjx_backend)
            new, obs = self._mjx.control_step(state, delta, grip, settle)
            obs["images"] = self._render(new) if self.render_enabled and render else {}
            obs["force_count"] = self._counts[core.frame_plan(state.frame).n].copy()
            return new, obs
        ids, b = self.ids, self.num_worlds
        grip = np.asarray(grip, np.float64)
        new_target = state.target if settle else core.update_targets(np, state.target, self._pose(state), delta)
        held = state.held & (grip <= robot.RELEASE_WIDTH) if ids.held_body >= 0 else state.held
        plan = core.frame_plan(state.frame)
        steps = state.steps if settle else state.steps + 1
        disturb = None if self.disturbance is None else core.disturbance_vector(np, state.info["disturb"], steps)
        ft, view = self._advance_cpu(state, new_target, grip, held, plan, disturb)
        n = plan.n
        padded = np.zeros((b, robot.MAX_SAMPLES, 6), np.float32)  # zero padded to MAX_SAMPLES
        padded[:, :n] = ft
        noise = None
        if self._noise_sd is not None:
            noise = np.zeros_like(padded)
            noise[:, :n] = (state.noise_rng.standard_normal((b, n, 6)) * self._noise_sd).astype(np.float32)
        view, info, metrics, vec, force = core.finish_frame(
            np, self.spec, ids, self.params, view=view, ft=padded, n=n, held=held, info=state.info,
            metrics=state.metrics, time=np.float32(steps / robot.CONTROL_HZ), settle=settle, noise=noise,
            max_time=self._max_time)
        if disturb is not None:
            info = {**info, "disturb": core.track_disturbance(np, self.disturbance, info["disturb"],
                                                              view["frame_peak"], steps, settle)}
        new = EnvState(data=state.data, target=new_target, grip_target=grip, held=held, frame=state.frame + 1,
                       steps=steps, metrics=metrics, info=info, noise_rng=state.noise_rng, view=view)
        obs = {
            "images": self._render(new) if self.render_enabled and render else {},
            "state": vec,
            "force": force,
            "force_count": self._counts[n].copy(),
        }
        return new, obs

    def _pose(self, state: EnvState) -> np.ndarray:
        if state.view is not None:
            return state.view["ee_pose"]
        return np.stack([d.qpos[self.ids.ee_qpos] for d in state.data])

    def _advance_cpu(self, state, new_target, grip, held, plan: core.FramePlan, disturb=None):
        """MuJoCo C: per world, run the plan's chunks of substeps (ctrl = the chunk's ramp point), copying the raw
        F/T inputs after each sampled chunk into preallocated [B, n, ...] arrays; then compensate all samples of all
        worlds in one :func:`core.compensate_ft` call. ``disturb``: None, or the ``disturb`` variant's
        :func:`core.disturbance_vector` [B, 3] for this control step (a push's force or a lift's offset)."""
        import mujoco

        m, ids, b = self.model, self.ids, self.num_worlds
        n = plan.n
        pt, pg = state.target, state.grip_target
        # controls of every chunk of every world, [B, chunks, 8]: target prev + (new - prev) * frac and finger
        # position (prev + (new - prev) * frac) / 2 (= prev/2 + (new - prev)/2 * frac exactly: halving is exact)
        start = np.empty((b, 8))
        start[:, :6] = pt
        np.multiply(pg[:, None], 0.5, out=start[:, 6:])
        span = np.empty((b, 8))
        np.subtract(new_target, pt, out=span[:, :6])
        np.multiply((grip - pg)[:, None], 0.5, out=span[:, 6:])
        ctrl = start[:, None, :] + span[:, None, :] * plan.chunk_fracs[:, None]
        nsd, nbody = self._sizes
        sd = np.empty((b, n, nsd))
        xip = np.empty((b, n, nbody, 3))
        sp = np.empty((b, n, 3))
        sm = np.empty((b, n, 9))
        vq, vv, vx, vxq, vmp, vmq = views = [np.empty((b,) + shape) for shape in self._view_shapes]
        site, eq, chunks = ids.ft_site, ids.grasp_eq, plan.chunks
        release = ids.held_body >= 0
        step, kinematics = mujoco.mj_step, mujoco.mj_kinematics
        full = self._warn_full

        push = self.disturbance is not None and self.disturbance.kind == "push"
        target = self.disturb_index
        origin = None if disturb is None else state.info["disturb"]["origin"]

        def run(i):
            d = state.data[i]
            if release and not held[i]:
                d.eq_active[eq] = 0
            if disturb is not None:  # constant over the control step, as the MJX step applies it
                if push:
                    d.xfrc_applied[target, :3] = disturb[i]
                else:
                    d.mocap_pos[target] = origin[i] + disturb[i]
            dctrl, dsd, dxip, dsp, dsm = d.ctrl, d.sensordata, d.xipos, d.site_xpos[site], d.site_xmat[site]
            ci, sdi, xi, spi, smi = ctrl[i], sd[i], xip[i], sp[i], sm[i]
            for c, (nstep, slot) in enumerate(chunks):
                dctrl[:8] = ci[c]
                try:
                    step(m, d, nstep)  # positional: a keyword argument costs ~1 us per call in the bindings
                except (mujoco.FatalError, ValueError) as err:
                    if "memory" not in str(err):
                        raise
                    from sim_tasks.mjx_backend import ContactOverflowError

                    raise ContactOverflowError(f"MuJoCo C buffer full in world {i} (arena out of memory): contacts "
                                               "would be dropped; enlarge <size memory=...> of the scene") from err
                if slot >= 0:
                    sdi[slot] = dsd
                    xi[slot] = dxip
                    spi[slot] = dsp
                    smi[slot] = dsm
            kinematics(m, d)  # xpos/xquat of the final state for the task logic and the renderer
            warnings = d.warning.number
            if warnings[full[0]] or warnings[full[1]]:
                from sim_tasks.mjx_backend import ContactOverflowError

                names = [mujoco.mjtWarning(w).name for w in full if warnings[w] > 0]
                raise ContactOverflowError(f"MuJoCo C buffer full in world {i} ({names}): contacts "
                                           "would be dropped; enlarge <size memory=...> of the scene")
            vq[i] = d.qpos
            vv[i] = d.qvel
            vx[i] = d.xpos
            vxq[i] = d.xquat
            vmp[i] = d.mocap_pos
            vmq[i] = d.mocap_quat

        if self._pool is not None:
            list(self._pool.map(run, range(b)))
        else:
            for i in range(b):
                run(i)
        view = dict(zip(self._view_keys, views))
        if not n:
            return np.zeros((b, 0, 6), np.float32), view
        k = b * n
        hs = held if n == 1 else held.repeat(n)
        ft = core.compensate_ft(np, ids, sd.reshape(k, nsd), xip.reshape(k, nbody, 3), sp.reshape(k, 3),
                                sm.reshape(k, 9), hs)
        return ft.reshape(b, n, 6).astype(np.float32), view

    # ------------------------------------------------------------------ metrics / render
    def metrics(self, state: EnvState) -> dict[str, np.ndarray]:
        """Per-world episode metrics (host arrays): success, failed, failure_reason, peak_force, safety_stop, done,
        time."""
        return self._host(state.metrics)

    def _host(self, tree):
        return tree if self._mjx is None else self._mjx.to_host(tree)

    def privileged(self, state: EnvState) -> dict[str, np.ndarray]:
        """Simulator-state quantities for scripted experts (not available to learned policies)."""
        view, target, held, info = self._host((dict(state.view), state.target, state.held, state.info))
        out = self.spec.privileged(np, self.ids, view) if getattr(self.spec, "privileged", None) else {}
        out["ee_pose"] = view["qpos"][:, self.ids.ee_qpos]
        out["target"] = target
        out["held"] = held
        out["time"] = np.full(self.num_worlds, state.steps / robot.CONTROL_HZ)
        out["info"] = info
        return out

    def _render(self, state: EnvState) -> dict[str, np.ndarray]:
        if self._renderer is None:
            from sim_tasks.render import BatchRenderer

            self._renderer = BatchRenderer(self.model, self.num_worlds, self.image_size, robot.CAMERAS,
                                           num_threads=self.num_threads)
        datas = state.data if self._mjx is None else self._mjx.to_mjdata(state)
        hook = None
        if self.spec.render_hook is not None:
            info = self._host(state.info)

            def hook(model, world):
                self.spec.render_hook(model, self.ids, info, world)
        return self._renderer.render(datas, hook)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._pool is not None:
            self._pool.shutdown()
