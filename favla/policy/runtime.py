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

Safety contract: every action ``step`` returns is finite and inside the action limits (when given). A chunk with a
non-finite value never enters the ensemble; an input beyond ``RuntimeConfig.max_input_z`` training std (or
non-finite after normalization) never reaches the model; an action that would break the contract is never
returned. Each such case raises (``on_unsafe="raise"``: ``UnsafeActionError`` / ``InputError`` naming the world,
field and value) or, with ``on_unsafe="hold"``, holds that world's hold action, empties its ensemble buffer and
appends a :class:`SafetyEvent` to ``policy.safety_events``.
"""

from __future__ import annotations

import collections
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
from favla.policy.config import FORCE_MASK_FIELDS, RuntimeConfig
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
    # denoise also takes ``prefix_age=`` i32[b], the steps since the cycle's prefix observation
    # (ModelConfig.prefix_age_embedding); the runtime passes it only then
    uses_prefix_age: bool = False


@dataclasses.dataclass(frozen=True)
class PrefillResult:
    """One visual cycle's VLM output (``FastSlowPolicy.prefill``): what its AE calls read, and its schedule.

    ``nu`` f32[b] (NaN without a variance head), ``n`` i32[b], ``call_mask`` bool[b, C], ``state`` the cycle-start
    state (for ``fix_state_within_cycle``), ``wall_s`` the prefill's wall time (schedule and noise draw included),
    ``tainted`` bool[b] the worlds whose prefix inputs were unsafe (their AE calls are skipped this cycle).
    """

    cycle: int
    cache: Any
    noise: jax.Array
    nu: np.ndarray
    n: np.ndarray
    call_mask: np.ndarray
    state: jax.Array
    wall_s: float
    tainted: np.ndarray | None = None  # bool[b]: worlds whose prefix input was unsafe (no AE call this cycle)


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


def _denoise(spec: _Spec, params, cache, obs, noise, age):
    """The model's AE call; ``age`` (i32 scalar: steps since the prefix's observation) reaches a model that reads
    it."""
    if spec.model.uses_prefix_age:
        age = jnp.broadcast_to(jnp.asarray(age, jnp.int32), (obs.state.shape[0],))
        return spec.model.denoise(params, cache, obs, noise, prefix_age=age)
    return spec.model.denoise(params, cache, obs, noise)


def _ae_step(spec: _Spec, params, cache, obs, noise, buf, call, t, prefix_t, scale, offset, low, high, clip):
    # the prefix's age: steps from its observation (step prefix_t) to this call's (step t)
    chunk = _denoise(spec, params, cache, obs, noise, t - prefix_t)[..., : spec.model.action_dim]
    # a chunk with any non-finite value is not stored: the ensemble would blend it into the next E steps
    chunk_ok = jnp.all(jnp.isfinite(chunk[:, : buf.horizon]), axis=(1, 2))
    # Ensemble in normalized space (affine unnormalization commutes with a convex combination).
    buf = ens.insert(buf, chunk, call & chunk_ok, t)
    a, count = ens.act(buf, t, m=spec.ensemble_m, mode=spec.ensemble, cycle_length=spec.cycle_length)
    return buf, _finish_action(a, scale, offset, low, high, clip), count, chunk_ok


def _forget_worlds(buf: ens.EnsembleBuffer, mask) -> ens.EnsembleBuffer:
    """Empty the ensemble buffer of the worlds in ``mask`` (their stored chunks cover nothing any more)."""
    return buf.replace(start=jnp.where(mask[:, None], ens._NEVER, buf.start))


_forget_worlds_jit = jax.jit(_forget_worlds)


class UnsafeActionError(RuntimeError):
    """A step's action would be non-finite or outside the action limits (``RuntimeConfig.on_unsafe="raise"``)."""


@dataclasses.dataclass(frozen=True)
class SafetyEvent:
    """One world's unsafe step under ``on_unsafe="hold"``: the hold action was executed instead, its ensemble
    buffer emptied. ``kind``: ``"input"`` (an input beyond ``max_input_z`` or non-finite once normalized),
    ``"chunk"`` (the action expert returned a non-finite value), ``"action"`` (the blended action was non-finite or
    outside the limits)."""

    step: int
    world: int
    kind: str
    detail: str


