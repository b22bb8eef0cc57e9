"""Evaluation outputs and CLI refusals (issue 41): exact Wilson bounds at 0% / 100% (the end-of-run crash), no
stale plots beside a new JSON, numeric flags refused in one line before anything runs, and fuzzed numeric flags
that give a clear error or run, never a bare traceback."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from favla import evaluate
from favla.policy import report
from favla.policy.stats import summarize_setting, wilson_interval


def test_wilson_bounds_are_exact_at_zero_and_full_success_for_every_trial_count():
    """The lower bound at 0 successes was 1.7e-18 at 180 of the counts up to 1000 (100 included), which made the
    success plot's error bar negative and crashed the end of the evaluation."""
    for n in range(1, 1001):
        lo, hi = wilson_interval(0, n)
        assert lo == 0.0 and 0 < hi < 1
        lo, hi = wilson_interval(n, n)
        assert hi == 1.0 and 0 < lo < 1
        k = n // 3
        lo, hi = wilson_interval(k, n)
        assert lo <= k / n <= hi
    assert wilson_interval(0, 100)[0] == 0.0  # the failing default


def _summary(successes: int, trials: int) -> dict:
    ok = np.arange(trials) < successes
    return summarize_setting(success=ok, peak_force=np.ones(trials), safety_stop=np.zeros(trials, bool),
                             failure_reason=np.where(ok, 0, 1), failure_names=["none", "timeout"],
                             ae_calls_per_cycle=np.ones(trials), policy_s_per_episode=np.ones(trials))


def test_success_plot_at_zero_and_full_success(tmp_path):
    results = {"static n=1": _summary(0, 100), "adaptive N_max=4": _summary(100, 100), "x": _summary(37, 100)}
    assert report.plot_success(results, tmp_path / "s.png").stat().st_size > 0


def test_evaluation_replaces_a_previous_ones_files_and_leaves_none_stale(tiny_favla_checkpoint, tmp_path,
                                                                      monkeypatch, capsys):
    out = tmp_path / "gear.json"
    stale = evaluate.output_paths(out)
    for f in stale:
        f.write_text("an older evaluation")
    argv = ["--checkpoint", str(tiny_favla_checkpoint["checkpoint"]), "--trials", "1", "--num-worlds", "1",
            "--static-n", "1", "--n-max", "--max-steps", "4", "--json", str(out)]

    def broken_plot(*a, **k):
        raise RuntimeError("plotting failed")

    monkeypatch.setattr(report, "plot_peak_force", broken_plot)
    with pytest.raises(RuntimeError, match="plotting failed"):
        evaluate.main(argv)
    assert "warning: replacing" in capsys.readouterr().err  # said up front: the run will overwrite --json
    data = json.loads(out.read_text())
    assert data["settings"]["static n=1"]["policy_unsafe_steps"] == 0
    assert (tmp_path / "gear_success.png").read_bytes()[:4] == b"\x89PNG"  # written before the failure
    for f in stale[3:]:  # the failed plot and the trace files of the older run are gone, not left looking current
        assert not f.exists(), f


