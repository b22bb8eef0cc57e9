"""Batched environment API shared by all backends (see :func:`sim_tasks.make_env`).

Backends
--------
- ``cpu``: MuJoCo C physics (``mujoco.mj_step``) on one ``MjData`` per world, optionally split over threads
  (``num_threads``; ``mj_step`` releases the GIL). Fastest on a CPU-only machine and the default when JAX has no GPU.
- ``mjx_jax`` / ``mjx_warp``: MJX (``mjx.put_model(impl=...)``); the 20 substeps of a control step are one jitted
  ``lax.scan`` over ``vmap``-ed worlds, see :mod:`sim_tasks.mjx_backend`.

All backends share the scene MJCF, the controller (:func:`sim_tasks.core.update_targets` + per-substep target
ramp), F/T compensation, sampling schedule and the task logic (``TaskSpec.evaluate``), written over ``xp``.

Rendering
---------
- CPU: one ``mujoco.Renderer`` (EGL offscreen, ``MUJOCO_GL=egl``; Mesa llvmpipe on a CPU-only machine) reused for all
  worlds and both cameras, rendering only at 30 Hz at ``image_size`` (default 96) with shadows/reflections off.
- GPU/MJX-warp: the MJX state is copied back to an ``MjData`` per world and rendered with the same renderer; with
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
from typing import Any

import numpy as np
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


class Env:
    """Batched task environment (see module docstring)."""

    def __init__(self, spec: core.TaskSpec, *, num_worlds: int = 1, backend: str = "cpu", image_size: int = 96,
                 variant: str = "default", render: bool = True, ft_noise: tuple[float, float] = (0.05, 0.002),
                 num_threads: int = 1, naconmax: int | None = None, njmax: int | None = None,
                 model_xml: str | None = None, mjx_fast_compile: bool = False):
        import mujoco

        if variant not in spec.variants:
            raise ValueError(f"variant={variant!r} unknown for task {spec.name!r}; expected one of {spec.variants}")
        if backend not in ("cpu", "mjx_jax", "mjx_warp"):
            raise ValueError(f"backend={backend!r}; expected 'cpu', 'mjx_jax' or 'mjx_warp'")
        if num_worlds < 1:
            raise ValueError(f"num_worlds={num_worlds} must be >= 1")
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
        self.failure_reasons = list(core.FAILURE_REASONS)
        self.instruction = spec.instruction
        self.max_episode_steps = spec.max_episode_steps
        self.action_limits = (robot.ACTION_LOW.copy(), robot.ACTION_HIGH.copy())
        self._renderer = None
        self._pool = ThreadPoolExecutor(num_threads) if num_threads > 1 else None
        self._mjx = None
        if backend != "cpu":
            from sim_tasks import mjx_backend

            self._mjx = mjx_backend.MjxStepper(self, impl=backend.split("_")[1], naconmax=naconmax, njmax=njmax,
                                               fast_compile=mjx_fast_compile)

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int) -> tuple[EnvState, dict]:
        """Randomize B worlds from ``seed`` (world i uses ``np.random.default_rng([seed, i])``) and settle one frame."""
        import mujoco

        m, ids, b = self.model, self.ids, self.num_worlds
        datas, inits = [], []
        for i in range(b):
            rng = np.random.default_rng([int(seed), i])
            init = self.spec.sample_init(rng, self.variant)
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
        info = {**info, "init": inits}
        state = EnvState(data=datas, target=target, grip_target=grip, held=held, frame=0, steps=0,
                         metrics=core.init_metrics(np, b), info=info,
                         noise_rng=np.random.default_rng([int(seed), 1_000_003]))
        if self._mjx is not None:
            state.data = self._mjx.put(datas)
        # One settle frame with the targets held: lets the weld/contacts settle and yields the first F/T window.
        state, obs = self._advance(state, np.zeros((b, 6)), grip, settle=True)
        return state, obs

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
    def step(self, state: EnvState, action: Float[np.ndarray, "b 7"]) -> tuple[EnvState, dict]:
        """Advance all worlds by one 30 Hz control step (20 physics substeps)."""
        a = np.asarray(action, np.float64)
        if a.shape != (self.num_worlds, 7):
            raise ValueError(f"action has shape {a.shape}; expected ({self.num_worlds}, 7) = [num_worlds, 7]")
        if not np.all(np.isfinite(a)):
            raise ValueError("action contains NaN/inf")
        a = core.clip_action(np, a)
        return self._advance(state, a[:, :6], a[:, 6])

    def _advance(self, state: EnvState, delta, grip, settle: bool = False):
        ids, b = self.ids, self.num_worlds
        pose = self._pose(state)
        new_target = state.target if settle else core.update_targets(np, state.target, pose, delta)
        held = state.held & ~(np.asarray(grip) > robot.RELEASE_WIDTH) if ids.held_body >= 0 else state.held
        offsets = core.sample_schedule(state.frame)
        if self._mjx is not None:
            data, view, ft = self._mjx.advance(state, new_target, grip, held)
        else:
            ft, view = self._advance_cpu(state, new_target, np.asarray(grip, np.float64), held, offsets)
            data = state.data
        n = len(offsets)
        force = np.zeros((b, robot.MAX_SAMPLES, 6), np.float32)
        force[:, :n] = ft
        frame_peak = np.linalg.norm(ft[..., :3], axis=-1).max(axis=1) if n else np.zeros(b)
        steps = state.steps if settle else state.steps + 1
        view["held"] = held
        view["frame_peak"] = frame_peak
        view["frame_force"] = np.linalg.norm(ft[:, -1, :3], axis=-1) if n else np.zeros(b)
        view["ft"] = ft
        view["frame_fz"] = ft[:, :, 2].mean(axis=1) if n else np.zeros(b)
        view["ee_pose"] = view["qpos"][:, ids.ee_qpos]
        time = steps / robot.CONTROL_HZ
        success, fail, info = self.spec.evaluate(np, ids, view, state.info, self.params)
        metrics = state.metrics
        if not settle:
            metrics = core.merge_metrics(np, metrics, success=np.asarray(success), fail_code=np.asarray(fail),
                                         frame_peak=frame_peak, time=np.full(b, time, np.float32),
                                         safety_limit=self.spec.safety_limit,
                                         max_time=self.max_episode_steps / robot.CONTROL_HZ)
        new = EnvState(data=data, target=new_target, grip_target=np.asarray(grip, np.float64), held=held,
                       frame=state.frame + 1, steps=steps, metrics=metrics, info=info, noise_rng=state.noise_rng,
                       view=view)
        noisy = force.copy()
        if self.ft_noise is not None and (self.ft_noise[0] > 0 or self.ft_noise[1] > 0):
            sd = np.array([self.ft_noise[0]] * 3 + [self.ft_noise[1]] * 3, np.float32)
            noisy[:, :n] += (state.noise_rng.standard_normal((b, n, 6)) * sd).astype(np.float32)
        obs = {
            "images": self._render(new) if self.render_enabled else {},
            "state": self._state_vec(view),
            "force": noisy,
            "force_count": np.full(b, n, np.int32),
        }
        return new, obs

    def _pose(self, state: EnvState) -> np.ndarray:
        if state.view is not None:
            return state.view["qpos"][:, self.ids.ee_qpos]
        if self._mjx is not None:
            return self._mjx.pose(state)
        return np.stack([d.qpos[self.ids.ee_qpos] for d in state.data])

    def _state_vec(self, view) -> np.ndarray:
        ids = self.ids
        width = view["qpos"][:, ids.finger_qpos].sum(-1)
        return np.concatenate([view["qpos"][:, ids.ee_qpos], width[:, None]], axis=-1).astype(np.float32)

    def _advance_cpu(self, state, new_target, grip, held, offsets):
        import mujoco

        m, ids = self.model, self.ids
        prev_t, prev_g = state.target, state.grip_target
        ends = list(offsets)
        if not ends or ends[-1] != robot.SUBSTEPS:
            ends.append(robot.SUBSTEPS)
        sample_set = set(offsets)
        tb = ids.tool_bodies
        extra = [ids.held_body] if ids.held_body >= 0 else []
        bodies = np.concatenate([tb, np.asarray(extra, int)]).astype(int)

        def run(i):
            d = state.data[i]
            if ids.held_body >= 0 and not held[i]:
                d.eq_active[ids.grasp_eq] = 0
            raw, xip, sp, sm = [], [], [], []
            done = 0
            for e in ends:
                frac = e / robot.SUBSTEPS
                d.ctrl[:6] = prev_t[i] + (new_target[i] - prev_t[i]) * frac
                d.ctrl[6:8] = (prev_g[i] + (grip[i] - prev_g[i]) * frac) / 2
                try:
                    mujoco.mj_step(m, d, nstep=e - done)
                except (mujoco.FatalError, ValueError) as err:
                    if "memory" not in str(err):
                        raise
                    from sim_tasks.mjx_backend import ContactOverflowError

                    raise ContactOverflowError(f"MuJoCo C buffer full in world {i} (arena out of memory): contacts "
                                               "would be dropped; enlarge <size memory=...> of the scene") from err
                done = e
                if e in sample_set:
                    a = ids.ft_sensor_adr
                    raw.append(d.sensordata[a : a + 6].copy())
                    xip.append(d.xipos[bodies].copy())
                    sp.append(d.site_xpos[ids.ft_site].copy())
                    sm.append(d.site_xmat[ids.ft_site].copy())
            mujoco.mj_kinematics(m, d)  # xpos/xquat of the final state for the task logic and the renderer
            full = [w for w in (mujoco.mjtWarning.mjWARN_CONTACTFULL, mujoco.mjtWarning.mjWARN_CNSTRFULL)
                    if d.warning[w].number > 0]
            if full:
                from sim_tasks.mjx_backend import ContactOverflowError

                raise ContactOverflowError(
                    f"MuJoCo C buffer full in world {i} ({[mujoco.mjtWarning(w).name for w in full]}): contacts "
                    "would be dropped; enlarge <size memory=...> of the scene")
            return raw, xip, sp, sm

        if self._pool is not None:
            res = list(self._pool.map(run, range(self.num_worlds)))
        else:
            res = [run(i) for i in range(self.num_worlds)]
        n = len(offsets)
        b = self.num_worlds
        ft = np.zeros((b, n, 6))
        if n:
            raw = np.array([r[0] for r in res]).reshape(b * n, 6)
            xip = np.array([r[1] for r in res]).reshape(b * n, len(bodies), 3)
            sp = np.array([r[2] for r in res]).reshape(b * n, 3)
            sm = np.array([r[3] for r in res]).reshape(b * n, 9)
            full_xipos = np.zeros((b * n, m.nbody, 3))
            full_xipos[:, bodies] = xip
            sd = np.zeros((b * n, m.nsensordata))
            sd[:, ids.ft_sensor_adr : ids.ft_sensor_adr + 6] = raw
            ft = core.compensate_ft(np, ids, sd, full_xipos, sp, sm, np.repeat(held, n)).reshape(b, n, 6)
        return ft.astype(np.float32), self._view_cpu(state.data)

    def _view_cpu(self, datas) -> dict:
        return {
            "qpos": np.stack([d.qpos for d in datas]),
            "qvel": np.stack([d.qvel for d in datas]),
            "xpos": np.stack([d.xpos for d in datas]),
            "xquat": np.stack([d.xquat for d in datas]),
            "mocap_pos": np.stack([d.mocap_pos for d in datas]),
            "mocap_quat": np.stack([d.mocap_quat for d in datas]),
        }

    # ------------------------------------------------------------------ metrics / render
    def metrics(self, state: EnvState) -> dict[str, np.ndarray]:
        return state.metrics

    def privileged(self, state: EnvState) -> dict[str, np.ndarray]:
        """Simulator-state quantities for scripted experts (not available to learned policies)."""
        view = dict(state.view)
        out = self.spec.privileged(np, self.ids, view) if getattr(self.spec, "privileged", None) else {}
        out["ee_pose"] = view["qpos"][:, self.ids.ee_qpos]
        out["target"] = state.target
        out["held"] = state.held
        out["time"] = np.full(self.num_worlds, state.steps / robot.CONTROL_HZ)
        out["info"] = state.info
        return out

    def _render(self, state: EnvState) -> dict[str, np.ndarray]:
        import mujoco

        if self._renderer is None:
            os.environ.setdefault("MUJOCO_GL", "egl")
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
            self._scene_opt = mujoco.MjvOption()
            self._scene_opt.sitegroup[:] = 0  # hide sites (the F/T marker) in images
        datas = state.data if self._mjx is None else self._mjx.to_mjdata(state)
        out = {c: np.empty((self.num_worlds, self.image_size, self.image_size, 3), np.uint8) for c in ("head", "wrist")}
        hook = self.spec.render_hook
        for i, d in enumerate(datas):
            if hook is not None:
                hook(self.model, self.ids, state.info, i)
            for cam in ("head", "wrist"):
                self._renderer.update_scene(d, camera=cam, scene_option=self._scene_opt)
                out[cam][i] = self._renderer.render()
        return out

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._pool is not None:
            self._pool.shutdown()
