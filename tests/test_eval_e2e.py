"""End to end: expert data → a few training steps → closed-loop batched evaluation through the CLI (2 trials)."""

from __future__ import annotations

import json

import numpy as np

from favla import evaluate
from favla.policy.stats import wilson_interval


def test_evaluate_cli_two_trials(tiny_favla_checkpoint, tmp_path):
    out = tmp_path / "eval" / "gear.json"
    res = evaluate.main([
        "--checkpoint", str(tiny_favla_checkpoint["checkpoint"]), "--trials", "2", "--num-worlds", "2",
        "--static-n", "1", "2", "--n-max", "2", "--max-steps", "24", "--trace", "--json", str(out),
        "--sim-threads", "2",  # one world per thread: physics and rendering split over two threads
    ])
    data = json.loads(out.read_text())
    assert data["task"] == "gear" and data["trials"] == 2
    # what reproduces it: the step read, the step cap, the scene variant and the command line
    assert data["step"] == 2 and data["max_steps"] == 24  # the fixture's 2-step checkpoint
    assert data["sim_threads"] == 2
    assert data["variant"] == "default" and data["command"].startswith("python -m favla.evaluate --checkpoint ")
    assert "--static-n 1 2 --n-max 2" in data["command"]
    # both machines are on record (bit-for-bit comparisons hold only on one CPU model / SIMD level / core count)
    for machine in (data["machine"], data["trained_on"]):
        assert machine["cpus"] >= 1 and machine["processor"]
        assert set(machine) >= {"cpu_model", "simd", "python", "xla_flags"}
    labels = list(data["settings"])
    assert labels == ["static n=1", "static n=2", "adaptive N_max=2"]
    for label, s in data["settings"].items():
        assert s["trials"] == 2 and 0 <= s["successes"] <= 2
        assert s["success_ci95"] == list(wilson_interval(s["successes"], 2))
        assert s["peak_force_mean"] >= 0 and np.isfinite(s["peak_force_std"])
        assert s["policy_s_per_episode_mean"] > 0
        assert 0 < s["policy_share"] < 1
        assert 1 <= min(s["per_trial"]["steps"]) and max(s["per_trial"]["steps"]) <= 24
        names = s["failure_code_names"]  # per-trial codes -> the names failure_reasons counts by
        assert names[0] == "none" and all(0 <= c < len(names) for c in s["per_trial"]["failure_reason"])
    assert data["settings"]["static n=1"]["ae_calls_per_cycle_mean"] == 1.0
    assert data["settings"]["static n=2"]["ae_calls_per_cycle_mean"] == 2.0
    assert 1.0 <= data["settings"]["adaptive N_max=2"]["ae_calls_per_cycle_mean"] <= 2.0
    # the markdown table, the plots and the trace were written next to the JSON
    md = out.with_suffix(".md").read_text()
    assert "| static n=1 |" in md and "adaptive N_max=2" in md
    assert "episodes capped at 24 control steps" in md
    for suffix in ("_success.png", "_peak_force.png", "_trace.png", "_trace.json"):
        assert (out.parent / f"gear{suffix}").stat().st_size > 0
    trace = json.loads((out.parent / "gear_trace.json").read_text())
    T = len(trace["time"])
    assert T >= 1 and len(trace["nu"]) == len(trace["n"]) == len(trace["future_variance"]) == T
    assert all(1 <= n <= 2 for n in trace["n"])
    # the runtime's schedule reproduces n from ν̃ (n = max(1, ceil(ν̃ · N_max)))
    nu = np.asarray(trace["nu"])
    np.testing.assert_array_equal(np.maximum(1, np.ceil(nu * 2 - 1e-5)), trace["n"])
    assert res["settings"]["static n=1"]["trials"] == 2


