"""Per-cycle records of the fast–slow runtime (for traces, AE-call statistics and compute accounting)."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class CycleRecord:
    """What happened in one visual cycle, for all worlds of the batch.

    Attributes:
        cycle: cycle index within the episode (0-based).
        start_step: control step of the cycle's first step (= cycle · cycle_length).
        nu: f32[b] predicted force variance ν̃ (NaN when the model has no variance head).
        n: i32[b] scheduled AE calls this cycle.
        call_mask: bool[b, C] world b ran the AE at cycle offset s (AE call control step = start_step + s).
        prefill_wall_s: wall time of the prefill (+ schedule + noise draw), seconds, whole batch.
        step_wall_s: f32[C] wall time of each control step's policy work after the prefill (denoise when any
            world called the AE, then ensemble), seconds, whole batch. Entries past the episode end are NaN.
        obs_wall_s: f32[C] wall time of building the model observation from the raw env obs each step.
        actions: f32[C, b, a] executed (unnormalized, clipped) actions; NaN rows past the episode end.
        covered: i32[C, b] number of chunk predictions that covered each executed step.
        steps: number of control steps actually run in this cycle (≤ C; the last cycle may be cut short).
    """

    cycle: int
    start_step: int
    nu: np.ndarray
    n: np.ndarray
    call_mask: np.ndarray
    prefill_wall_s: float
    step_wall_s: np.ndarray
    obs_wall_s: np.ndarray
    actions: np.ndarray
    covered: np.ndarray
    steps: int = 0

    @property
    def ae_call_steps(self) -> list[np.ndarray]:
        """Per world, the control-step indices of its AE calls this cycle (only steps actually run)."""
        mask = self.call_mask[:, : self.steps]
        return [self.start_step + np.flatnonzero(m) for m in mask]

    @property
    def policy_wall_s(self) -> float:
        """Total policy compute in this cycle (prefill + per-step AE/ensemble + observation building)."""
        return float(self.prefill_wall_s + np.nansum(self.step_wall_s) + np.nansum(self.obs_wall_s))

    def to_dict(self) -> dict:
        """JSON-friendly view (lists)."""
        return {
            "cycle": self.cycle,
            "start_step": self.start_step,
            "steps": self.steps,
            "nu": np.asarray(self.nu, float).tolist(),
            "n": np.asarray(self.n, int).tolist(),
            "ae_call_steps": [c.tolist() for c in self.ae_call_steps],
            "prefill_wall_s": self.prefill_wall_s,
            "step_wall_s": np.asarray(self.step_wall_s[: self.steps], float).tolist(),
        }


def stack_cycles(records: list[CycleRecord]) -> dict[str, np.ndarray]:
    """Per-step arrays over an episode from its cycle records.

    Returns ``step`` i32[T], ``nu`` f32[T, b] (the ν̃ of the cycle each step belongs to), ``n`` i32[T, b],
    ``ae_call`` bool[T, b], ``actions`` f32[T, b, a], and per-cycle ``cycle_nu`` f32[K, b], ``cycle_n`` i32[K, b],
    ``cycle_start`` i32[K].
    """
    if not records:
        raise ValueError("stack_cycles: no cycle records (did the episode run?)")
    steps, nu, n, call, actions = [], [], [], [], []
    for r in records:
        k = r.steps
        steps.append(r.start_step + np.arange(k))
        nu.append(np.repeat(r.nu[None], k, axis=0))
        n.append(np.repeat(r.n[None], k, axis=0))
        call.append(r.call_mask[:, :k].T)
        actions.append(r.actions[:k])
    return {
        "step": np.concatenate(steps).astype(np.int32),
        "nu": np.concatenate(nu).astype(np.float32),
        "n": np.concatenate(n).astype(np.int32),
        "ae_call": np.concatenate(call).astype(bool),
        "actions": np.concatenate(actions).astype(np.float32),
        "cycle_nu": np.stack([r.nu for r in records]).astype(np.float32),
        "cycle_n": np.stack([r.n for r in records]).astype(np.int32),
        "cycle_start": np.array([r.start_step for r in records], np.int32),
    }