def _chunk_step(spec: _Spec, params, cache, obs, noise, scale, offset, low, high, clip):
    chunk = _denoise(spec, params, cache, obs, noise, 0)[..., : spec.model.action_dim]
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


def mask_force(obs: Observation, mask: str) -> Observation:
    """``obs`` with the normalized force inputs that ``mask`` names (``RuntimeConfig.force_mask``) set to 0, the
    training mean reading: ``"history"`` the prefix's force history, ``"latest"`` the expert's latest-force window,
    ``"all"`` both, ``"none"`` nothing (``obs`` itself). The observation builder's own windows are untouched."""
    if mask not in FORCE_MASK_FIELDS:
        raise ValueError(f"mask_force: expected a mask of {list(FORCE_MASK_FIELDS)}, got {mask!r}")
    fields = FORCE_MASK_FIELDS[mask]
    return obs.replace(**{f: jnp.zeros_like(getattr(obs, f)) for f in fields}) if fields else obs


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
    if b < 1:
        raise InputError("obs['state']: expected at least 1 world (shape (b, state_dim) with b >= 1), got 0")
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
        hold_action: Callable[[dict, np.ndarray], np.ndarray] | None = None,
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
        # (raw_obs, last safe actions [b, a]) -> hold actions [b, a]; default: repeat the last safe action
        self._hold_action = hold_action
        self._limits = (low, high) if action_limits is not None else None
        self.records: list[CycleRecord] = []
        self.safety_events: list[SafetyEvent] = []
        self._b: int | None = None
        # the last built observations with their input checks (prefill / fast_step find theirs by identity)
        self._recent: collections.deque = collections.deque(maxlen=32)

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
        self._prefix_t = jnp.asarray(0, jnp.int32)
        self.safety_events = []
        self.input_flags = np.zeros(b, np.int64)  # per world: steps with an input beyond flag_input_z
        self._last_safe = self._zero_action(b)
        self._tainted = np.zeros(b, bool)  # worlds whose cycle prefix was unsafe: no AE call until the next cycle
        self._recent.clear()

    def _zero_action(self, b: int) -> np.ndarray:
        """Zero (the no-motion command of a delta-action robot) inside the limits: the hold action before any safe
        action was executed."""
        zero = np.zeros((b, self.model.action_dim), np.float32)
        return zero if self._limits is None else np.clip(zero, *self._limits).astype(np.float32)

    def prefill(self, obs: Observation, cycle: int) -> "PrefillResult":
        """Run the VLM for visual cycle ``cycle`` on ``obs`` (a built observation with images): KV cache, ν̃, the
        cycle's AE schedule and its noise ε. Reads only the params and the episode's key, so it may run on another
        thread while :meth:`fast_step` serves the previous cycle (``favla.policy.executor``)."""
        cfg = self.config
        obs = self._checked(obs, prefix=True)[0]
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
        # worlds whose inputs build() found unsafe (and zeroed): this prefix is not theirs to act on
        tainted = self._checked(obs, prefix=True)[1].copy()
        return PrefillResult(cycle, cache, noise, np.asarray(nu), np.asarray(n), np.asarray(mask), state,
                             time.perf_counter() - t0, tainted)

    def install(self, pre: "PrefillResult", *, prefix_step: int | None = None) -> CycleRecord:
        """Make ``pre`` the cycle that the following AE calls read, starting at the current step. ``prefix_step``:
        the step whose observation ``pre`` was built from (None: the current one); an AE call's prefix age is the
        steps since then."""
        c, b, a = self.config.cycle_length, self._b, self.model.action_dim
        self.cycle = pre.cycle
        self._prefix_t = jnp.asarray(self.t if prefix_step is None else int(prefix_step), jnp.int32)
        self.cache, self.noise, self._cycle_state = pre.cache, pre.noise, pre.state
        # a prefix built from a bad input serves none of the cycle's AE calls of that world
        self._tainted = np.zeros(b, bool) if pre.tainted is None else np.asarray(pre.tainted, bool)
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
        obs = mask_force(self.builder(raw_obs if images else {**raw_obs, "images": {}}), self.config.force_mask)
        obs, bad, why = self._check_inputs(obs, raw_obs, prefix=images)
        if self._validate is not None:
            validate_observation(obs, **self._validate)
        self._recent.append((obs, bad, why, raw_obs))
        return obs, time.perf_counter() - t0

    def fast_step(self, obs: Observation, call: np.ndarray, *, slot: int | None = None,
                  obs_wall_s: float = float("nan")) -> tuple[np.ndarray, np.ndarray]:
        """The action at the current step ``t`` from the installed cycle: one AE call for the worlds in ``call``
        (bool[b]; none: the ensemble alone), then the ensemble; ``t`` advances. ``slot``: the cycle offset the
        step is recorded at in the cycle's record (None: not recorded). Returns (action f32[b, a], covering chunk
        counts i32[b]); a step no chunk covers raises."""
        cfg = self.config
        obs, bad_in, why_in, raw_obs = self._checked(obs, prefix=False)
        call = np.asarray(call, bool) & ~bad_in & ~self._tainted
        t_arr = jnp.asarray(self.t, jnp.int32)
        t1 = time.perf_counter()
        chunk_ok = np.ones(self._b, bool)
        if call.any():
            ae_obs = obs.replace(state=self._cycle_state) if cfg.fix_state_within_cycle else obs
            self.buf, action, count, chunk_ok = self._ae_step(
                self.spec, self._denoise_params, self.cache, ae_obs, self.noise, self.buf, jnp.asarray(call), t_arr,
                self._prefix_t, self._scale, self._offset, self._low, self._high, self._clip,
            )
        else:
            action, count = self._act_step(
                self.spec, self.buf, t_arr, self._scale, self._offset, self._low, self._high, self._clip
            )
        action, count, chunk_ok = jax.device_get((action, count, chunk_ok))
        step_wall = time.perf_counter() - t1
        action, count = self._enforce(raw_obs, np.array(action, np.float32), np.asarray(count), bad_in, why_in,
                                      call & ~np.asarray(chunk_ok))
        if slot is not None:
            rec = self._cur
            rec.step_wall_s[slot] = step_wall
            rec.obs_wall_s[slot] = obs_wall_s
            rec.actions[slot] = action
            rec.covered[slot] = count
            rec.steps = slot + 1
        self.t += 1
        return action, count

    def predict_chunk(self, obs: Observation, rng: jax.Array) -> dict[str, Any]:
        """One prefill and one AE call on ``obs`` with noise from ``rng``: the whole chunk, unnormalized and
        clipped (``actions`` f32[b, H, a]), with ``nu`` f32[b], the schedule's ``n`` i32[b] and the wall times
        ``prefill_s`` / ``ae_s`` (openpi's request/response loop; no ensemble, no episode state)."""
        cfg = self.config
        obs, bad_in, why_in = self._check_inputs(mask_force(obs, cfg.force_mask), None, prefix=True)
        t0 = time.perf_counter()
        cache, nu, n, _, noise = self._prefill_step(
            self.spec, self._prefill_params, obs, rng, jnp.asarray(cfg.mode == "adaptive"),
            jnp.asarray(cfg.n_max, jnp.int32), jnp.asarray(cfg.static_n, jnp.int32),
        )
        nu, n = jax.device_get((nu, n))
        t1 = time.perf_counter()
        chunk = self._chunk_step(self.spec, self._denoise_params, cache, obs, noise, self._scale, self._offset,
                                 self._low, self._high, self._clip)
        chunk = self._enforce_chunk(np.array(jax.device_get(chunk), np.float32), bad_in, why_in)
        return {"actions": chunk, "nu": np.asarray(nu), "n": np.asarray(n), "prefill_s": t1 - t0,
                "ae_s": time.perf_counter() - t1}

    def step(self, raw_obs: dict) -> np.ndarray:
        """The action (f32[b, action_dim], unnormalized, clipped to the limits) to execute at the current step:
        always finite and inside the limits (see the module's safety contract)."""
        if self._b is None:
            raise RuntimeError("FastSlowPolicy.step called before reset")
        s = self.t % self.config.cycle_length
        obs, obs_wall = self.build(raw_obs, images=s == 0)
        if s == 0:
            self._new_cycle(obs)
        action, _ = self.fast_step(obs, self._cur.call_mask[:, s], slot=s, obs_wall_s=obs_wall)
        return action

    # ------------------------------------------------------------------ safety contract
    def _checked(self, obs: Observation, *, prefix: bool) -> tuple[Observation, np.ndarray, list[str], dict | None]:
        """``obs`` as :meth:`build` checked it (found by identity among the last builds), or checked now for an
        observation built elsewhere: (sanitized obs, unsafe worlds bool[b], reasons, raw obs or None)."""
        for o, bad, why, raw in reversed(list(self._recent)):  # a snapshot: the executor's threads append
            if o is obs:
                return obs, bad, why, raw
        obs, bad, why = self._check_inputs(obs, None, prefix=prefix)
        return obs, bad, why, None

    def _check_inputs(self, obs: Observation, raw_obs: dict | None, *, prefix: bool
                      ) -> tuple[Observation, np.ndarray, list[str]]:
        """Per world: whether a normalized input the model reads this step (state and the latest force; at a cycle
        start also the force history) is non-finite or beyond ``max_input_z`` std. Under ``on_unsafe="raise"`` such
        an input raises ``InputError``; otherwise those worlds' inputs are zeroed (they never reach the model: the
        step holds) and the reasons returned. Inputs beyond ``flag_input_z`` are counted in ``input_flags``."""
        cfg = self.config
        b = int(obs.state.shape[0])
        fields = [("state", obs.state), ("force_latest", obs.force_latest)]
        if prefix:
            fields.append(("force_history", obs.force_history))
        bad = np.zeros(b, bool)
        flagged = np.zeros(b, bool)
        why = [""] * b
        for name, x in fields:
            z = np.abs(np.asarray(x, np.float32).reshape(b, -1))
            with np.errstate(invalid="ignore"):
                over = ~(z <= cfg.max_input_z)  # NaN counts as over
                flagged |= np.any(z > cfg.flag_input_z, axis=1)
            for w in np.flatnonzero(over.any(axis=1) & ~bad):
                zmax = float(np.nanmax(np.where(np.isfinite(z[w]), z[w], np.inf)))
                raw = ""
                if raw_obs is not None:
                    r = np.asarray(raw_obs.get("force" if name.startswith("force") else "state"))[w]
                    raw = f" (raw |value| up to {float(np.max(np.abs(r))):.3g})"
                why[w] = (f"{name} of world {w} is {zmax:.3g} training std from the training mean{raw}, beyond "
                          f"RuntimeConfig.max_input_z={cfg.max_input_z:g}: far outside the training range (a sensor "
                          "fault?)")
            bad |= over.any(axis=1)
        if getattr(self, "input_flags", None) is not None and len(self.input_flags) == b:
            self.input_flags += flagged & ~bad
        if not bad.any():
            return obs, bad, why
        if cfg.on_unsafe == "raise":
            w = int(np.flatnonzero(bad)[0])
            raise InputError(f"step {self.t}: {why[w]}; RuntimeConfig.on_unsafe='hold' holds the last safe action "
                             "instead")

        def zero(x):
            keep = ~bad.reshape((b,) + (1,) * (np.ndim(x) - 1))
            return jnp.asarray(np.where(keep, np.nan_to_num(np.asarray(x), posinf=0.0, neginf=0.0), 0.0), x.dtype)

        obs = obs.replace(state=zero(obs.state), force_latest=zero(obs.force_latest),
                          force_history=zero(obs.force_history))
        return obs, bad, why

    def _enforce(self, raw_obs: dict, action: np.ndarray, count: np.ndarray, bad_in: np.ndarray, why_in: list[str],
                 bad_chunk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The contract on this step's actions: every returned action finite and inside the limits, or the step
        raises / holds (``on_unsafe``). Returns the actions to execute and the coverage counts."""
        cfg = self.config
        finite = np.all(np.isfinite(action), axis=1)
        inside = np.ones_like(finite)
        if self._limits is not None:
            low, high = self._limits
            tol = 1e-6 * np.maximum(high - low, 1.0)
            with np.errstate(invalid="ignore"):
                inside = np.all((action >= low - tol) & (action <= high + tol), axis=1)
        bad_out = ~finite | ~inside
        if cfg.on_unsafe == "raise":
            if bad_chunk.any() or bad_out.any():
                w = int(np.flatnonzero(bad_chunk | bad_out)[0])
                what = ("the action expert returned a non-finite chunk" if bad_chunk[w] else
                        "the action is not finite" if not finite[w] else "the action is outside the action limits")
                raise UnsafeActionError(
                    f"step {self.t}, world {w}: {what} (action {np.array2string(action[w], precision=4)}); "
                    "refusing it (RuntimeConfig.on_unsafe='hold' holds the last safe action instead)")
            if np.any(count == 0):
                raise RuntimeError(f"step {self.t}: no chunk covers this step for worlds {np.flatnonzero(count == 0)}")
            self._last_safe = action
            return action, count
        hold = bad_in | bad_chunk | bad_out | (count == 0)
        for w in np.flatnonzero(bad_in | bad_chunk | bad_out):
            kind, detail = (("input", why_in[w]) if bad_in[w] else
                            ("chunk", "the action expert returned a non-finite chunk") if bad_chunk[w] else
                            ("action", f"action {np.array2string(action[w], precision=4)} is "
                                       f"{'not finite' if not finite[w] else 'outside the action limits'}"))
            self.safety_events.append(SafetyEvent(step=self.t, world=int(w), kind=kind, detail=detail))
        forget = bad_in | bad_chunk | bad_out
        if forget.any():
            self.buf = _forget_worlds_jit(self.buf, jnp.asarray(forget))
            count = np.where(forget, 0, count)
        if hold.any():
            held = np.array(self._last_safe, np.float32)
            if self._hold_action is not None:
                held = np.asarray(self._hold_action(raw_obs if raw_obs is not None else {"state": np.asarray(
                    self._cycle_state)}, held.copy()), np.float32).reshape(action.shape)
            if self._limits is not None:
                held = np.clip(held, *self._limits)
            if not np.all(np.isfinite(held[hold])):
                raise UnsafeActionError(f"step {self.t}: the hold action of worlds {np.flatnonzero(hold).tolist()} "
                                        "is not finite; no safe action to execute")
            action = np.where(hold[:, None], held, action).astype(np.float32)
        self._last_safe = action
        return action, count

    def _enforce_chunk(self, chunk: np.ndarray, bad_in: np.ndarray, why_in: list[str]) -> np.ndarray:
        """:meth:`predict_chunk`'s contract: every action of the chunk f32[b, H, a] finite and inside the limits, or
        raise / (``hold``) the whole chunk of that world is its last safe action, with a ``SafetyEvent``."""
        b = chunk.shape[0]
        ok = np.all(np.isfinite(chunk), axis=(1, 2)) & ~bad_in
        if self._limits is not None:
            low, high = self._limits
            tol = 1e-6 * np.maximum(high - low, 1.0)
            with np.errstate(invalid="ignore"):
                ok &= np.all((chunk >= low - tol) & (chunk <= high + tol), axis=(1, 2))
        if ok.all():
            self._last_chunk_safe = chunk[:, 0]
            return chunk
        w = int(np.flatnonzero(~ok)[0])
        what = why_in[w] or "the predicted chunk is not finite or outside the action limits"
        if self.config.on_unsafe == "raise":
            raise UnsafeActionError(f"world {w}: {what}; refusing the chunk (RuntimeConfig.on_unsafe='hold' holds "
                                    "the last safe action instead)")
        last = getattr(self, "_last_chunk_safe", None)
        last = self._zero_action(b) if last is None or len(last) != b else last
        for v in np.flatnonzero(~ok):
            self.safety_events.append(SafetyEvent(step=-1, world=int(v), kind="input" if bad_in[v] else "chunk",
                                                  detail=why_in[v] or "non-finite or out-of-limits chunk"))
        chunk = np.where(ok[:, None, None], chunk, last[:, None, :]).astype(np.float32)
        self._last_chunk_safe = chunk[:, 0]
        return chunk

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
        buf, a, c, _ = self._ae_step(self.spec, self._denoise_params, self.cache, obs, self.noise, self.buf, call, t,
                                     self._prefix_t, self._scale, self._offset, self._low, self._high, self._clip)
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