def test_same_seeds_same_initial_states(tiny_favla_checkpoint):
    """Every setting sees the same episodes: the env reset for batch j depends only on the seed."""
    from sim_tasks import make_env

    env = make_env("gear", num_worlds=2, backend="cpu", image_size=32)
    _, o1 = env.reset(5)
    _, o2 = env.reset(5)
    _, o3 = env.reset(6)
    np.testing.assert_array_equal(o1["state"], o2["state"])
    np.testing.assert_array_equal(o1["images"]["head"], o2["images"]["head"])
    assert not np.array_equal(o1["images"]["head"], o3["images"]["head"])


def test_evaluation_repeats_bit_for_bit(tiny_favla_checkpoint, tmp_path):
    """The same checkpoint and seed give the same per-trial outcomes (success, peak force, failure reason, steps,
    AE calls): the paired comparisons (McNemar, adaptive vs static on the same trials) rest on this."""
    args = ["--checkpoint", str(tiny_favla_checkpoint["checkpoint"]), "--trials", "2", "--num-worlds", "2",
            "--static-n", "2", "--n-max", "2", "--max-steps", "24"]

    def per_trial(seed: int, name: str) -> dict:
        out = tmp_path / f"{name}.json"
        evaluate.main(args + ["--seed", str(seed), "--json", str(out)])
        return {label: s["per_trial"] for label, s in json.loads(out.read_text())["settings"].items()}

    a, b, c = per_trial(3, "a"), per_trial(3, "b"), per_trial(4, "c")
    assert list(a) == ["static n=2", "adaptive N_max=2"]
    assert a == b  # exact: JSON floats hold every bit of the float32 peak forces
    assert c["static n=2"]["peak_force"] != a["static n=2"]["peak_force"]  # another seed, other episodes


def test_rendering_only_cycle_frames_changes_nothing(tiny_favla_checkpoint):
    """rollout_batch renders only the frames that start a visual cycle (the policy's prefill reads images, its AE
    calls read state and force): every action, ν̃, n and outcome equals rendering every frame, while the env
    renders one frame in C."""
    from sim_tasks import make_env

    make_policy, parts = evaluate.policy_factory(tiny_favla_checkpoint["checkpoint"])
    adaptive = evaluate.make_settings((), (2,), cycle_length=4)[0]
    env = make_env("gear", num_worlds=2, backend="cpu", image_size=parts.image_size)
    renders = []
    render = env._render
    env._render = lambda state: (renders.append(state.frame), render(state))[1]
    runs = {}
    for every in (True, False):
        renders.clear()
        policy = make_policy(adaptive.runtime, env)
        res = evaluate.rollout_batch(env, policy, seed=1, max_steps=13, stop_when_done=False,
                                     render_every_step=every)
        runs[every] = (res, len(renders))
    env.close()
    (full, n_full), (lazy, n_lazy) = runs[True], runs[False]
    assert n_full == 1 + 13 and n_lazy == 1 + 3  # reset + every step, against reset + the steps before t = 4, 8, 12
    for a, b in zip(full["records"], lazy["records"], strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.nu, b.nu)
        np.testing.assert_array_equal(a.call_mask, b.call_mask)
    for k in full["metrics"]:
        np.testing.assert_array_equal(full["metrics"][k], lazy["metrics"][k], err_msg=k)


