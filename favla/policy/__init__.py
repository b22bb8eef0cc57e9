"""FAVLA's force-adaptive fast–slow policy runtime.

Timing model
============
- Control runs at 30 Hz (the dataset frame rate): control step t applies action a_t for 1/30 s (20 physics
  substeps). a_t is computed from observation o_t, the env observation returned after step t-1 (o_0 from reset).
  The sim waits for the policy (synchronous execution), so compute time never delays an action in sim time; the
  per-cycle records still measure the wall time of every prefill and AE call.
- A visual cycle is C = ``RuntimeConfig.cycle_length`` control steps (default min(8, H/2): 8 → 3.75 Hz VLM rate for
  H=32). Cycle c covers steps cC .. cC+C-1. At its first step the VLM runs ONE ``prefill`` on o_{cC} (latest images,
  instruction, force history) → KV cache and ν̃_c; the schedule n_c = max(1, ⌈ν̃_c · N_max⌉) (adaptive) or n (static)
  is fixed for the cycle, and one noise sample ε_c ~ N(0, I) of shape [H, a] is drawn per world (fresh every cycle).
- The action expert (``denoise``) runs n_c times, at cycle offsets floor(j·C/n_c), j = 0..n_c-1 (evenly spaced;
  offset 0 always), e.g. C=8: n=1 → {0}; n=2 → {0,4}; n=3 → {0,2,5}; n=4 → {0,2,4,6}; n=8 → every step. Each call
  at step k reads the KV cache of the cycle, the LATEST state and force window (o_k; ``fix_state_within_cycle``
  keeps the cycle-start state instead), and ε_c — the same noise for all calls of the cycle. Only the prefill
  reads images, so the other steps accept an observation without them (``FastSlowPolicy.needs_images``; the
  evaluation renders one frame per cycle).
- A chunk predicted at step k holds H actions (H = 32 by default) for steps k .. k+H-1: index 0 is the action for the
  step it was predicted at. The steps of the cycle already executed before k are not re-planned (their actions
  are history); the chunk, like the training targets (actions[k:k+H] paired with o_k), starts at the present.
  Only the first E = ``execution_horizon`` (default H) actions of a chunk are used.
- Temporal ensemble (``RuntimeConfig.ensemble``, ``ensemble.MODES``): step t blends the chunks k with t-E < k ≤ t.
  ``"none"`` (the default, ``config.DEFAULT_ENSEMBLE``): the newest chunk alone; ``"act"``: all of them, ordered
  oldest first, w_i = exp(-m·i) (m = 0.01), across AE calls of the cycle and across cycles; ``"newest"``: the same
  chunks with the newest weighted most; ``"cycles"``: one chunk per visual cycle (its newest call), blended across
  cycles. With C ≤ E every step is covered (the cycle's first call is at offset 0 and lasts ≥ C steps).
- Actions are ensembled in the model's normalized space, then unnormalized with the checkpoint's norm stats
  (affine) and clipped to the env's action limits.
- Safety contract (``runtime``): every returned action is finite and inside the limits; a non-finite chunk never
  enters the ensemble; an input beyond ``RuntimeConfig.max_input_z`` training std never reaches the model. Either
  the step raises, or (``on_unsafe="hold"``, the evaluator's default) the world holds, its ensemble is emptied and
  a ``SafetyEvent`` is recorded.

Modules: ``config`` (RuntimeConfig), ``schedule`` (n_t and call masks), ``ensemble`` (jitted batched buffer),
``runtime`` (FastSlowPolicy), ``record`` (CycleRecord), ``stats`` (Wilson interval, summaries), ``report``
(JSON / markdown / plots), ``loading`` (checkpoint → policy), ``executor`` (RealtimeExecutor: the same policy on a
wall clock, the next cycle's prefill on a second thread; what ``favla.serve``'s real-time mode runs).
"""

from favla.policy.config import RuntimeConfig
from favla.policy.record import CycleRecord

__all__ = ["RuntimeConfig", "CycleRecord"]
