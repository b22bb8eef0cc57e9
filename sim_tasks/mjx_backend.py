"""MJX physics behind the :class:`sim_tasks.env.Env` API (``backend="mjx_jax"`` or ``"mjx_warp"``).

One jitted function (``control_step``) is the whole control step of all worlds: the controller target update,
``vmap`` over worlds of a ``lax.scan`` over the 20 physics substeps (``mjx.step``) with the same per-substep target
ramp as the MuJoCo C path, the tool-weight compensation of the F/T samples picked on the global 200 Hz grid (the
frame's sampling plan is looked up by its traced phase), the sensor noise, and the task logic and metrics
(:func:`sim_tasks.core.finish_frame` with ``xp=jnp``: the same code as the CPU backend's). The episode state
stays on the device between control steps; each step copies back only the observation's state and force (and
MJX-Warp's overflow mask), so the host work per step is one dispatch and one small transfer. Sensor noise comes
from a ``jax.random`` key seeded from the episode's NumPy Generator: the same distribution as the CPU backend's,
not the same draws.

Contact buffers. ``impl="jax"``: MJX-JAX allocates a fixed contact slot for every explicit ``<pair>`` (plus the
filtered geom pairs; our scenes use explicit pairs only), so contacts cannot be dropped; the size is reported as
``stepper.ncon``. ``impl="warp"``: ``naconmax``/``njmax`` are passed to ``mjx.put_data`` explicitly (default 64 contacts
per world in a buffer shared by all worlds, 512 constraint rows) and the per-world ``overflow`` bitmask is checked
after every control step; any buffer overflow (every bit but the solver's iteration limits) raises
:class:`ContactOverflowError` instead of silently dropping contacts. The MuJoCo C path checks
``mjData.warning`` (contact / constraint buffer full) the same way.

Line search (``impl="jax"``). MJX-JAX runs its line search as a fixed-length scan of ``opt.ls_iterations`` steps of
three cost evaluations each; under ``vmap`` each step's "already converged" branch becomes a select, so every step
runs in every Newton iteration of every world. The device model therefore carries its own cap,
``robot.MJX_JAX_LS_ITERATIONS`` (4: bit-identical results on the experts' rollouts), instead of the MJCF's 10, which
MuJoCo C and MJX-Warp keep (their searches stop when they converge). ``Env(mjx_ls_iterations=N)`` overrides it for
either impl (``sim_tasks.bench --mjx-ls-iterations``); ``experiments/gpu/ls_cap.py`` measures what a cap does to
the experts' trajectories.

CUDA graphs (``impl="warp"``, ``warp_graph_mode``). MJX's default on a GPU, Warp's ``WARP`` mode, captures a graph
keyed by the call's buffer addresses and replays it only for the same addresses (``warp/_src/jax/ffi.py``).
``env.step`` hands the jitted step new input buffers every control step, so under that mode a step most likely
re-captures. Measured under it (H100, usb at 4096 worlds, experiments/results/sim_bench_gpu.md): 795k physics steps/s through ``env.step``
against 1.51M for the same jitted step called again on unchanged buffers, and the process's second scene (gear)
failed with "Warp error: unknown stream" when it began a capture. The default here is ``JAX``: XLA records Warp's
kernels in its own command buffers (or launches them), whatever the addresses, as MJX already does on the CPU. Not
yet timed on a GPU; ``warp_staged`` (fixed staging buffers, one graph replayed) and ``warp`` stay selectable for the
A/B (``sim_tasks.bench --warp-graph-mode``).

Rendering: states are copied back into ``MjData`` and rendered with the CPU renderer (see :mod:`sim_tasks.env`);
with warp installed, ``mjx.create_render_context``/``mjx.render`` can render on the device instead.
"""

from __future__ import annotations

import copy
import dataclasses
import functools

import numpy as np

from sim_tasks import core, robot


def _to_device(x: np.ndarray):
    """A host array as a device array by a plain transfer (``jnp.asarray`` of a NumPy array runs an identity program,
    compiled once per shape); 64-bit dtypes become 32-bit as jax's defaults have them."""
    import jax

    return jax.device_put(x)


class ContactOverflowError(RuntimeError):
    """A contact or constraint buffer overflowed: the physics would have dropped contacts."""