def test_evaluate_config_finds_the_checkpoint_training_wrote(tiny_favla_checkpoint, tmp_path, monkeypatch):
    """``--config NAME`` alone reads the checkpoint where ``python -m favla.train --config NAME`` writes it
    (./checkpoints/NAME), and says how to make one when there is none."""
    import pytest

    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match=r"config 'gear' has no checkpoint at checkpoints/gear; train it with "
                                         r"`python -m favla\.train --config gear`"):
        evaluate.main(["--config", "gear", "--n-max", "1"])
    with pytest.raises(SystemExit, match=r"evaluate: --checkpoint .*nowhere: checkpoint directory does not exist"):
        evaluate.main(["--checkpoint", str(tmp_path / "nowhere"), "--n-max", "1"])
    with pytest.raises(SystemExit, match=r"evaluate: --config: unknown name 'gaer'"):
        evaluate.main(["--config", "gaer"])
    with pytest.raises(SystemExit, match=r"evaluate: --task 'usbb' unknown; expected one of usb, gear, box, wipe"):
        evaluate.main(["--checkpoint", str(tiny_favla_checkpoint["checkpoint"]), "--task", "usbb"])
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "gear").symlink_to(tiny_favla_checkpoint["checkpoint"], target_is_directory=True)
    # the checkpoint was found and read: the tiny model's cycle length bounds --n-max
    with pytest.raises(SystemExit, match=r"--n-max value 99 must be in \[1, cycle length \d+\]"):
        evaluate.main(["--config", "gear", "--n-max", "99"])
    with pytest.raises(SystemExit, match=r"favla_tiny's cycle is 4 steps because H = 8 \(the cycle is min\(8, H/2\)"):
        evaluate.main(["--config", "gear", "--n-max", "8"])
    with pytest.raises(SystemExit, match=r"--static-n value 99 must be in \[1, cycle length \d+\]"):
        evaluate.main(["--config", "gear", "--static-n", "99"])
    with pytest.raises(SystemExit, match=r"execution_horizon: expected >= cycle_length"):
        evaluate.main(["--config", "gear", "--cycle-length", "4", "--execution-horizon", "2"])
    with pytest.raises(SystemExit, match="no settings"):
        evaluate.main(["--config", "gear", "--static-n", "--n-max"])


def test_evaluate_flags_fail_in_one_line(capsys):
    """Counts must be >= 1 and the renamed flags say what replaced them (argparse exits 2 with one message line,
    before any checkpoint is read)."""
    import pytest

    cases = [(["--trials", "0"], "argument --trials: expected an integer >= 1, got 0"),
             (["--num-worlds", "0"], "argument --num-worlds: expected an integer >= 1, got 0"),
             (["--max-steps", "0"], "argument --max-steps: expected an integer >= 1, got 0"),
             (["--sim-threads", "0"], "argument --sim-threads: expected an integer >= 1, got 0"),
             (["--n-max", "0"], "argument --n-max: expected an integer >= 1, got 0"),
             (["--static-n", "x"], "argument --static-n: expected an integer >= 1, got 'x'"),
             (["--adaptive"], "--adaptive was removed: the adaptive settings are --n-max's values now"),
             (["--adaptive-n-max", "4"], "--adaptive-n-max was removed: give the N_max values to --n-max")]
    for argv, message in cases:
        with pytest.raises(SystemExit) as e:
            evaluate.main(["--checkpoint", "unused"] + argv)
        assert e.value.code == 2
        assert message in capsys.readouterr().err


def test_evaluate_default_settings_follow_the_model(tiny_favla_checkpoint, monkeypatch):
    """No --static-n / --n-max: static n = 1 plus adaptive N_max = min(4, cycle) for a model with a variance head,
    static n = 1 alone for one without (pi0's tiny config); --n-max on such a model is an error naming it."""
    import pytest

    from favla.models.config import get_model_config
    from favla.policy import loading

    seen = {}
    monkeypatch.setattr(evaluate, "run_evaluation", lambda **kw: seen.update(kw) or {"markdown": ""})
    ck = str(tiny_favla_checkpoint["checkpoint"])
    evaluate.main(["--checkpoint", ck])
    cycle = seen["settings"][0].runtime.cycle_length
    assert [s.label for s in seen["settings"]] == ["static n=1", f"adaptive N_max={min(4, cycle)}"]
    evaluate.main(["--checkpoint", ck, "--static-n", "--n-max", "1", "2"])
    assert [s.label for s in seen["settings"]] == ["adaptive N_max=1", "adaptive N_max=2"]
    pi0 = get_model_config("pi0_tiny")
    assert not pi0.has_variance_head
    monkeypatch.setattr(loading, "peek_model_config", lambda *a, **k: pi0)
    evaluate.main(["--checkpoint", ck])
    assert [s.label for s in seen["settings"]] == ["static n=1"]
    with pytest.raises(SystemExit, match=r"--n-max \(force-adaptive settings\) needs a model with a variance head; "
                                         r"pi0_tiny has none"):
        evaluate.main(["--checkpoint", ck, "--n-max", "2"])


