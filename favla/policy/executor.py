"""Asynchronous fast–slow execution on a wall clock: the VLM prefill of the next visual cycle runs on its own thread
while the action expert keeps serving the current cycle from its KV cache (double-buffered cycles).

:class:`RealtimeExecutor` drives a :class:`~favla.policy.runtime.FastSlowPolicy` (the same prefill, schedule, noise,
AE calls and ensemble as the synchronous ``step``), but on real time instead of the caller's steps:

- **Clock.** Control tick t is due at ``t0 + t / control_hz`` (t0: when :meth:`start` returns; tick 0 is computed
  inside ``start``). The fast thread sleeps until a tick is due, takes the newest inputs (:meth:`push`: the latest
  state, every F/T sample pushed since the previous tick, the latest images), builds the observation and returns
  the action of tick t through ``on_action``. An action delivered later than ``due + deadline_s`` (default: one
  tick) is a **late action**. When the fast thread falls a whole tick behind, the ticks whose time already passed
  are skipped, each a **deadline miss** (no action for that tick: the robot holds its last command), and the clock
  resumes on its grid.
- **Double buffer.** A cycle is installed at a tick (its start) and schedules its n AE calls at offsets
  ``floor(j·C/n)`` from there. ``lookahead_ticks`` L before the nominal end of a cycle (offset C − L) the fast
  thread hands the observation of that tick (images included) to the slow thread, which runs the prefill of the
  next cycle. The finished cache is installed at the first tick after it is ready, but never before offset C of the
  current cycle (so a cycle lasts C ticks when the prefill takes ≤ L ticks). A prefill that is not ready at offset
  C is a **late prefill**: the expert keeps serving the old cycle, repeating its schedule (offsets taken mod C)
  with its cache and noise, until the new cache arrives. The cycle boundary therefore moves with the prefill latency
  instead of stalling the control loop.
- **AE calls.** An AE call whose tick already started later than its deadline is skipped (counted): the ensemble
  of the chunks already stored gives the action on time instead.

Counters (:meth:`stats`): ticks, deadline misses, late actions, AE calls (done / scheduled / skipped), prefills
(and late ones), stale ticks (no new input pushed since the previous tick), achieved control / AE / visual rates,
and p50 / p99 of prefill, AE and tick latencies.

With one world per executor (a robot). The synchronous runtime's per-cycle records (``policy.records``) are not
kept here: a cycle may last longer than C ticks; each delivered action carries its own timing instead.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any, Callable

import numpy as np

from favla.policy.runtime import FastSlowPolicy, PrefillResult


def _pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    s = sorted(xs)
    return float(s[min(len(s) - 1, int(q * len(s)))])


class RealtimeExecutor:
    """Runs a :class:`FastSlowPolicy` on a wall clock with the prefill on a second thread (see the module doc).

    Args:
        policy: a policy built for one world (``parts.make(...)``); warmed up beforehand so no tick compiles.
        on_action: called from the fast thread with one dict per delivered action: ``t``, ``action`` f32[a],
            ``late``, ``ae_call``, and ``timing`` (``prefill_ms`` of the cycle in use, ``ae_ms``, ``queue_ms``: how
            late the tick's work started, ``tick_ms``: due time → action ready, ``nu``, ``n``, ``cycle``,
            ``cache_age_ticks``: ticks since the images of the cache in use). It must not block (a server queues).
        control_hz: the control rate.
        lookahead_ticks: L, the ticks before a cycle's end at which the next prefill starts (0 ≤ L < C).
        deadline_s: how long after its due time an action may be delivered (default: one tick).
        max_ticks: stop by itself after this many ticks (None: until :meth:`stop`).
        clock: a monotonic clock in seconds.
        on_error: called (from the failing thread) when a thread stops on an exception; both threads then stop.
    """

    def __init__(self, policy: FastSlowPolicy, on_action: Callable[[dict], None], *, control_hz: float = 30.0,
                 lookahead_ticks: int = 1, deadline_s: float | None = None, max_ticks: int | None = None,
                 clock: Callable[[], float] = time.perf_counter,
                 on_error: Callable[[BaseException], None] | None = None):
        c = policy.config.cycle_length
        if not control_hz > 0:
            raise ValueError(f"control_hz: expected a rate > 0, got {control_hz!r}")
        if not (isinstance(lookahead_ticks, int) and 0 <= lookahead_ticks < c):
            raise ValueError(f"lookahead_ticks: expected an integer in [0, cycle_length={c}), got {lookahead_ticks!r}")
        self.policy, self.on_action, self.clock, self.on_error = policy, on_action, clock, on_error
        self.dt = 1.0 / float(control_hz)
        self.deadline = self.dt if deadline_s is None else float(deadline_s)
        if not self.deadline > 0:
            raise ValueError(f"deadline_s: expected seconds > 0, got {deadline_s!r}")
        self.lookahead, self.max_ticks, self.cycle_length = lookahead_ticks, max_ticks, c
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._jobs: queue.Queue = queue.Queue(maxsize=1)
        self._ready: tuple[PrefillResult, dict] | None = None
        self._threads: list[threading.Thread] = []
        self.error: BaseException | None = None
        self.finished = threading.Event()

    # ------------------------------------------------------------------ inputs
    def _reset_inputs(self, raw_obs: dict) -> None:
        self._state = np.asarray(raw_obs["state"], np.float32).copy()
        self._b = self._state.shape[0]
        self._images = {k: np.asarray(v).copy() for k, v in raw_obs.get("images", {}).items()}
        self._samples: list[list[np.ndarray]] = [[] for _ in range(self._b)]
        self._fresh = False
        self._add_samples(raw_obs)

    def _add_samples(self, raw_obs: dict) -> None:
        force, count = np.asarray(raw_obs["force"], np.float32), np.asarray(raw_obs["force_count"])
        for w in range(self._b):
            if count[w] > 0:
                self._samples[w].append(force[w, : count[w]].copy())

    def push(self, raw_obs: dict) -> None:
        """New inputs from the robot (thread-safe, never blocks on compute): ``state`` f32[b, s], ``force``
        f32[b, K, 6] with ``force_count`` i32[b] (samples since the previous push), optionally ``images``. State
        and images replace the previous ones; F/T samples accumulate until the next tick reads them."""
        self.policy_check(raw_obs)
        with self._lock:
            self._state = np.asarray(raw_obs["state"], np.float32).copy()
            if raw_obs.get("images"):
                self._images.update({k: np.asarray(v).copy() for k, v in raw_obs["images"].items()})
                self._images_at = self.clock()
            self._add_samples(raw_obs)
            self._fresh = True

    def policy_check(self, raw_obs: dict) -> None:
        """Raise ``InputError`` naming the field for an input the policy cannot read (before it is queued)."""
        from favla.policy.runtime import check_raw_obs

        p = self.policy
        check_raw_obs(raw_obs, camera_names=p.camera_names, state_dim=p.state_dim, num_worlds=self._b,
                      images_required=False)

    def _take_inputs(self, with_images: bool) -> tuple[dict, bool]:
        with self._lock:
            k = max([sum(len(s) for s in w) for w in self._samples] + [0])
            force = np.zeros((self._b, k, 6), np.float32)
            count = np.zeros((self._b,), np.int32)
            for w, parts in enumerate(self._samples):
                if parts:
                    cat = np.concatenate(parts)
                    force[w, : len(cat)] = cat
                    count[w] = len(cat)
            self._samples = [[] for _ in range(self._b)]
            raw = {"state": self._state, "force": force, "force_count": count}
            if with_images:
                raw["images"] = dict(self._images)
            fresh, self._fresh = self._fresh, False
        return raw, fresh

    # ------------------------------------------------------------------ control
    def start(self, raw_obs: dict, *, episode_seed: int = 0) -> dict:
        """Reset the policy on ``raw_obs`` (images included), run cycle 0's prefill and tick 0 here, then start the
        clock (tick 1 is due one period later) and the two threads. Returns tick 0's action dict."""
        p = self.policy
        p.reset(raw_obs, episode_seed=episode_seed)
        self._reset_inputs(raw_obs)
        self._images_at = self.clock()
        raw, _ = self._take_inputs(True)
        t0 = self.clock()
        obs, _ = p.build(raw, images=True)
        pre = p.prefill(obs, 0)
        self._install(pre, {"due": 0, "launch_tick": 0, "queue_s": 0.0}, 0)
        t1 = self.clock()
        action, _ = p.fast_step(obs, self._mask[:, 0])
        done = self.clock()
        self._counts = dict(ticks=1, actions=1, deadline_misses=0, late_actions=0, ae_calls=1, ae_scheduled=1,
                            ae_skipped=0, prefills=1, prefill_late=0, stale_ticks=0, prefill_launches=1)
        self._lat = {"prefill_ms": [pre.wall_s * 1e3], "ae_ms": [(done - t1) * 1e3], "tick_ms": [], "queue_ms": [],
                     "prefill_queue_ms": [0.0]}
        first = self._message(0, action, late=False, ae_ms=(done - t1) * 1e3, queue_ms=0.0,
                              tick_ms=(done - t0) * 1e3, ae_call=True)
        self._launched_for = -1  # the newest cycle whose successor's prefill was launched
        self._t0 = self.clock()
        self._threads = [threading.Thread(target=self._guard(self._fast_loop), name="favla-fast", daemon=True),
                         threading.Thread(target=self._guard(self._slow_loop), name="favla-slow", daemon=True)]
        for th in self._threads:
            th.start()
        return first

    def stop(self, timeout: float = 10.0) -> dict:
        """Stop both threads (waits for the work in flight) and return :meth:`stats`."""
        self._stop.set()
        for th in self._threads:
            th.join(timeout)
        return self.stats()

    def _guard(self, fn: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                fn()
            except BaseException as e:  # noqa: BLE001  (reported to the owner, which ends the session)
                self.error = e
                self._stop.set()
                if self.on_error is not None:
                    self.on_error(e)
            finally:
                if fn == self._fast_loop:
                    self.finished.set()
        return run

    def _install(self, pre: PrefillResult, info: dict, t: int) -> None:
        self.policy.t = t
        self.policy.install(pre, prefix_step=info["launch_tick"])  # the prefix's observation: its launch tick
        self._mask = pre.call_mask
        self._cycle_start, self._cycle_info, self._pre = t, info, pre

    def _slow_loop(self) -> None:
        while not self._stop.is_set():
            try:
                obs, cycle, info = self._jobs.get(timeout=0.05)
            except queue.Empty:
                continue
            info["queue_s"] = self.clock() - info["submitted"]
            pre = self.policy.prefill(obs, cycle)
            with self._lock:
                self._ready = (pre, info)

    def _fast_loop(self) -> None:
        p, c, dt = self.policy, self.cycle_length, self.dt
        t = 1
        while not self._stop.is_set() and (self.max_ticks is None or t < self.max_ticks):
            due = self._t0 + t * dt
            wait = due - self.clock()
            if wait > 0 and self._stop.wait(wait):
                break
            now = self.clock()
            behind = int((now - self._t0) / dt)
            if behind > t:  # whole ticks already passed: no action for them
                if self.max_ticks is not None:
                    behind = min(behind, self.max_ticks)
                self._counts["deadline_misses"] += behind - t
                t = behind
                due = self._t0 + t * dt
                if self.max_ticks is not None and t >= self.max_ticks:
                    break
            with self._lock:
                ready, self._ready = self._ready, None
            s = t - self._cycle_start
            if ready is not None and s < c:  # a cycle lasts at least C ticks
                with self._lock:
                    self._ready = ready
                ready = None
            if ready is not None:
                pre, info = ready
                if t > info["due"]:
                    self._counts["prefill_late"] += 1
                self._counts["prefills"] += 1
                self._lat["prefill_ms"].append(pre.wall_s * 1e3)
                self._lat["prefill_queue_ms"].append(info["queue_s"] * 1e3)
                self._install(pre, info, t)
                s = 0
            cycle = self._pre.cycle
            launch = s >= c - self.lookahead and self._launched_for < cycle and self._jobs.empty()
            raw, fresh = self._take_inputs(launch)
            if not fresh:
                self._counts["stale_ticks"] += 1
            start = self.clock()
            obs, _ = p.build(raw, images=launch)
            if launch:
                self._launched_for = cycle
                self._counts["prefill_launches"] += 1
                self._jobs.put((obs, cycle + 1, {"due": self._cycle_start + c, "launch_tick": t,
                                                  "submitted": self.clock()}))
            call = self._mask[:, s % c].copy()
            if call.any():
                self._counts["ae_scheduled"] += 1
                if self.clock() > due + self.deadline:
                    self._counts["ae_skipped"] += 1
                    call[:] = False
            p.t = t
            t1 = self.clock()
            action, _ = p.fast_step(obs, call)
            done = self.clock()
            late = done > due + self.deadline
            ae_ms = (done - t1) * 1e3 if call.any() else 0.0
            self._counts["ticks"] += 1
            self._counts["actions"] += 1
            self._counts["late_actions"] += int(late)
            if call.any():
                self._counts["ae_calls"] += 1
                self._lat["ae_ms"].append(ae_ms)
            self._lat["tick_ms"].append((done - due) * 1e3)
            self._lat["queue_ms"].append((start - due) * 1e3)
            if not np.all(np.isfinite(action)):
                raise FloatingPointError(f"tick {t}: the policy produced a non-finite action")
            self.on_action(self._message(t, action, late=late, ae_ms=ae_ms, queue_ms=(start - due) * 1e3,
                                         tick_ms=(done - due) * 1e3, ae_call=bool(call.any())))
            t += 1
        self._wall = self.clock() - self._t0

    def _message(self, t: int, action: np.ndarray, *, late: bool, ae_ms: float, queue_ms: float, tick_ms: float,
                 ae_call: bool) -> dict:
        pre = self._pre
        return {"t": int(t), "action": action[0] if self._b == 1 else action, "late": bool(late),
                "ae_call": ae_call,
                "timing": {"prefill_ms": pre.wall_s * 1e3, "ae_ms": ae_ms, "queue_ms": queue_ms, "tick_ms": tick_ms,
                           "nu": float(pre.nu[0]), "n": int(pre.n[0]), "cycle": int(pre.cycle),
                           "cache_age_ticks": int(t - self._cycle_info["launch_tick"])}}

    def stats(self) -> dict[str, Any]:
        """Counters and latency percentiles so far (see the module doc); rates are per wall second since t0."""
        wall = getattr(self, "_wall", None) or max(self.clock() - self._t0, 1e-9)
        out: dict[str, Any] = dict(self._counts)
        out.update(wall_s=wall, control_hz=1.0 / self.dt, lookahead_ticks=self.lookahead,
                   cycle_length=self.cycle_length, deadline_ms=self.deadline * 1e3,
                   achieved_control_hz=self._counts["actions"] / (wall + self.dt),
                   achieved_ae_hz=self._counts["ae_calls"] / (wall + self.dt),
                   achieved_visual_hz=self._counts["prefills"] / (wall + self.dt),
                   error=None if self.error is None else f"{type(self.error).__name__}: {self.error}")
        for k, xs in self._lat.items():
            out[f"{k}_p50"], out[f"{k}_p99"] = _pct(xs, 0.5), _pct(xs, 0.99)
        return out
