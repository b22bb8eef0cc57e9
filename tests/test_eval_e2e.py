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
        "--n-max", "1", "2", "--adaptive", "--max-steps", "24", "--trace", "--json", str(out),
    ])
    data = json.loads(out.read_text())
    assert data["task"] == "gear" and data["trials"] == 2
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
    assert data["settings"]["static n=1"]["ae_calls_per_cycle_mean"] == 1.0
    assert data["settings"]["static n=2"]["ae_calls_per_cycle_mean"] == 2.0
    assert 1.0 <= data["settings"]["adaptive N_max=2"]["ae_calls_per_cycle_mean"] <= 2.0
    # the markdown table, the plots and the trace were written next to the JSON
    md = out.with_suffix(".md").read_text()
    assert "| static n=1 |" in md and "adaptive N_max=2" in md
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
            "--n-max", "2", "--adaptive", "--max-steps", "24"]

    def per_trial(seed: int, name: str) -> dict:
        out = tmp_path / f"{name}.json"
        evaluate.main(args + ["--seed", str(seed), "--json", str(out)])
        return {label: s["per_trial"] for label, s in json.loads(out.read_text())["settings"].items()}

    a, b, c = per_trial(3, "a"), per_trial(3, "b"), per_trial(4, "c")
    assert list(a) == ["static n=2", "adaptive N_max=2"]
    assert a == b  # exact: JSON floats hold every bit of the float32 peak forces
    assert c["static n=2"]["peak_force"] != a["static n=2"]["peak_force"]  # another seed, other episodes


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
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "gear").symlink_to(tiny_favla_checkpoint["checkpoint"], target_is_directory=True)
    # the checkpoint was found and read: the tiny model's cycle length bounds --n-max
    with pytest.raises(SystemExit, match=r"--n-max/--adaptive-n-max value 99 must be in \[1, cycle length \d+\]"):
        evaluate.main(["--config", "gear", "--n-max", "99"])