def test_trace_for_world_names_what_is_missing():
    import pytest

    from favla.data.labels import LabelConfig

    with pytest.raises(ValueError, match=r"result has no trace; run rollout_batch\(\.\.\., trace=True\)"):
        evaluate.trace_for_world({"steps": np.array([3])}, 0, label_cfg=LabelConfig(window=8))
    with pytest.raises(ValueError, match="world 5 out of range; the result has 2 worlds"):
        evaluate.trace_for_world({"steps": np.array([3, 3]), "trace": {}}, 5, label_cfg=LabelConfig(window=8))


def test_evaluate_disturb_variant_records_each_trials_disturbance(tiny_favla_checkpoint, tmp_path, monkeypatch):
    """``--variant disturb`` runs, and each setting's ``per_trial`` records every trial's disturbance next to its
    success: the push the env drew for that trial (``info["disturb"]``: force vector, delay), when it started and
    whether it fired within the episode. Run twice on 2 trials: the task's own push (no contact within 6 steps:
    nothing fires), then the same draws with contact at any force and a 1-step delay (both fire)."""
    import dataclasses

    import sim_tasks
    from sim_tasks import core

    ck, steps = str(tiny_favla_checkpoint["checkpoint"]), 6
    env = sim_tasks.make_env("gear", num_worlds=2, backend="cpu", image_size=8, variant="disturb", render=False)
    state, _ = env.reset(0)
    drawn = env.privileged(state)["info"]["disturb"]
    env.close()

    def run(name):
        out = tmp_path / f"{name}.json"
        evaluate.main(["--checkpoint", ck, "--trials", "2", "--num-worlds", "2", "--static-n", "1", "--n-max",
                       "--variant", "disturb", "--max-steps", str(steps), "--json", str(out)])
        data = json.loads(out.read_text())
        assert data["variant"] == "disturb"
        assert data["disturbance"] == core.disturbance_of(sim_tasks.get_spec("gear"), "disturb").describe()
        s = data["settings"]["static n=1"]
        recs = s["per_trial"]["disturbance"]
        assert len(recs) == len(s["per_trial"]["success"]) == 2
        for w, r in enumerate(recs):  # trial w is world w of seed 0
            assert (r["kind"], r["body"]) == ("push", "gear")
            np.testing.assert_allclose(r["force_n"], drawn["vec"][w], rtol=0, atol=0)
            assert r["duration_steps"] == int(drawn["duration"][w])
            assert r["applied"] == (r["start_step"] is not None and r["start_step"] <= s["per_trial"]["steps"][w])
        return s, recs

    s, recs = run("task")
    assert all(not r["applied"] and r["start_step"] is None and r["contact_step"] is None for r in recs)
    assert [r["delay_steps"] for r in recs] == drawn["delay"].tolist()
    assert s["disturbance"] == {"kind": "push", "applied": 0, "not_applied": 2, "success_rate_applied": None,
                                "success_rate_not_applied": s["success_rate"]}

    real = core.disturbance_of

    def at_contact(spec, variant):  # the same draws (one uniform each), but contact at any force and a 1-step delay
        d = real(spec, variant)
        return d and dataclasses.replace(d, contact_force=0.0, delay=(0.0, 0.0))

    monkeypatch.setattr(core, "disturbance_of", at_contact)
    s, recs = run("fired")
    assert all(r["applied"] and r["delay_steps"] == 1 and r["start_step"] == r["contact_step"] + 1 for r in recs)
    assert all(0 <= r["contact_step"] < steps for r in recs)
    assert s["disturbance"]["applied"] == 2 and s["disturbance"]["success_rate_applied"] == s["success_rate"]