@functools.lru_cache(maxsize=None)
def _warp_buffer_overflow_mask() -> int:
    """Bits of MJX-Warp's per-world ``overflow`` bitmask that mean a full buffer (contacts, constraint rows,
    broad/narrow phase, ...), i.e. everything but the solver's ITERATIONS / LS_ITERATIONS limits (not a dropped
    contact). Values of mujoco_warp's ``OverflowType`` (bits 0-8 and 11), read from the vendored copy if present."""
    try:
        from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType as T

        return int(T.ALL) & ~int(T.ITERATIONS) & ~int(T.LS_ITERATIONS)
    except ImportError:
        return 0b1001_1111_1111


WARP_GRAPH_MODES = ("jax", "warp", "warp_staged", "warp_staged_ex", "none")
"""``warp_graph_mode`` values: the members of ``warp.JaxCallableGraphMode``, lower case (module docstring)."""


def check_warp_graph_mode(name: str) -> str:
    """``name`` if it is one of :data:`WARP_GRAPH_MODES`, else ``ValueError`` naming the field."""
    if name not in WARP_GRAPH_MODES:
        raise ValueError(f"warp_graph_mode={name!r}; expected one of {WARP_GRAPH_MODES}")
    return name


class MjxStepper:
    def __init__(self, env, *, impl: str, naconmax: int | None = None, njmax: int | None = None,
                 fast_compile: bool = False, warp_graph_mode: str = "jax", ls_iterations: int | None = None):
        import jax
        import jax.numpy as jnp

        from favla.cache import warp_kernel_cache_dir

        warp_kernel_cache_dir()  # Warp's kernel cache under the project cache (read when warp initializes)
        from mujoco import mjx

        put_kw = {}
        if impl == "warp":
            try:
                import warp as wp
            except ImportError as e:  # optional extra
                raise ImportError("backend='mjx_warp' needs warp-lang: pip install -e .[warp]") from e
            put_kw["graph_mode"] = wp.JaxCallableGraphMode[warp_graph_mode.upper()]
        self.env = env
        self.impl = impl
        m = env.model
        b = env.num_worlds
        self.naconmax = naconmax or 64 * b
        self.njmax = njmax or 512
        if ls_iterations is None and impl == "jax":
            ls_iterations = robot.MJX_JAX_LS_ITERATIONS
        put_m = m
        if ls_iterations is not None and ls_iterations != m.opt.ls_iterations:
            put_m = copy.copy(m)  # the device model's own cap; env.model (and the MuJoCo C path) keep the MJCF's
            put_m.opt.ls_iterations = ls_iterations
        self.mx = mjx.put_model(put_m, impl=impl, **put_kw)
        ids = env.ids

        mx = self.mx
        site = ids.ft_site

        def world_frame(d, prev_t, new_t, prev_g, new_g, fracs):
            def sub(d, frac):
                ctrl = jnp.concatenate([prev_t + (new_t - prev_t) * frac,
                                        jnp.repeat((prev_g + (new_g - prev_g) * frac) / 2, 2)])
                d = d.replace(ctrl=ctrl.astype(d.ctrl.dtype))
                d = mjx.step(mx, d)
                return d, (d.sensordata, d.xipos, d.site_xpos[site], d.site_xmat[site])

            d, rec = jax.lax.scan(sub, d, fracs)
            d = mjx.kinematics(mx, d)  # final-state poses for the task logic and the renderer (as mj_kinematics)
            return d, rec

        grasp_eq = ids.grasp_eq if ids.held_body >= 0 else None

        def physics(d, prev_t, new_t, prev_g, new_g, fracs, held, idx):
            """The 20 substeps of all worlds, then the compensated F/T at the substeps ``idx`` [MAX_SAMPLES]."""
            if grasp_eq is not None:  # the grasp weld follows `held` (released once the gripper opens)
                d = d.replace(eq_active=d.eq_active.at[:, grasp_eq].set(held.astype(d.eq_active.dtype)))
            d, rec = jax.vmap(world_frame, in_axes=(0, 0, 0, 0, 0, None))(d, prev_t, new_t, prev_g, new_g, fracs)
            bsz, ns = rec[0].shape[0], idx.shape[0]
            # only the sampled substeps are compensated (7 of 20)
            sd, xip, sp, sm = (x[:, idx].reshape((bsz * ns,) + x.shape[2:]) for x in rec)
            ft = core.compensate_ft(jnp, ids, sd, xip, sp, sm, jnp.repeat(held, ns))
            view = {"qpos": d.qpos, "qvel": d.qvel, "xpos": d.xpos, "xquat": d.xquat, "mocap_pos": d.mocap_pos,
                    "mocap_quat": d.mocap_quat}
            return d, ft.reshape(bsz, ns, 6), view

        # the sampling plan of each frame phase as tables indexed by the traced phase: per-substep ramp fraction,
        # the substeps sampled (padded to MAX_SAMPLES with a mask) and the sample count
        plans = [core.frame_plan(p) for p in range(core.PLAN_PERIOD)]
        fracs_tab = np.stack([p.substep_fracs for p in plans]).astype(np.float32)
        idx_tab = np.zeros((core.PLAN_PERIOD, robot.MAX_SAMPLES), np.int32)
        valid_tab = np.zeros((core.PLAN_PERIOD, robot.MAX_SAMPLES), np.float32)
        for p, plan in enumerate(plans):
            idx_tab[p, : plan.n] = plan.sample_idx
            valid_tab[p, : plan.n] = 1
        n_tab = np.array([p.n for p in plans], np.int32)
        noise_sd = env._noise_sd
        spec, params, max_time = env.spec, env.params, env._max_time
        release = ids.held_body >= 0
        dist, dist_index = env.disturbance, env.disturb_index

        def disturb(d, info, steps):
            """The disturb variant's push (xfrc_applied) or lift (mocap_pos) for this control step, as the MuJoCo C
            path sets it: constant over the step's substeps."""
            vec = core.disturbance_vector(jnp, info["disturb"], steps)
            if dist.kind == "push":
                return d.replace(xfrc_applied=d.xfrc_applied.at[:, dist_index, :3].set(vec.astype(d.xfrc_applied.dtype)))
            pos = (info["disturb"]["origin"] + vec).astype(d.mocap_pos.dtype)
            return d.replace(mocap_pos=d.mocap_pos.at[:, dist_index].set(pos))

        def control_step(d, target, grip_t, held, info, metrics, key, action, ctl):
            """One 30 Hz control step of all worlds, as :meth:`sim_tasks.env.Env._advance` on the host: ctl =
            int32 [frame phase, steps after the frame, settle]; action f32[B, 7] (pose delta, gripper width)."""
            phase, steps, settle = ctl[0], ctl[1], ctl[2] > 0
            delta, grip = action[:, :6], action[:, 6]
            pose = d.qpos[:, ids.ee_qpos]
            new_t = jnp.where(settle, target, core.update_targets(jnp, target, pose, delta))
            if release:
                held = held & (grip <= robot.RELEASE_WIDTH)
            if dist is not None:
                d = disturb(d, info, steps)
            d, ft, view = physics(d, target, new_t, grip_t, grip, jnp.asarray(fracs_tab)[phase], held,
                                  jnp.asarray(idx_tab)[phase])
            valid = jnp.asarray(valid_tab)[phase][None, :, None]
            ft = ft * valid  # [B, MAX_SAMPLES, 6], zero padded
            noise = None
            if noise_sd is not None:
                key, sub = jax.random.split(key)
                noise = jax.random.normal(sub, ft.shape, ft.dtype) * jnp.asarray(noise_sd) * valid
            view, info, metrics, vec, force = core.finish_frame(
                jnp, spec, ids, params, view=view, ft=ft, n=jnp.asarray(n_tab)[phase], held=held, info=info,
                metrics=metrics, time=steps.astype(jnp.float32) / robot.CONTROL_HZ, settle=settle, noise=noise,
                max_time=max_time)
            if dist is not None:
                info = {**info, "disturb": core.track_disturbance(jnp, dist, info["disturb"], view["frame_peak"],
                                                                  steps, settle)}
            overflow = getattr(getattr(d, "_impl", None), "overflow", None)
            return d, new_t, grip, held, info, metrics, key, view, vec, force, overflow

        # fast_compile: XLA CPU backend at optimization level 0 — compiles several times faster, runs slower; used by
        # the tests on a small CPU machine (numerics are the same float32 physics)
        opts = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True} if fast_compile else None
        self._step = jax.jit(control_step, compiler_options=opts) if opts else jax.jit(control_step)
        self._device = jax.devices()[0]
        self._mjx = mjx

    @property
    def ls_iterations(self) -> int:
        """The device model's line-search cap (module docstring, "Line search")."""
        return int(self.mx.opt.ls_iterations)

    # --------------------------------------------------------------- host <-> device
    def put(self, datas):
        """Batched mjx.Data from per-world MjData: world 0 is converted, then the per-world *state* fields are
        overwritten from stacked host arrays (derived quantities are recomputed by the first ``mjx.step``), so reset
        costs one host->device transfer per field whatever the number of worlds. The batch is built by ``vmap``-ing
        ``replace`` over the stacked fields: every other field is broadcast to the batch, except MJX-Warp's buffers
        that all worlds share (contacts, constraint rows: ``naconmax`` / ``njmax`` in total), which stay unbatched."""
        import jax

        kw = {}
        if self.impl == "warp":
            kw = {"naconmax": self.naconmax, "njmax": self.njmax}
        d0 = self._mjx.put_data(self.env.model, datas[0], impl=self.impl, **kw)
        fields = {}
        for f in ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "eq_active", "qacc_warmstart",
                  "xpos", "xquat", "xipos", "site_xpos", "site_xmat", "sensordata"):
            ref = getattr(d0, f)
            fields[f] = _to_device(np.stack([np.asarray(getattr(d, f)).reshape(ref.shape) for d in datas])
                                   .astype(ref.dtype))
        batched = jax.vmap(lambda f: d0.replace(**f))(fields)
        # committed device arrays, like the jitted step's outputs: otherwise the step compiles twice
        batched = jax.device_put(batched, jax.devices()[0])
        if self.impl == "jax":
            self.ncon = int(batched._impl.contact.dist.shape[1])
        return batched

    def to_mjdata(self, state):
        import mujoco

        m = self.env.model
        out = []
        qpos, qvel = np.asarray(state.data.qpos), np.asarray(state.data.qvel)
        mp, mq = np.asarray(state.data.mocap_pos), np.asarray(state.data.mocap_quat)
        for i in range(qpos.shape[0]):
            d = mujoco.MjData(m)
            d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
            if m.nmocap:
                d.mocap_pos[:], d.mocap_quat[:] = mp[i], mq[i]
            mujoco.mj_kinematics(m, d)
            out.append(d)
        return out

    # --------------------------------------------------------------- step
    def step_inputs(self, state, delta, grip, settle: bool = False) -> tuple:
        """Committed device inputs of the jitted control step (``raw_step``) for the control step after ``state``
        (a state built by another backend, e.g. MuJoCo C's, is accepted: its host arrays are transferred, its noise
        key derived from its ``noise_rng``)."""
        import jax

        key = state.noise_key
        if key is None:  # the episode's device noise stream, seeded once from its host Generator
            key = jax.random.key(int(state.noise_rng.integers(2**31)))
        info = {k: v for k, v in state.info.items() if k != "init"}  # "init": per-world host dicts from reset
        steps = state.steps if settle else state.steps + 1
        ctl = np.array([state.frame % core.PLAN_PERIOD, steps, settle], np.int32)
        action = np.concatenate([np.asarray(delta, np.float32), np.asarray(grip, np.float32)[:, None]], axis=-1)
        # committed like the step's outputs (uncommitted host inputs would compile the step a second time)
        host = jax.device_put((state.target, state.grip_target, state.held, info, state.metrics, key, action, ctl),
                              self._device)
        return (state.data, *host)

    def raw_step(self, *args):
        """The jitted control step on :meth:`step_inputs`: every output stays on the device."""
        return self._step(*args)

    def control_step(self, state, delta, grip, settle: bool = False):
        """Advance all worlds one control step on the device; returns the new state (its arrays on the device) and
        the observation's ``state`` and ``force`` as host arrays (one transfer, which waits for the step)."""
        import jax

        d, target, grip_t, held, info, metrics, key, view, vec, force, overflow = self._step(
            *self.step_inputs(state, delta, grip, settle))
        vec, force, overflow = jax.device_get((vec, force, overflow))
        self.check_overflow(overflow)
        if "init" in state.info:
            info = {**info, "init": state.info["init"]}
        new = dataclasses.replace(state, data=d, target=target, grip_target=grip_t, held=held,
                                  frame=state.frame + 1, steps=state.steps if settle else state.steps + 1,
                                  metrics=metrics, info=info, noise_key=key, view=view)
        return new, {"state": vec, "force": force}

    @staticmethod
    def to_host(tree):
        """A pytree of device arrays as NumPy arrays (one batched transfer)."""
        import jax

        return jax.device_get(tree)

    def check_overflow(self, overflow) -> None:
        """Raise :class:`ContactOverflowError` if a host copy of MJX-Warp's per-world ``overflow`` bitmask (None for
        MJX-JAX, whose contact slots are fixed) shows a full buffer."""
        if overflow is not None and np.any(np.asarray(overflow) & _warp_buffer_overflow_mask()):
            raise ContactOverflowError(
                f"MJX-{self.impl} contact/constraint buffer overflow (bitmask {np.asarray(overflow).tolist()}): raise "
                f"naconmax (now {self.naconmax}) / njmax (now {self.njmax}) in make_env(...)")
