"""The fast–slow runtime: one VLM prefill per visual cycle, n_t action-expert calls inside it, temporal ensemble.

See the package docstring (``favla.policy``) for the timing model. This module holds the model-agnostic core
(:class:`FastSlowPolicy`), which needs

- ``PolicyModel``: the model's ``prefill`` and ``denoise`` (pure functions of a params pytree) and its sizes;
- an observation builder: ``reset(raw_obs)`` at the episode start and ``__call__(raw_obs) -> Observation``
  (normalized model inputs; stateful across steps because force_history / force_latest span several frames);
- an affine action unnormalization ``raw = norm · scale + offset`` (z-score and quantile maps are both affine).

All per-step work is batched over worlds and runs in three jitted functions (prefill + schedule + noise, AE call +
ensemble insert + act, act only) whose shapes never depend on ν̃ or on the setting, so switching between static
and adaptive settings or N_max values in one process does not recompile.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, Callable, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from favla.policy import ensemble as ens
from favla.policy import schedule
from favla.policy.config import RuntimeConfig
from favla.policy.record import CycleRecord
from favla.types import InputError, Observation, validate_observation
from favla.xla_options import compiler_options


@dataclasses.dataclass(frozen=True)
class PolicyModel:
    """What the runtime needs from a model (hashable: used as a static jit argument).

    ``prefill(params, obs) -> (cache, nu)`` with ``nu`` f32[b] in [0, 1] or None (no variance head);
    ``denoise(params, cache, obs, noise) -> f32[b, H, a_model]`` in normalized action space, ``noise`` f32[b, H,
    noise_dim]. The first ``action_dim`` output dims are the actions (the rest is padding).
    ``entry_params(params, entry) -> params'`` (optional): the part of the tree that ``entry`` ("prefill" or
    "denoise") reads; the runtime hands each jitted step only that part (fewer argument buffers per call).
    """

    prefill: Callable[[Any, Observation], tuple[Any, Any]]
    denoise: Callable[[Any, Any, Observation, jax.Array], jax.Array]
    action_horizon: int
    action_dim: int
    noise_dim: int
    has_variance: bool
    name: str = "model"
    entry_params: Callable[[Any, str], Any] | None = None


@dataclasses.dataclass(frozen=True)
class PrefillResult:
    """One visual cycle's VLM output (``FastSlowPolicy.prefill``): what its AE calls read, and its schedule.

    ``nu`` f32[b] (NaN without a variance head), ``n`` i32[b], ``call_mask`` bool[b, C], ``state`` the cycle-start
    state (for ``fix_state_within_cycle``), ``wall_s`` the prefill's wall time (schedule and noise draw included).
    """

    cycle: int
    cache: Any
    noise: jax.Array
    nu: np.ndarray
    n: np.ndarray
    call_mask: np.ndarray
    state: jax.Array
    wall_s: float


class ObsBuilder(Protocol):
    """Raw env observation (dict of numpy arrays, batched over worlds) → normalized model ``Observation``."""

    def reset(self, raw_obs: dict) -> None: ...

    def __call__(self, raw_obs: dict) -> Observation: ...


@dataclasses.dataclass(frozen=True)
class _Spec:
    model: PolicyModel
    cycle_length: int
    horizon: int
    ensemble_m: float
    ensemble: str


def _prefill_step(spec: _Spec, params, obs: Observation, rng, adaptive, n_max, static_n):
    cache, nu = spec.model.prefill(params, obs)
    b = obs.state.shape[0]
    if nu is None:
        nu_out = jnp.full((b,), jnp.nan, jnp.float32)
        n = jnp.full((b,), static_n, jnp.int32)
    else:
        nu_out = jnp.asarray(nu, jnp.float32).reshape(b)
        n = jnp.where(adaptive, schedule.num_ae_calls(nu_out, n_max), static_n).astype(jnp.int32)
    # Bound the schedule by the cycle length (a static shape) so mode / N_max stay traced values.
    mask = schedule.call_mask(n, spec.cycle_length, spec.cycle_length)
    noise = jax.random.normal(rng, (b, spec.model.action_horizon, spec.model.noise_dim), jnp.float32)
    return cache, nu_out, n, mask, noise


def _finish_action(a, scale, offset, low, high, clip):
    raw = a * scale + offset
    return jnp.where(clip, jnp.clip(raw, low, high), raw)


def _ae_step(spec: _Spec, params, cache, obs, noise, buf, call, t, scale, offset, low, high, clip):
    chunk = spec.model.denoise(params, cache, obs, noise)[..., : spec.model.action_dim]
    # Ensemble in normalized space (affine unnormalization commutes with a convex combination).
    buf = ens.insert(buf, chunk, call, t)
    a, count = ens.act(buf, t, m=spec.ensemble_m, mode=spec.ensemble, cycle_length=spec.cycle_length)
    return buf, _finish_action(a, scale, offset, low, high, clip), count


def _chunk_step(spec: _Spec, params, cache, obs, noise, scale, offset, low, high, clip):
    chunk = spec.model.denoise(params, cache, obs, noise)[..., : spec.model.action_dim]
    return _finish_action(chunk, scale, offset, low, high, clip)


def _act_step(spec: _Spec, buf, t, scale, offset, low, high, clip):
    a, count = ens.act(buf, t, m=spec.ensemble_m, mode=spec.ensemble, cycle_length=spec.cycle_length)
    return _finish_action(a, scale, offset, low, high, clip), count


@functools.lru_cache(maxsize=None)
def _jitted_steps(preset: str) -> tuple[Callable, Callable, Callable, Callable]:
    """(prefill, AE, ensemble-only, whole-chunk) steps jitted with the compiler options of ``preset`` (one set per preset)."""
    def jit(f, entry):
        return jax.jit(f, static_argnames=("spec",), compiler_options=compiler_options(preset, entry) or None)

    return jit(_prefill_step, "prefill"), jit(_ae_step, "denoise"), jit(_act_step, "denoise"), jit(_chunk_step, "denoise")


def check_raw_obs(raw_obs: dict, *, camera_names: tuple[str, ...], state_dim: int, num_worlds: int | None,
                  images_required: bool = True) -> int:
    """Validate a raw env observation batch (the sim API's obs dict); returns the batch size.

    Raises ``InputError`` naming the field: missing cameras, wrong shapes/dtypes, NaN/Inf in state or force,
    force_count outside [0, rows]. ``images_required=False`` (a step that starts no visual cycle) accepts an obs
    without ``images`` or with some cameras missing; the images it has are still checked.
    """
    if not isinstance(raw_obs, dict):
        raise InputError(f"obs: expected a dict with images/state/force/force_count, got {type(raw_obs).__name__}")
    for key in ("images", "state", "force", "force_count"):
        if key not in raw_obs and (key != "images" or images_required):
            raise InputError(f"obs: missing key {key!r}; expected images, state, force, force_count")
    state = np.asarray(raw_obs["state"])
    if state.ndim != 2 or state.shape[1] != state_dim:
        raise InputError(f"obs['state']: expected shape (b, {state_dim}), got {state.shape}")
    b = state.shape[0]
    if num_worlds is not None and b != num_worlds:
        raise InputError(f"obs['state']: expected {num_worlds} worlds (as at reset), got {b}")
    if not np.all(np.isfinite(state)):
        raise InputError("obs['state']: contains NaN or Inf")
    force = np.asarray(raw_obs["force"])
    if force.ndim != 3 or force.shape[0] != b or force.shape[2] != 6:
        raise InputError(f"obs['force']: expected shape ({b}, rows, 6), got {force.shape}")
    if not np.all(np.isfinite(force)):
        raise InputError("obs['force']: contains NaN or Inf")
    count = np.asarray(raw_obs["force_count"])
    if count.shape != (b,):
        raise InputError(f"obs['force_count']: expected shape ({b},), got {count.shape}")
    if not np.issubdtype(count.dtype, np.integer):
        raise InputError(f"obs['force_count']: expected integer sample counts, got dtype {count.dtype}")
    if np.any(count < 0) or np.any(count > force.shape[1]):
        raise InputError(f"obs['force_count']: expected values in [0, {force.shape[1]}], got {count.tolist()}")
    images = raw_obs.get("images", {})
    for cam in camera_names:
        if cam not in images:
            if not images_required:
                continue
            raise InputError(f"obs['images']: missing camera {cam!r}; the model expects {list(camera_names)}")
        img = np.asarray(images[cam])
        if img.ndim != 4 or img.shape[0] != b or img.shape[3] != 3:
            raise InputError(f"obs['images'][{cam!r}]: expected shape ({b}, h, w, 3), got {img.shape}")
        if img.dtype != np.uint8:
            raise InputError(f"obs['images'][{cam!r}]: expected uint8 pixels, got dtype {img.dtype}")
    return b


def _action_limits(limits: Any, a: int) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` float32 ``[a]`` each, ``low <= high`` (a swapped pair would pin every action to one bound)."""
    try:
        low, high = (np.asarray(x, np.float32) for x in limits)
    except (TypeError, ValueError):
        raise InputError(f"action_limits: expected a pair (low, high) of shape ({a},) each") from None
    if low.shape != (a,) or high.shape != (a,):
        raise InputError(f"action_limits: expected (low, high) of shape ({a},) each, got {low.shape} and {high.shape}")
    if not np.all(low <= high):
        bad = np.flatnonzero(~(low <= high)).tolist()
        raise InputError(f"action_limits: expected low <= high, violated at action dims {bad} (swapped?)")
    return low, high


class FastSlowPolicy:
    """Closed-loop fast–slow policy over a batch of worlds.

    Usage::

        policy = FastSlowPolicy(params, pmodel, builder, RuntimeConfig(mode="adaptive", n_max=4),
                                action_scale=std, action_offset=mean, action_limits=env.action_limits)
        policy.reset(raw_obs, episode_seed=0)
        for _ in range(T):
            action = policy.step(raw_obs)        # np.float32 [b, action_dim], unnormalized
            state, raw_obs = env.step(state, action)
        policy.records                           # list[CycleRecord], one per visual cycle
    """

    def __init__(
        self,
        params: Any,
        model: PolicyModel,
        obs_builder: ObsBuilder,
        config: RuntimeConfig,
        *,
        action_scale: Float[Array, " a"] | np.ndarray | None = None,
        action_offset: Float[Array, " a"] | np.ndarray | None = None,
        action_limits: tuple[np.ndarray, np.ndarray] | None = None,
        camera_names: tuple[str, ...] = ("head", "wrist"),
        state_dim: int | None = None,
        validate: dict | None = None,
    ) -> None:
        if config.mode == "adaptive" and not model.has_variance:
            raise ValueError(
                f"RuntimeConfig.mode='adaptive' needs a model with a force-variance head; {model.name!r} has none "
                f"(use mode='static' with static_n for baselines)"
            )
        self.params = params
        split = model.entry_params or (lambda p, _entry: p)
        self._prefill_params, self._denoise_params = split(params, "prefill"), split(params, "denoise")
        self.model = model
        self.builder = obs_builder
        config = config.resolved(model.action_horizon)  # cycle_length=None: the model's default_cycle_length
        self.config = config
        self.horizon = config.horizon(model.action_horizon)
        self.spec = _Spec(model, config.cycle_length, self.horizon, float(config.ensemble_m), config.ensemble)
        self._prefill_step, self._ae_step, self._act_step, self._chunk_step = _jitted_steps(config.compiler_options)
        a = model.action_dim
        self._scale = jnp.asarray(np.ones(a) if action_scale is None else action_scale, jnp.float32).reshape(a)
        self._offset = jnp.asarray(np.zeros(a) if action_offset is None else action_offset, jnp.float32).reshape(a)
        if action_limits is None:
            low, high, clip = np.full(a, -np.inf), np.full(a, np.inf), False
        else:
            low, high = _action_limits(action_limits, a)
            clip = config.clip_actions
        self._low, self._high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
        self._clip = jnp.asarray(bool(clip))
        self.camera_names = tuple(camera_names)
        self.state_dim = state_dim if state_dim is not None else a
        self._validate = validate  # kwargs of favla.types.validate_observation for the built obs (or None)
        self.records: list[CycleRecord] = []
        self._b: int | None = None

    # ------------------------------------------------------------------ episode control
    def reset(self, raw_obs: dict, *, episode_seed: int = 0) -> None:
        """Start an episode for the batch in ``raw_obs``; ``episode_seed`` picks the per-cycle noise stream."""
        self._b = None
        b = check_raw_obs(raw_obs, camera_names=self.camera_names, state_dim=self.state_dim, num_worlds=None)
        self._b = b
        self.builder.reset(raw_obs)
        self.t = 0
        self.cycle = -1
        self.buf = ens.init_buffer(b, self.horizon, self.model.action_dim)
        self._key = jax.random.fold_in(jax.random.PRNGKey(self.config.seed), episode_seed)
        self.records = []
        self._cur: CycleRecord | None = None
        self._cycle_state = None

    def prefill(self, obs: Observation, cycle: int) -> "PrefillResult":
        """Run the VLM for visual cycle ``cycle`` on ``obs`` (a built observation with images): KV cache, ν̃, the
        cycle's AE schedule and its noise ε. Reads only the params and the episode's key, so it may run on another
        thread while :meth:`fast_step` serves the previous cycle (``favla.policy.executor``)."""
        cfg = self.config
        rng = jax.random.fold_in(self._key, cycle)  # fresh ε every cycle, shared by its AE calls
        t0 = time.perf_counter()
        cache, nu, n, mask, noise = self._prefill_step(
            self.spec, self._prefill_params, obs, rng,
            jnp.asarray(cfg.mode == "adaptive"), jnp.asarray(cfg.n_max, jnp.int32),
            jnp.asarray(cfg.static_n, jnp.int32),
        )
        nu, n, mask = jax.device_get((nu, n, mask))
        # Copy: on CPU jnp.asarray may alias the caller's numpy buffer, which the env may overwrite in place.
        state = jnp.array(obs.state, copy=True)
        return PrefillResult(cycle, cache, noise, np.asarray(nu), np.asarray(n), np.asarray(mask), state,
                             time.perf_counter() - t0)

    def install(self, pre: "PrefillResult") -> CycleRecord:
        """Make ``pre`` the cycle that the following AE calls read, starting at the current step."""
        c, b, a = self.config.cycle_length, self._b, self.model.action_dim
        self.cycle = pre.cycle
        self.cache, self.noise, self._cycle_state = pre.cache, pre.noise, pre.state
        self._cur = CycleRecord(
            cycle=pre.cycle, start_step=self.t, nu=pre.nu, n=pre.n, call_mask=pre.call_mask,
            prefill_wall_s=pre.wall_s, step_wall_s=np.full(c, np.nan), obs_wall_s=np.full(c, np.nan),
            actions=np.full((c, b, a), np.nan, np.float32), covered=np.zeros((c, b), np.int32), steps=0,
        )
        self.records.append(self._cur)
        return self._cur

    def _new_cycle(self, obs: Observation) -> None:
        self.install(self.prefill(obs, self.cycle + 1))

    def build(self, raw_obs: dict, *, images: bool) -> tuple[Observation, float]:
        """Check ``raw_obs`` and push it into the observation builder (force windows advance by one step): the
        model observation and the seconds it took. ``images=False`` builds blank images (only a prefill reads
        them); the raw obs may then lack them."""
        check_raw_obs(raw_obs, camera_names=self.camera_names, state_dim=self.state_dim, num_worlds=self._b,
                      images_required=images)
        t0 = time.perf_counter()
        obs = self.builder(raw_obs if images else {**raw_obs, "images": {}})
        if self._validate is not None:
            validate_observation(obs, **self._validate)
        return obs, time.perf_counter() - t0

    def fast_step(self, obs: Observation, call: np.ndarray, *, slot: int | None = None,
                  obs_wall_s: float = float("nan")) -> tuple[np.ndarray, np.ndarray]:
        """The action at the current step ``t`` from the installed cycle: one AE call for the worlds in ``call``
        (bool[b]; none: the ensemble alone), then the ensemble; ``t`` advances. ``slot``: the cycle offset the
        step is recorded at in the cycle's record (None: not recorded). Returns (action f32[b, a], covering chunk
        counts i32[b]); a step no chunk covers raises."""
        cfg = self.config
        call = np.asarray(call, bool)
        t_arr = jnp.asarray(self.t, jnp.int32)
        t1 = time.perf_counter()
        if call.any():
            ae_obs = obs.replace(state=self._cycle_state) if cfg.fix_state_within_cycle else obs
            self.buf, action, count = self._ae_step(
                self.spec, self._denoise_params, self.cache, ae_obs, self.noise, self.buf, jnp.asarray(call), t_arr,
                self._scale, self._offset, self._low, self._high, self._clip,
            )
        else:
            action, count = self._act_step(
                self.spec, self.buf, t_arr, self._scale, self._offset, self._low, self._high, self._clip
            )
        action, count = jax.device_get((action, count))
        if slot is not None:
            rec = self._cur
            rec.step_wall_s[slot] = time.perf_counter() - t1
            rec.obs_wall_s[slot] = obs_wall_s
            rec.actions[slot] = action
            rec.covered[slot] = count
            rec.steps = slot + 1
        if np.any(count == 0):
            raise RuntimeError(f"step {self.t}: no chunk covers this step for worlds {np.flatnonzero(count == 0)}")
        self.t += 1
        return np.asarray(action, np.float32), np.asarray(count)

    def predict_chunk(self, obs: Observation, rng: jax.Array) -> dict[str, Any]:
        """One prefill and one AE call on ``obs`` with noise from ``rng``: the whole chunk, unnormalized and
        clipped (``actions`` f32[b, H, a]), with ``nu`` f32[b], the schedule's ``n`` i32[b] and the wall times
        ``prefill_s`` / ``ae_s`` (openpi's request/response loop; no ensemble, no episode state)."""
        cfg = self.config
        t0 = time.perf_counter()
        cache, nu, n, _, noise = self._prefill_step(
            self.spec, self._prefill_params, obs, rng, jnp.asarray(cfg.mode == "adaptive"),
            jnp.asarray(cfg.n_max, jnp.int32), jnp.asarray(cfg.static_n, jnp.int32),
        )
        nu, n = jax.device_get((nu, n))
        t1 = time.perf_counter()
        chunk = self._chunk_step(self.spec, self._denoise_params, cache, obs, noise, self._scale, self._offset,
                                 self._low, self._high, self._clip)
        chunk = np.asarray(jax.device_get(chunk), np.float32)
        return {"actions": chunk, "nu": np.asarray(nu), "n": np.asarray(n), "prefill_s": t1 - t0,
                "ae_s": time.perf_counter() - t1}

    def step(self, raw_obs: dict) -> np.ndarray:
        """The action (f32[b, action_dim], unnormalized, clipped to the limits) to execute at the current step."""
        if self._b is None:
            raise RuntimeError("FastSlowPolicy.step called before reset")
        s = self.t % self.config.cycle_length
        obs, obs_wall = self.build(raw_obs, images=s == 0)
        if s == 0:
            self._new_cycle(obs)
        action, _ = self.fast_step(obs, self._cur.call_mask[:, s], slot=s, obs_wall_s=obs_wall)
        return action

    @property
    def needs_images(self) -> bool:
        """Whether the next ``step`` reads camera images: it starts a visual cycle (or the episode is not reset).
        An env may skip rendering the frames before other steps (``Env.step(..., render=policy.needs_images)``);
        their obs may lack ``images``."""
        return self._b is None or self.t % self.config.cycle_length == 0

    def warmup(self, raw_obs: dict) -> float:
        """Compile (or load from the persistent cache) every jitted function on this batch shape, outside any
        timed episode; leaves the policy un-reset (call ``reset`` next). Returns the seconds it took.

        Runs one cycle and the next cycle's first step, then one AE call and one ensemble-only step on a buffer that
        a previous call produced: jit specializes on whether its inputs are fresh (uncommitted) or outputs of an
        earlier computation (committed), so both variants of each function are compiled here.
        """
        t0 = time.perf_counter()
        self.reset(raw_obs)
        for _ in range(self.config.cycle_length + 1):
            self.step(raw_obs)
        obs = self.builder(raw_obs)
        call = jnp.ones((self._b,), bool)
        t = jnp.asarray(self.t, jnp.int32)
        buf, a, c = self._ae_step(self.spec, self._denoise_params, self.cache, obs, self.noise, self.buf, call, t, self._scale,
                             self._offset, self._low, self._high, self._clip)
        for b in (buf, self.buf):
            jax.block_until_ready(self._act_step(self.spec, b, t, self._scale, self._offset, self._low, self._high,
                                            self._clip))
        self._b = None
        self.records = []
        return time.perf_counter() - t0

    # ------------------------------------------------------------------ accounting
    @property
    def policy_wall_s(self) -> float:
        """Policy compute so far this episode (all worlds together), seconds."""
        return float(sum(r.policy_wall_s for r in self.records))
