"""What the command lines tell a user: the training banner and its warnings, the ETA clock, ``--resume`` reading the
saved config, why a number of expert calls per cycle is refused, and the mode of written result files."""

import dataclasses
import os
import pathlib
import subprocess

import pytest

import configs
from favla import io
from favla.policy.config import calls_per_cycle_error
from favla.training import trainer


def test_gpu_sized_preset_on_a_cpu_and_a_long_warmup_are_warned_about():
    gear = configs.get_config("gear")
    (msg,) = trainer.startup_warnings(gear, "cpu")
    assert "small model on a CPU" in msg and "--config gear --model-size tiny" in msg and "--config demo" in msg
    assert trainer.startup_warnings(gear, "gpu") == []
    assert trainer.startup_warnings(configs.get_config("demo"), "cpu") == []
    short = dataclasses.replace(configs.get_config("demo"), num_train_steps=10)  # warmup 20
    (msg,) = trainer.startup_warnings(short, "cpu")
    assert "warmup_steps=20 >= num_train_steps=10" in msg


def test_eta_is_measured_after_the_first_compiled_step(monkeypatch):
    clock = iter([100.0, 110.0])
    monkeypatch.setattr(trainer.time, "perf_counter", lambda: next(clock))
    eta = trainer._EtaClock(start=0, total=1005)
    assert eta.tick(1, None) is None  # the first step (compile) starts the clock
    assert all(eta.tick(d, None) is None for d in range(2, 6))
    msg = eta.tick(6, None)  # 10 s over 5 steps: 2 s per step, 999 steps left
    assert msg == "measured 2 s per step over 5 compiled steps: ETA 33 min for the remaining 999 steps"
    assert trainer._duration(3 * 86400) == "3.0 days" and trainer._duration(30) == "30 s"


def test_resume_starts_from_the_saved_config_and_keeps_new_flags(monkeypatch):
    from favla import train
    from favla.training import checkpoint as ckpt

    saved = dataclasses.replace(configs.get_config("demo"), num_train_steps=77, batch_size=4, dtype="float32")
    monkeypatch.setattr(ckpt, "checkpoint_steps", lambda path: [77])
    monkeypatch.setattr(ckpt, "read_config", lambda path: (77, {"train_config": saved.to_dict()}))
    cfg, _ = train.parse_args(["--config", "demo", "--resume"])
    assert (cfg.num_train_steps, cfg.batch_size, cfg.resume, cfg.dtype) == (77, 4, True, "auto")
    cfg, _ = train.parse_args(["--config", "demo", "--resume", "--num-train-steps", "100"])
    assert (cfg.num_train_steps, cfg.batch_size) == (100, 4)  # the new flag on top of the saved run


def test_calls_per_cycle_rejection_says_why():
    assert calls_per_cycle_error("--n-max", 4, 4, model="favla_tiny", action_horizon=8) is None
    msg = calls_per_cycle_error("--n-max", 8, 4, model="favla_tiny", action_horizon=8)
    assert msg.startswith("--n-max value 8 must be in [1, cycle length 4]")
    assert "favla_tiny's cycle is 4 steps because H = 8" in msg
    assert "set by --cycle-length" in calls_per_cycle_error("--static-n", 3, 2, model="m", action_horizon=32,
                                                            cycle_given=True)


def test_result_files_are_readable_by_others(tmp_path):
    old = os.umask(0o022)
    try:
        path = io.write_text_atomic(tmp_path / "r.json", "{}")
    finally:
        os.umask(old)
    assert (path.stat().st_mode & 0o777) == 0o644


def test_make_demo_installs_only_when_the_pinned_files_change(tmp_path):
    repo = pathlib.Path(__file__).resolve().parent.parent
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").touch()
    (venv / ".installed").touch()  # newer than pyproject.toml and constraints.txt
    r = subprocess.run(["make", "-n", "-C", str(repo), "demo", f"VENV={venv}"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "pip install" not in r.stdout and "-m favla.demo" in r.stdout
    os.utime(venv / ".installed", (0, 0))  # older than both
    r = subprocess.run(["make", "-n", "-C", str(repo), "demo", f"VENV={venv}"], capture_output=True, text=True)
    assert 'pip install -c constraints.txt -e ".[test]"' in r.stdout
