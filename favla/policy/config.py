"""Configuration of the fast–slow policy runtime (see ``favla.policy`` for the timing model)."""

from __future__ import annotations

import dataclasses
import numbers
from typing import Literal

from favla.xla_options import DEFAULT_PRESET

ENSEMBLE_MODES = ("act", "newest", "cycles", "none")  # favla.policy.ensemble.MODES (checked equal in the tests)
# The default blend: the newest chunk alone. Under ACT's near-equal weights a re-plan never makes the executed action
# fresher (mean age ~3.5 steps at n = 1, 2 and 4) and more calls only blend more chunks
# (experiments/results/cause_ablation/ensemble_staleness.md); on gear, "none" beat "act" at every frequency on the
# tune split and on the report split (experiments/results/cause_ablation/README.md).
DEFAULT_ENSEMBLE = "none"
ON_UNSAFE = ("raise", "hold")
# The Observation fields the runtime zeroes before the model reads them, per RuntimeConfig.force_mask.
FORCE_MASK_FIELDS = {"none": (), "history": ("force_history",), "latest": ("force_latest",),
                     "all": ("force_history", "force_latest")}
FORCE_MASKS = tuple(FORCE_MASK_FIELDS)


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    """How the fast–slow runtime schedules the VLM (prefill) and the action expert (denoise).

    Attributes:
        mode: ``"adaptive"`` — n_t = max(1, ceil(ν̃_t · n_max)) action-expert (AE) calls per visual cycle from the
            VLM's predicted force variance ν̃_t (needs a model with a variance head); ``"static"`` — always
            ``static_n`` calls per cycle (the frequency ablation and the baselines).
        n_max: N_max, the maximum frequency ratio (AE calls per visual cycle) in adaptive mode. Must be
            ≤ ``cycle_length``: at most one AE call per control step.
        static_n: n in static mode (1 = plain chunked execution: one prefill + one denoise per cycle).
        cycle_length: control steps per visual cycle (one prefill each). 8 steps at 30 Hz = 3.75 visual Hz.
            ``None`` (default) = :func:`default_cycle_length` of the model's horizon, min(8, H/2), the value every
            CLI uses; :meth:`resolved` fills it in when the policy is built.
        execution_horizon: how many leading actions of each predicted chunk may be executed / ensembled
            (``cycle_length ≤ execution_horizon ≤ action_horizon``). ``None`` = the model's full horizon H.
        ensemble: how the chunks that cover a step are blended (``favla.policy.ensemble``; default
            :data:`DEFAULT_ENSEMBLE`): ``"act"`` every
            chunk of every AE call and cycle with ACT's oldest-first weights; ``"newest"`` every chunk, newest-first
            weights; ``"cycles"`` one chunk per visual cycle (the cycle's newest call replaces its earlier ones),
            oldest-first across cycles; ``"none"`` the newest chunk alone.
        ensemble_m: m in the weights w_i = exp(-m·i) (i = 0 for the oldest chunk, or the newest under
            ``"newest"``).
        fix_state_within_cycle: False (default, the issue's spec): every AE call reads the latest state and force
            window. True: every AE call of a cycle reads the state captured at the cycle start (the paper figure's
            "we fix the sampled noise and robot state"); the force window is always the latest.
        clip_actions: clip executed actions to the environment's action limits (when the caller supplies them).
        on_unsafe: what a step does when its action would be unsafe (non-finite, or outside the action limits) or
            its inputs are (normalized state / force beyond ``max_input_z``): ``"raise"`` (default) raises naming
            the world, the field and the value; ``"hold"`` executes the hold action for that world instead (the
            last safe one, or what the policy's ``hold_action`` makes of it), records a ``SafetyEvent`` and empties
            its temporal-ensemble buffer, so nothing computed from the bad step is blended into later ones.
        max_input_z: normalized inputs (z-scores against the checkpoint's norm stats) beyond this many training
            standard deviations are a sensor fault, not an observation: unsafe (``on_unsafe``). 1e4 std is far
            outside anything a robot reads (1e4 x a 2 N force std = 20 kN) yet well below where float32
            activations overflow (a 1e38 N sample made every action NaN).
        flag_input_z: inputs beyond this many training std (but within ``max_input_z``) are only counted, per
            world, in ``FastSlowPolicy.input_flags``: far outside the training range, acted on as usual.
        seed: base seed of the per-cycle noise ε (fold_in(seed, episode), then fold_in(cycle)).
        compiler_options: the ``favla.xla_options`` preset the runtime's jitted prefill / AE / ensemble steps are
            compiled with (``DEFAULT_PRESET``: prefill's GEMMs in cuBLAS; ``"default"``: XLA's defaults;
            ``"cuda_graphs"``: every kernel in XLA command buffers).
        force_mask: an intervention for analysis, not a deployment setting: the normalized force inputs set to 0
            (the training mean reading) before the model reads them. ``"none"`` (default) masks nothing;
            ``"history"`` the force history of the VLM prefix (its TCN force tokens and so the variance
            prediction ν̃); ``"latest"`` the latest-force window of the action expert's adapter; ``"all"`` both.
            A policy trained with ``TrainConfig.force_dropout`` has seen ``"all"`` in training.
    """

    mode: Literal["adaptive", "static"] = "adaptive"
    n_max: int = 4
    static_n: int = 1
    cycle_length: int | None = None
    execution_horizon: int | None = None
    ensemble: Literal["act", "newest", "cycles", "none"] = DEFAULT_ENSEMBLE
    ensemble_m: float = 0.01
    fix_state_within_cycle: bool = False
    clip_actions: bool = True
    on_unsafe: Literal["raise", "hold"] = "raise"
    max_input_z: float = 1e4
    flag_input_z: float = 50.0
    seed: int = 0
    compiler_options: str = DEFAULT_PRESET
    force_mask: Literal["none", "history", "latest", "all"] = "none"

    def __post_init__(self) -> None:
        from favla.xla_options import check_preset

        check_preset(self.compiler_options, "RuntimeConfig.compiler_options")
        if self.ensemble not in ENSEMBLE_MODES:
            raise ValueError(f"RuntimeConfig.ensemble: expected one of {list(ENSEMBLE_MODES)}, got {self.ensemble!r}")
        if self.mode not in ("adaptive", "static"):
            raise ValueError(f"RuntimeConfig.mode: expected 'adaptive' or 'static', got {self.mode!r}")
        for name in ("n_max", "static_n", "cycle_length", "execution_horizon"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
                raise ValueError(f"RuntimeConfig.{name}: expected an integer >= 1, got {v!r}")
        if self.force_mask not in FORCE_MASKS:
            raise ValueError(f"RuntimeConfig.force_mask: expected one of {list(FORCE_MASKS)}, got {self.force_mask!r}")
        if self.on_unsafe not in ON_UNSAFE:
            raise ValueError(f"RuntimeConfig.on_unsafe: expected one of {list(ON_UNSAFE)}, got {self.on_unsafe!r}")
        for name in ("max_input_z", "flag_input_z"):
            v = getattr(self, name)
            if not (isinstance(v, numbers.Real) and not isinstance(v, bool) and 0 < v < float("inf")):
                raise ValueError(f"RuntimeConfig.{name}: expected a finite number > 0 (training std), got {v!r}")
        if not isinstance(self.ensemble_m, numbers.Real) or isinstance(self.ensemble_m, bool) or not (
                0 <= self.ensemble_m < float("inf")):
            raise ValueError(f"RuntimeConfig.ensemble_m: expected a finite number >= 0, got {self.ensemble_m!r}")
        if self.cycle_length is None:
            return  # the cycle-bound checks run in resolved(), once the model's horizon is known
        # n_max bounds only the adaptive schedule, static_n only the static one
        if self.mode == "adaptive" and self.n_max > self.cycle_length:
            raise ValueError(
                f"RuntimeConfig.n_max: expected 1 <= n_max <= cycle_length={self.cycle_length} "
                f"(at most one AE call per control step), got {self.n_max}"
            )
        if self.mode == "static" and self.static_n > self.cycle_length:
            raise ValueError(
                f"RuntimeConfig.static_n: expected 1 <= static_n <= cycle_length={self.cycle_length}, "
                f"got {self.static_n}"
            )
        if self.execution_horizon is not None and self.execution_horizon < self.cycle_length:
            raise ValueError(
                f"RuntimeConfig.execution_horizon: expected >= cycle_length={self.cycle_length} (a chunk must "
                f"last until the next cycle's first AE call), got {self.execution_horizon}"
            )

    @property
    def temporal_ensemble(self) -> bool:
        """Whether several chunks are blended (every mode but ``"none"``)."""
        return self.ensemble != "none"

    @property
    def max_calls(self) -> int:
        """Upper bound on AE calls per cycle in this mode (sizes the static schedule arrays)."""
        return self.n_max if self.mode == "adaptive" else self.static_n

    def resolved(self, action_horizon: int) -> "RuntimeConfig":
        """This config with ``cycle_length`` set (the model's :func:`default_cycle_length` when None), every bound
        checked against it."""
        if self.cycle_length is not None:
            return self
        return dataclasses.replace(self, cycle_length=default_cycle_length(action_horizon))

    def horizon(self, action_horizon: int) -> int:
        """The execution horizon E for a model with chunk length ``action_horizon``; validated against it."""
        if self.cycle_length is None:
            return self.resolved(action_horizon).horizon(action_horizon)
        e = action_horizon if self.execution_horizon is None else self.execution_horizon
        if e > action_horizon:
            raise ValueError(
                f"RuntimeConfig.execution_horizon: expected <= action_horizon={action_horizon}, got {e}"
            )
        if e < self.cycle_length:
            raise ValueError(
                f"RuntimeConfig.cycle_length={self.cycle_length} exceeds the chunk length {e}: the last steps of "
                f"a cycle would have no action"
            )
        return e

    def label(self) -> str:
        """Short human label, e.g. ``adaptive(N_max=4)`` or ``static(n=2)`` (+ ``, ens=cycles`` off the default)."""
        base = f"adaptive(N_max={self.n_max})" if self.mode == "adaptive" else f"static(n={self.static_n})"
        return base if self.ensemble == DEFAULT_ENSEMBLE else f"{base}, ens={self.ensemble}"


def default_cycle_length(action_horizon: int) -> int:
    """The visual cycle a model is run with unless one is given: min(8, H/2) control steps, so every step is
    covered by the chunks of at least two cycles (temporal ensembling has something to blend)."""
    return min(8, max(1, int(action_horizon) // 2))


def calls_per_cycle_error(flag: str, n: int, cycle: int, *, model: str, action_horizon: int,
                          cycle_given: bool = False) -> str | None:
    """Why ``n`` AE calls per visual cycle (``--n-max`` / ``--static-n`` value ``n``) cannot run, as one line, or
    None: at most one call per control step, so ``n`` must lie in [1, cycle]. Names where the cycle comes from."""
    if 1 <= n <= cycle:
        return None
    why = ("set by --cycle-length" if cycle_given else
           f"because H = {action_horizon} (the cycle is min(8, H/2) control steps; --cycle-length sets another)")
    return (f"{flag} value {n} must be in [1, cycle length {cycle}]: at most one action-expert call per control "
            f"step; {model}'s cycle is {cycle} steps {why}")