def test_evaluate_and_view_refuse_bad_numbers_before_any_work(tmp_path, capsys):
    cases = [(["--ensemble-m", "nan"], "argument --ensemble-m: expected a finite number >= 0, got 'nan'"),
             (["--ensemble-m", "inf"], "argument --ensemble-m: expected a finite number >= 0, got 'inf'"),
             (["--ensemble-m", "-1"], "argument --ensemble-m: expected a finite number >= 0, got '-1'"),
             (["--image-size", "0"], "argument --image-size: expected an integer >= 8 (pixels), got 0"),
             (["--image-size", "-5"], "argument --image-size: expected an integer >= 8 (pixels), got -5"),
             (["--on-unsafe", "ignore"], "argument --on-unsafe: invalid choice: 'ignore'")]
    for argv, message in cases:
        with pytest.raises(SystemExit) as e:
            evaluate.main(["--checkpoint", "unused"] + argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and message in err, err
    from favla import view

    with pytest.raises(SystemExit) as e:  # before loading a checkpoint and running the episode
        view.main(["--checkpoint", "unused", "--out", str(tmp_path / "missing" / "ep.png")])
    assert e.value.code == 2 and "folder" in capsys.readouterr().err
    with pytest.raises(ValueError, match="num_worlds must be an integer >= 1, got 0"):
        evaluate.evaluate_setting(None, None, evaluate.make_settings()[0], trials=2, num_worlds=0, seed=0)


def test_a_checkpoint_evaluated_on_another_task_is_said(tiny_favla_checkpoint, monkeypatch, capsys):
    monkeypatch.setattr(evaluate, "run_evaluation", lambda **kw: {"markdown": ""})
    evaluate.main(["--checkpoint", str(tiny_favla_checkpoint["checkpoint"]), "--task", "usb"])
    assert "warning: the checkpoint was trained on 'gear'; running it on 'usb' (--task)" in capsys.readouterr().err


_NUMBER = st.one_of(st.integers(-10, 10**7).map(str), st.floats(allow_nan=True, allow_infinity=True).map(str),
                    st.sampled_from(["", "x", "1e3", "0x10", "-0", "nan", "inf"]))


@settings(max_examples=60, deadline=None)
@given(flag=st.sampled_from(["--trials", "--num-worlds", "--static-n", "--n-max", "--cycle-length", "--max-steps",
                             "--sim-threads", "--image-size", "--ensemble-m", "--execution-horizon", "--seed"]),
       value=_NUMBER)
def test_fuzz_evaluate_numeric_flags_parse_or_refuse_in_one_line(flag, value):
    """Every numeric flag of favla.evaluate: parsed into a value its consumers accept, or an argparse error (exit
    2, one message line); never a traceback."""
    import contextlib
    import io

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = evaluate.build_parser().parse_args(["--checkpoint", "x", f"{flag}={value}"])
    except SystemExit as e:
        assert e.code == 2 and err.getvalue().strip().splitlines()[-1].startswith("python -m favla.evaluate: error")
        return
    v = getattr(args, flag[2:].replace("-", "_"))
    v = v[0] if isinstance(v, list) else v
    if flag == "--seed":
        assert isinstance(v, int)
    elif flag == "--ensemble-m":
        assert 0 <= v < float("inf")
    else:
        assert isinstance(v, int) and v >= (8 if flag == "--image-size" else 1)


@settings(max_examples=30, deadline=None)
@given(flag=st.sampled_from(["--episodes", "--image-size", "--workers", "--seed"]), value=_NUMBER)
def test_fuzz_collect_numeric_flags_parse_or_refuse_in_one_line(flag, value, tmp_path_factory):
    """sim_tasks.collect's numeric flags: a bad value exits 2 before anything is written."""
    import contextlib
    import io

    from sim_tasks import collect

    out = tmp_path_factory.mktemp("c") / "ds"
    calls = []
    err = io.StringIO()
    orig = collect.collect
    collect.collect = lambda *a, **k: calls.append((a, k)) or {}
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = collect.main(["--task", "gear", "--episodes", "1", "--out", str(out), f"{flag}={value}"])
    except SystemExit as e:
        assert e.code == 2 and "error:" in err.getvalue().strip().splitlines()[-1]
        assert not out.exists()
        return
    finally:
        collect.collect = orig
    assert rc == 0 and len(calls) == 1
    (task, episodes, _), kw = calls[0]
    assert episodes >= 1 and kw["image_size"] >= 8 and kw["workers"] >= 1 and isinstance(kw["seed"], int)


def test_the_real_policy_refuses_or_holds_an_extreme_force_sample(tiny_favla_checkpoint):
    """The issue's case on the trained tiny model: one fx = 1e38 sample made every action NaN, and the ensemble
    carried NaN into the next steps with clean inputs. Now it raises, or holds (zero motion, the gripper where it
    is) and the following steps are finite and inside the limits."""
    import sim_tasks
    from favla.policy.config import RuntimeConfig
    from favla.types import InputError

    make_policy, parts = evaluate.policy_factory(tiny_favla_checkpoint["checkpoint"])
    env = sim_tasks.make_env(parts.task, num_worlds=1, backend="cpu", image_size=parts.image_size)
    try:
        for mode in ("raise", "hold"):
            pol = make_policy(RuntimeConfig(mode="static", static_n=1, on_unsafe=mode), env)
            state, obs = env.reset(0)
            pol.reset(obs)
            low, high = env.action_limits
            for t in range(12):
                if t == 2:
                    obs = {**obs, "force": np.array(obs["force"])}
                    obs["force"][0, 0, 0] = 1e38
                if t == 2 and mode == "raise":
                    with pytest.raises(InputError, match=r"step 2: force_\w+ of world 0 is .* training std"):
                        pol.step(obs)
                    break
                a = pol.step(obs)
                assert np.all(np.isfinite(a)) and np.all((a >= low) & (a <= high)), (t, a)
                if t == 2:
                    np.testing.assert_array_equal(a[0, :6], 0.0)  # held: no motion
                    assert a[0, 6] == pytest.approx(obs["state"][0, 6])  # the gripper stays where it is
                state, obs = env.step(state, a)
            if mode == "hold":
                assert [(e.step, e.kind) for e in pol.safety_events][:1] == [(2, "input")]
    finally:
        env.close()
