"""Training workstream tests: configs/CLI, schedule, missing data, overfitting, exact resume, LoRA freezing,
pi0-layout import, and a CLI smoke run whose checkpoint ``load_for_inference`` reads back.

Compile time dominates on CPU, so every test that runs the real train step uses the SAME model/batch/EMA settings
(``_STD``, identical to the ``demo`` preset without augmentation): the step compiles once and every later test (and
the CLI subprocess) hits JAX's persistent compilation cache. The learning-rate schedule is passed to the step as an
argument, so the tests' different schedules do not change the compiled program.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import configs
from favla import train as train_cli
from favla.data.synthetic import make_synthetic_dataset
from favla.models import config as mcfg
from favla.models import model as fmodel
from favla.training import checkpoint as ckpt
from favla.training import data as tdata
from favla.training import optimizer as optim
from favla.training import pi0_import
from favla.training import state as tstate
from favla.training.config import ConfigError, TrainConfig
from favla.training.trainer import Trainer, build_model_config, train

REPO = pathlib.Path(__file__).resolve().parent.parent

# The demo preset's model settings (favla tiny, no remat, EMA 0.99, batch 8) without augmentation.
_STD = dict(
    task="gear", variant="favla", model_size="tiny", model_overrides=("remat=False",), augment=False, batch_size=8,
    ema_decay=0.99, wandb_mode="disabled", progress_bar=False, dtype="float32", seed=0,
)


def std_cfg(tmp: pathlib.Path, data_dir: pathlib.Path, **kw) -> TrainConfig:
    base = dict(_STD, name="t", data_dir=str(data_dir), checkpoint_dir=str(tmp / "ckpt"), peak_lr=3e-3, end_lr=3e-3,
                warmup_steps=10, num_train_steps=6, save_interval=1000, log_interval=1000)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> pathlib.Path:
    """One 8-frame episode in the contract's LeRobot layout (C's reference writer): batch 8 = the whole dataset."""
    return make_synthetic_dataset(tmp_path_factory.mktemp("data") / "tiny", num_episodes=1, lengths=[8],
                                  image_size=32, seed=0)


# ----------------------------------------------------------------------------------------------- configs & CLI
def test_registry_has_every_task_variant_and_demo():
    from favla.training.config import TASKS
    from sim_tasks.tasks import TASK_NAMES

    # a task added to sim_tasks needs its name in favla.training.config.Task too (tyro's --task choices)
    assert TASKS == TASK_NAMES, "favla.training.config.Task must list sim_tasks.tasks.TASK_NAMES, in order"
    names = set(configs.list_configs())
    for task in TASK_NAMES:
        assert task in names and configs.get_config(task).variant == "favla"
        for v in ("pi0", "pi0_force", "ta_vla", "forcevla", "favla_adapter_only"):
            c = configs.get_config(f"{task}_{v}")
            assert (c.task, c.variant, c.name) == (task, v, f"{task}_{v}")
    assert configs.get_config("demo").model_size == "tiny"
    with pytest.raises(ConfigError, match="unknown name 'nope'.*gear_pi0"):
        configs.get_config("nope")
    with pytest.raises(ConfigError, match="batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(ConfigError, match="model_overrides"):
        TrainConfig(model_overrides=("no_equals_sign",))
    with pytest.raises(ConfigError, match=rf"task: expected one of {re.escape(str(TASK_NAMES))}, got 'usbb'"):
        TrainConfig(task="usbb")
    g = configs.get_config("gear")
    assert str(g.resolved_data_dir) == "data/gear" and str(g.resolved_checkpoint_dir) == "checkpoints/gear"
    # Every preset builds a valid model config (cheap: no arrays).
    for n in sorted(names):
        build_model_config(configs.get_config(n), platform="cpu")


def test_list_prints_each_config_with_what_it_trains(capsys):
    assert train_cli.main(["--list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["name", "task", "variant", "model", "lora", "batch", "steps", "peak_lr", "data"]
    rows = {ln.split()[0]: ln.split() for ln in lines[1:]}
    assert set(rows) == set(configs.list_configs())
    assert rows["gear_paper"][1:8] == ["gear", "favla", "full", "on", "8", "30000", "2.5e-05"]
    assert rows["wipe_ta_vla"][1:3] == ["wipe", "ta_vla"] and rows["demo"][-1] == "data/demo"


def test_cli_flags_override_fields_and_model(tmp_path):
    from favla.train import parse_args

    cfg, _ = parse_args(["--config", "gear", "--model-size", "tiny", "--num-train-steps", "3", "--batch-size", "2",
                         "--data-dir", str(tmp_path / "d"), "--checkpoint-dir", str(tmp_path / "c"),
                         "--model-overrides", "num_denoise_steps=5", "vlm={'depth': 3}", "expert={'depth': 3}",
                         "--ema-decay", "0.5", "--lora", "on"])
    assert (cfg.name, cfg.model_size, cfg.num_train_steps, cfg.batch_size, cfg.ema_decay) == ("gear", "tiny", 3, 2, 0.5)
    assert cfg.resolved_data_dir == tmp_path / "d" and cfg.resolved_checkpoint_dir == tmp_path / "c"
    m, kwargs = build_model_config(cfg, platform="gpu")
    assert (m.num_denoise_steps, m.vlm.depth, m.dtype, m.lora is not None) == (5, 3, "bfloat16", True)
    assert build_model_config(cfg, platform="cpu")[0].dtype == "float32"
    assert kwargs["lora"] is True
    # The saved JSON round-trips to an equal config.
    assert TrainConfig.from_dict(json.loads(cfg.to_json())) == cfg


def test_schedule_warmup_then_cosine_to_end():
    cfg = TrainConfig(peak_lr=1e-3, end_lr=1e-5, warmup_steps=10, num_train_steps=110)
    s = optim.make_schedule(cfg)
    assert float(s(0)) == pytest.approx(1e-3 / 11)
    assert float(s(10)) == pytest.approx(1e-3)
    assert float(s(60)) == pytest.approx(1e-5 + 0.5 * (1e-3 - 1e-5), rel=1e-5)
    assert float(s(110)) == pytest.approx(1e-5) and float(s(500)) == pytest.approx(1e-5)
    vals = [float(s(i)) for i in range(10, 111)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))


def test_trainer_reads_the_schedule_from_a_host_table(tmp_path, tiny_data):
    cfg = std_cfg(tmp_path, tiny_data, peak_lr=1e-3, end_lr=1e-5, warmup_steps=7, num_train_steps=50)
    tr = Trainer(cfg)
    s = optim.make_schedule(cfg)
    got = np.array([tr.lr_at(i) for i in range(60)], np.float32)  # past the table: the schedule itself
    want = np.array([float(s(i)) for i in range(60)], np.float32)
    # float32 rounding only: the vectorized cos differs by an ulp, which near the end of the decay (cos ~ -1) is
    # ~2e-6 of the value but ~3e-11 absolute
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6 * cfg.peak_lr)
    assert tr._lr_table.shape == (50,) and tr._lr_table.dtype == np.float32


def test_missing_dataset_error_names_the_collect_command(tmp_path, capsys):
    from favla.train import main

    missing = tmp_path / "nothing_here"
    cfg = dataclasses.replace(configs.get_config("gear"), data_dir=str(missing), checkpoint_dir=str(tmp_path / "c"))
    with pytest.raises(tdata.MissingDatasetError) as e:
        train(cfg)
    cmd = f"python -m sim_tasks.collect --task gear --episodes 80 --out {missing}"
    assert cmd in str(e.value)
    rc = main(["--config", "gear", "--data-dir", str(missing), "--checkpoint-dir", str(tmp_path / "c")])
    assert rc == 2 and cmd in capsys.readouterr().err


def test_dataset_errors_are_one_line_and_name_the_task(tmp_path, capsys):
    """A dataset collected for another sim task, or a corrupt one, stops training before any compile with one line
    (exit 2) naming the dataset and what is wrong."""
    from favla.train import main

    usb = make_synthetic_dataset(tmp_path / "usb", num_episodes=1, lengths=[8], image_size=32, task="usb")
    args = ["--config", "demo", "--checkpoint-dir", str(tmp_path / "c"), "--wandb-mode", "disabled"]
    assert main(args + ["--data-dir", str(usb)]) == 2
    assert f"task: 'gear', but {usb} holds 'usb' demonstrations (meta/info.json); pass --task usb" in \
        capsys.readouterr().err
    # a task favla's configs do not know yet (one being added to sim_tasks) is a mismatch too, not a pass
    peg = make_synthetic_dataset(tmp_path / "peg", num_episodes=1, lengths=[8], image_size=32, task="peg")
    assert main(args + ["--data-dir", str(peg)]) == 2
    assert f"task: 'gear', but {peg} holds 'peg' demonstrations" in capsys.readouterr().err
    (usb / "meta" / "info.json").write_text("{not json")
    assert main(args + ["--data-dir", str(usb), "--task", "usb"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "info.json: invalid JSON" in err and len(err.strip().splitlines()) == 1


# --------------------------------------------------------------------------------------------------- training
def test_tiny_model_overfits_tiny_dataset(tmp_path, tiny_data):
    cfg = std_cfg(tmp_path, tiny_data, num_train_steps=800, peak_lr=3e-3, end_lr=3e-3, warmup_steps=10)
    res = train(cfg)
    losses = np.array([h["loss"] for h in res.history])
    assert len(losses) == 800 and np.all(np.isfinite(losses))
    first, last = losses[:5].mean(), losses[-25:].mean()
    assert last <= first / 10, f"loss fell only {first / last:.1f}x ({first:.3f} -> {last:.3f})"
    for k in ("action_loss", "variance_loss", "grad_norm", "lr", "param_norm"):
        assert k in res.history[0]


def test_resume_after_crash_reproduces_uninterrupted_run_bit_for_bit(tmp_path, tiny_data):
    n = 6
    straight = train(std_cfg(tmp_path / "a", tiny_data, num_train_steps=n, save_interval=3))
    # "Crash" after 5 steps: the last checkpoint is step 3, steps 4-5 are lost and must be recomputed identically.
    crashed = std_cfg(tmp_path / "b", tiny_data, num_train_steps=n, save_interval=3)
    first = train(crashed, stop_after=5)
    assert [h["loss"] for h in first.history] == [h["loss"] for h in straight.history[:5]]
    assert ckpt.checkpoint_steps(crashed.resolved_checkpoint_dir) == [3]
    with pytest.raises(ConfigError, match="--resume"):
        train(crashed)  # an existing run is never silently mixed with a new one
    # a resume that would not continue the same run is refused, naming what changed
    with pytest.raises(ConfigError, match=r"resume: .*trained with other settings \(batch_size: saved 8, now 4; "
                                          r"seed: saved 0, now 1\)"):
        train(dataclasses.replace(crashed, resume=True, batch_size=4, seed=1))
    resumed = train(dataclasses.replace(crashed, resume=True))
    assert resumed.start_step == 3 and int(resumed.state.step) == n
    a = np.array([h["loss"] for h in straight.history[3:]])
    b = np.array([h["loss"] for h in resumed.history])
    np.testing.assert_array_equal(b, a)  # bit for bit: resuming changes nothing, not even the last ulp
    for x, y in zip(jax.tree.leaves(straight.state), jax.tree.leaves(resumed.state)):
        np.testing.assert_array_equal(np.asarray(y), np.asarray(x))


def _largest_file(d: pathlib.Path) -> pathlib.Path:
    return max((f for f in d.rglob("*") if f.is_file()), key=lambda f: f.stat().st_size)


def _one_line_checkpoint_error(fn, match: str) -> str:
    with pytest.raises(ckpt.CheckpointError, match=match) as e:
        fn()
    assert "\n" not in str(e.value), str(e.value)
    return str(e.value)


def test_checkpoint_checksums_catch_corruption_and_resume_falls_back(tmp_path, tiny_data, capsys):
    """Every step stores a SHA-256 per file; a flipped bit, a truncated file or a missing item is one error naming
    the file (a flipped bit used to load silently, a tensor off by 1e38), and resume takes the newest step that
    verifies, moving the bad one aside, with losses equal to an uninterrupted run's."""
    n = 4
    straight = train(std_cfg(tmp_path / "a", tiny_data, num_train_steps=n, save_interval=2, max_to_keep=None))
    src = straight.checkpoint_dir
    assert ckpt.checkpoint_steps(src) == [2, 4]
    assert ckpt.verify_step(src / "4") and (src / "4" / ckpt.CHECKSUM_FILE).is_file()

    def copy(name):
        import shutil

        return pathlib.Path(shutil.copytree(src, tmp_path / name))

    flipped = copy("flipped")
    f = _largest_file(flipped / "4" / "params")
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x40
    f.write_bytes(bytes(data))
    msg = _one_line_checkpoint_error(lambda: ckpt.load_for_inference(flipped), "checksum mismatch")
    assert str(f) in msg
    ckpt.load_for_inference(flipped, step=2)  # the older step is intact

    truncated = copy("truncated")
    f = _largest_file(truncated / "4" / "params")
    os.truncate(f, 100)
    _one_line_checkpoint_error(lambda: ckpt.load_for_inference(truncated), "checksum mismatch")
    (truncated / "4" / ckpt.CHECKSUM_FILE).unlink()  # a step written before checksums: orbax's error, in one line
    _one_line_checkpoint_error(lambda: ckpt.load_for_inference(truncated), r"cannot read params \(.*truncated")

    missing = copy("missing")
    import shutil

    shutil.rmtree(missing / "4" / "params")
    _one_line_checkpoint_error(lambda: ckpt.load_for_inference(missing), r"params/\S+: missing \(the step's checksums")
    (missing / "4" / ckpt.CHECKSUM_FILE).unlink()  # the raw KeyError orbax raised before
    _one_line_checkpoint_error(lambda: ckpt.load_for_inference(missing), "item 'params' is missing")

    # NaN / inf in the stored norm stats (checksums rewritten: saved that way) are refused at load
    nan_stats = copy("nan_stats")
    meta = nan_stats / "4" / "norm_stats" / "metadata"
    d = json.loads(meta.read_text())
    d["keys"]["actions"]["std"][2] = float("nan")
    d["keys"]["force"]["mean"][0] = float("inf")
    meta.write_text(json.dumps(d))
    ckpt.write_checksums(nan_stats / "4")
    _one_line_checkpoint_error(lambda: ckpt.load_for_inference(nan_stats), r"norm stats 'actions': std is not finite "
                                                                           r"at dims \[2\]")

    # resume from the flipped copy: step 4 fails its checksums, is moved aside, training redoes steps 3-4 from 2
    cfg = dataclasses.replace(std_cfg(tmp_path / "a", tiny_data, num_train_steps=n, save_interval=2,
                                      max_to_keep=None), checkpoint_dir=str(flipped), resume=True)
    capsys.readouterr()
    resumed = train(cfg)
    out = capsys.readouterr().out
    assert "resume: step 4 does not verify" in out and "moved it to 4.corrupt" in out
    assert resumed.start_step == 2 and (flipped / "4.corrupt").is_dir()
    np.testing.assert_array_equal([h["loss"] for h in resumed.history], [h["loss"] for h in straight.history[2:]])
    assert ckpt.checkpoint_steps(flipped) == [2, 4] and ckpt.verify_step(flipped / "4")


def test_checkpoint_settings_that_would_lose_the_run_are_refused(tmp_path, tiny_data, capsys):
    # --max-to-keep 0 deleted every checkpoint, the final one included, and exited 0
    with pytest.raises(ConfigError, match=r"max_to_keep: expected an integer >= 1 .* got 0"):
        std_cfg(tmp_path, tiny_data, max_to_keep=0)
    with pytest.raises(SystemExit) as e:  # tyro's parse error (exit 2) carries the field's message
        train_cli.main(["--config", "demo", "--max-to-keep", "0", "--data-dir", str(tiny_data)])
    assert e.value.code == 2 and "max_to_keep: expected an integer >= 1" in " ".join(capsys.readouterr().err.split())
    # --resume of a mistyped checkpoint dir trained from step 0 without a word
    with pytest.raises(ConfigError, match=r"resume: checkpoint_dir .*nowhere holds no checkpoint"):
        train(std_cfg(tmp_path, tiny_data, checkpoint_dir=str(tmp_path / "nowhere"), resume=True))


_KILL_DRIVER = """
import json, os, pathlib, signal, sys
from favla.cache import enable_compilation_cache
enable_compilation_cache()
import orbax.checkpoint._src.handlers.json_checkpoint_handler as jh
from favla.training import checkpoint as ckpt
from favla.training.config import TrainConfig
from favla.training.trainer import train

cfg, kill_step, where = TrainConfig.from_dict(json.loads(sys.argv[1])), sys.argv[2], sys.argv[3]
save = jh.JsonCheckpointHandler._save_fn

def killing_save(self, item, directory):
    d = pathlib.Path(str(directory))
    if where == "orbax" and d.name.startswith("config") and d.parent.name.startswith(kill_step + "."):
        os.kill(os.getpid(), signal.SIGKILL)  # inside orbax's save: the step's tmp dir is half written
    return save(self, item, directory)

jh.JsonCheckpointHandler._save_fn = killing_save
write = ckpt.write_checksums

def killing_write(step_dir):
    if where == "checksums" and pathlib.Path(step_dir).name == kill_step:
        os.kill(os.getpid(), signal.SIGKILL)  # orbax finalized the step, its checksums are not written yet
    return write(step_dir)

ckpt.write_checksums = killing_write
train(cfg)
"""


@pytest.mark.parametrize("where", ["orbax", "checksums"])
def test_sigkill_mid_save_of_a_real_training_process_resumes_to_the_uninterrupted_losses(tmp_path, tiny_data, where):
    """A training subprocess SIGKILLed while saving step 4 (inside orbax's write, or between orbax's finalize and
    the checksums): resuming continues from the last complete step with losses and weights bit-equal to an
    uninterrupted run's."""
    n = 6
    straight = train(std_cfg(tmp_path / "a", tiny_data, num_train_steps=n, save_interval=2))
    cfg = std_cfg(tmp_path / "b", tiny_data, num_train_steps=n, save_interval=2)
    r = subprocess.run([sys.executable, "-c", _KILL_DRIVER, cfg.to_json(), "4", where], cwd=REPO,
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert r.returncode == -9, r.stderr[-3000:]
    d = cfg.resolved_checkpoint_dir
    if where == "orbax":
        assert ckpt.checkpoint_steps(d) == [2] and any(".orbax-checkpoint-tmp" in p.name for p in d.iterdir())
    else:
        assert ckpt.checkpoint_steps(d) == [2, 4] and not ckpt.verify_step(d / "4")  # complete, unverified
    resumed = train(dataclasses.replace(cfg, resume=True))
    start = 2 if where == "orbax" else 4
    assert resumed.start_step == start and int(resumed.state.step) == n
    np.testing.assert_array_equal([h["loss"] for h in resumed.history],
                                  [h["loss"] for h in straight.history[start:]])
    for x, y in zip(jax.tree.leaves(straight.state), jax.tree.leaves(resumed.state)):
        np.testing.assert_array_equal(np.asarray(y), np.asarray(x))


def test_resume_check_allows_only_what_continues_the_run(tmp_path):
    """``check_resume_config``: paths and logging may change; a longer run stretches an unset decay (noted) or keeps
    the saved one with ``--decay-steps`` equal to it; any other schedule, batch, seed or model change is refused."""
    from favla.training.trainer import check_resume_config

    saved = TrainConfig(**dict(_STD, num_train_steps=6, warmup_steps=2))
    stored = {"train_config": saved.to_dict()}
    assert check_resume_config(dataclasses.replace(saved, log_interval=7, checkpoint_dir="x"), stored, tmp_path) == []
    (note,) = check_resume_config(dataclasses.replace(saved, num_train_steps=10), stored, tmp_path)
    assert "cosine decay now ends at step 10 (--decay-steps 6 keeps the saved schedule)" in note
    assert check_resume_config(dataclasses.replace(saved, num_train_steps=10, decay_steps=6), stored, tmp_path) == []
    (note,) = check_resume_config(dataclasses.replace(saved, ordered_reduction=True), stored, tmp_path)
    assert note.startswith("ordered_reduction False -> True: ")
    for change, message in (({"decay_steps": 8}, "decay length: saved 6, now 8"),
                            ({"batch_size": 4}, "batch_size: saved 8, now 4"),
                            ({"model_overrides": ()}, "model_overrides: saved ('remat=False',), now ()"),
                            ({"peak_lr": 1.0}, "peak_lr: saved")):
        with pytest.raises(ConfigError, match=re.escape(message)):
            check_resume_config(dataclasses.replace(saved, **change), stored, tmp_path)


@pytest.mark.parametrize("freeze_vision", [False, True])
def test_lora_keeps_frozen_weights_bit_identical(freeze_vision):
    cfg = TrainConfig(lora="on", peak_lr=1e-2, warmup_steps=0, weight_decay=0.1, freeze_vision=freeze_vision)
    m = mcfg.get_model_config("favla_tiny", lora={"freeze_vision": freeze_vision})
    frozen_groups = ("vision", "vlm", "expert") if freeze_vision else ("vlm", "expert")
    params = fmodel.init_params(m, jax.random.PRNGKey(0))
    # Plant a -0.0 in a frozen weight: an "update" of +0.0 would turn it into +0.0.
    params["vlm"]["final_norm"]["scale"] = params["vlm"]["final_norm"]["scale"].at[0].set(-0.0)
    trainable = tstate.mask_to_tuple(params, fmodel.trainable_mask(params, m))
    flat_paths = list(pi0_import.flatten(params))
    assert not all(trainable) and any(trainable)
    assert all(t == (p.endswith(("lora_a", "lora_b")) or not p.startswith(frozen_groups))
               for p, t in zip(flat_paths, trainable))
    before = [np.asarray(x).copy() for x in jax.tree.leaves(params)]

    def loss_fn(p, rng, batch):  # touches every leaf, so frozen leaves DO get nonzero gradients
        return sum(jnp.sum(jnp.tanh(x + 0.1)) for x in jax.tree.leaves(p)), {}

    tx = optim.make_optimizer(cfg)
    state = tstate.init_train_state(params, trainable, tx, jax.random.PRNGKey(1), use_ema=True)
    step = jax.jit(tstate.make_train_step(loss_fn, tx, 0.9), donate_argnums=0)
    for i in range(3):
        state, _ = step(state, None, np.float32(optim.make_schedule(cfg)(i)))
    after = [np.asarray(x) for x in jax.tree.leaves(state.params)]
    for b, a, t, p in zip(before, after, trainable, flat_paths):
        if t:
            assert not np.array_equal(b, a), f"trainable {p} did not change"
        else:
            assert a.tobytes() == b.tobytes(), f"frozen {p} changed"
    # Optimizer state exists only for the trainable leaves (no Adam memory for the frozen base model).
    n_train = sum(trainable)
    assert len(state.opt_state[1].mu) == n_train and len(state.ema) == n_train


def test_lora_trains_siglip_as_openpi_unless_freeze_vision(tmp_path, tiny_data):
    """Under LoRA the Gemma experts' pretrained weights are frozen (only their LoRA factors train) and SigLIP trains
    in full, as in openpi's pi0 LoRA fine-tune; ``--freeze-vision`` freezes SigLIP too. Two real train steps move
    every SigLIP leaf by default and none with the flag; the experts' non-LoRA weights stay bit-identical in both."""
    from favla.train import parse_args

    moved = {}
    for freeze in (False, True):
        trainer = Trainer(std_cfg(tmp_path / str(freeze), tiny_data, lora="on", freeze_vision=freeze, ema_decay=None))
        assert trainer.model_cfg.lora.freeze_vision is freeze
        paths = list(pi0_import.flatten(trainer.abstract_state.params))
        mask = dict(zip(paths, trainer.trainable))
        vision = [p for p in paths if p.startswith("vision/")]
        assert vision and all(mask[p] == (not freeze) for p in vision)
        base = [p for p in paths if p.startswith(("vlm/", "expert/")) and not p.endswith(("lora_a", "lora_b"))]
        assert base and not any(mask[p] for p in base)
        assert all(mask[p] for p in paths if p.endswith(("lora_a", "lora_b")) or p.startswith("action_io/"))
        state = trainer.init_state()
        before = {p: np.asarray(x).copy() for p, x in zip(paths, jax.tree.leaves(state.params))}
        batches = trainer.data.iterator(0)
        for step in range(2):
            state, _ = trainer.step(state, next(batches), step)
        after = dict(zip(paths, (np.asarray(x) for x in jax.tree.leaves(state.params))))
        assert all(after[p].tobytes() == before[p].tobytes() for p in base)
        moved[freeze] = [p for p in vision if not np.array_equal(after[p], before[p])]
    assert moved[False] == vision and moved[True] == []
    cfg, _ = parse_args(["--config", "gear", "--model-size", "tiny", "--lora", "on", "--freeze-vision"])
    assert cfg.freeze_vision and build_model_config(cfg)[1]["lora"] == {"freeze_vision": True}


def test_freeze_vision_needs_lora_is_saved_and_older_lora_runs_read_back_frozen(tmp_path):
    import warnings

    from favla.training.checkpoint import _jsonable, model_config_from_json
    from favla.training.trainer import check_resume_config

    with pytest.raises(ConfigError, match=r"^freeze_vision: applies only under LoRA .*got lora='auto'; pass --lora on "
                                          r"or drop --freeze-vision$"):
        TrainConfig(freeze_vision=True)  # lora auto without --init-from: off
    saved = TrainConfig(**dict(_STD, lora="on", freeze_vision=True))
    with pytest.raises(ConfigError, match=re.escape("freeze_vision: saved True, now False")):
        check_resume_config(dataclasses.replace(saved, freeze_vision=False), {"train_config": saved.to_dict()},
                            tmp_path)
    # A run saved before the flag existed: under LoRA it froze SigLIP, so it reads back frozen (and resuming it
    # without --freeze-vision is refused by the check above); without LoRA nothing was frozen.
    old = {k: v for k, v in TrainConfig(**dict(_STD, lora="on")).to_dict().items() if k != "freeze_vision"}
    assert TrainConfig.from_dict(old).freeze_vision is True
    assert TrainConfig.from_dict(dict(old, lora="off")).freeze_vision is False
    m = mcfg.get_model_config("favla_tiny", lora=True)
    stored = _jsonable(m)
    del stored["lora"]["freeze_vision"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a sub-config field added since training takes its default quietly
        got = model_config_from_json({"model_config_name": "favla_tiny", "model_config_kwargs": {"lora": True},
                                      "model_config": stored})
    assert got == m


def test_frozen_weights_stored_in_compute_dtype_are_exact_and_load_for_inference(tmp_path, tiny_data):
    """LoRA + bf16 compute: the frozen matmul weights live in bf16 (trainable ones in f32), the loss is bit-identical
    to f32-stored frozen weights, and a checkpoint of that state loads back for inference (as float32)."""
    cfg = std_cfg(tmp_path, tiny_data, lora="on", dtype="bfloat16", ema_decay=None)
    trainer = Trainer(cfg)
    state = trainer.init_state()
    paths = list(pi0_import.flatten(state.params))
    dtypes = {p: x.dtype for p, x in zip(paths, jax.tree.leaves(state.params))}
    frozen_w = [p for p, t in zip(paths, state.trainable) if not t and p.endswith(("/w", "/kernel"))]
    assert frozen_w and all(dtypes[p] == jnp.bfloat16 for p in frozen_w)
    assert all(dtypes[p] == jnp.float32 for p, t in zip(paths, state.trainable) if t)
    p32 = fmodel.init_params(trainer.model_cfg, trainer.params_rng)
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(fmodel.cast_frozen_weights(p32, trainer.model_cfg))):
        assert a.dtype == b.dtype and np.array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))
    batch = next(trainer.data.iterator(0))
    loss = jax.jit(lambda p: trainer.loss_fn(p, jax.random.PRNGKey(3), batch)[0])
    assert float(loss(state.params)) == float(loss(p32))
    # Off: everything stays float32 (the old layout).
    off = Trainer(dataclasses.replace(cfg, frozen_in_compute_dtype=False))
    assert {x.dtype for x in jax.tree.leaves(jax.eval_shape(off._init_params, off.params_rng))} == {jnp.dtype("float32")}
    mngr = ckpt.make_manager(cfg.resolved_checkpoint_dir)
    ckpt.save_checkpoint(mngr, state, norm_stats_json=trainer.data.norm_stats_json,
                         config_json=trainer.config_json())
    params, _, _, _ = ckpt.load_for_inference(cfg.resolved_checkpoint_dir)
    for p, a, b in zip(paths, jax.tree.leaves(params), jax.tree.leaves(state.params)):
        assert a.dtype == jnp.float32, p
        assert np.array_equal(np.asarray(a), np.asarray(b, np.float32)), p


# -------------------------------------------------------------------------------------------------- pi0 import
def _obs(m, b=2, seed=0):
    r = np.random.default_rng(seed)
    s = m.image_size
    from favla.types import Observation

    return Observation(
        images={c: jnp.asarray(r.uniform(-1, 1, (b, s, s, 3)), jnp.float32) for c in m.camera_names},
        image_masks={c: jnp.ones((b,), bool) for c in m.camera_names},
        state=jnp.asarray(r.normal(size=(b, m.state_dim)), jnp.float32),
        force_history=jnp.asarray(r.normal(size=(b, m.force_history_len, 6)), jnp.float32),
        force_latest=jnp.asarray(r.normal(size=(b, m.force_latest_len, 6)), jnp.float32),
        tokenized_prompt=jnp.asarray(r.integers(0, 200, (b, m.max_token_len)), jnp.int32),
        tokenized_prompt_mask=jnp.asarray(np.arange(m.max_token_len)[None].repeat(b, 0) < 9),
    )


# openpi's pi0 parameter names (Physical-Intelligence/openpi: pi0.py, gemma.py, siglip.py), written out here
# independently of the rename table so that the exported checkpoint is checked against the real layout.
_IMG_BLOCK = "PaliGemma/img/Transformer/encoderblock/"
OPENPI_PI0_NAMES = sorted(
    ["PaliGemma/img/embedding/kernel", "PaliGemma/img/embedding/bias", "PaliGemma/img/pos_embedding",
     "PaliGemma/img/Transformer/encoder_norm/scale", "PaliGemma/img/Transformer/encoder_norm/bias",
     "PaliGemma/img/head/kernel", "PaliGemma/img/head/bias", "PaliGemma/llm/embedder/input_embedding"]
    + [_IMG_BLOCK + f"{ln}/{p}" for ln in ("LayerNorm_0", "LayerNorm_1") for p in ("scale", "bias")]
    + [_IMG_BLOCK + f"MlpBlock_0/{d}/{p}" for d in ("Dense_0", "Dense_1") for p in ("kernel", "bias")]
    + [_IMG_BLOCK + f"MultiHeadDotProductAttention_0/{q}/{p}" for q in ("query", "key", "value", "out")
       for p in ("kernel", "bias")]
    + [f"PaliGemma/llm/layers/attn/{e}{s}/w" for e in ("q_einsum", "kv_einsum", "attn_vec_einsum") for s in ("", "_1")]
    + [f"PaliGemma/llm/layers/mlp{s}/{w}" for s in ("", "_1") for w in ("gating_einsum", "linear")]
    + [f"PaliGemma/llm/layers/{n}{s}/scale" for n in ("pre_attention_norm", "pre_ffw_norm") for s in ("", "_1")]
    + ["PaliGemma/llm/final_norm/scale", "PaliGemma/llm/final_norm_1/scale"]
    + [f"{m}/{p}" for m in ("state_proj", "action_in_proj", "action_time_mlp_in", "action_time_mlp_out",
                            "action_out_proj") for p in ("kernel", "bias")]
)


@pytest.fixture(scope="module")
def pi0_ckpt(tmp_path_factory):
    """A tiny pi0 written as an openpi params checkpoint (orbax, {"params": ...}, openpi key names)."""
    m = mcfg.get_model_config("pi0_tiny")
    src = fmodel.init_params(m, jax.random.PRNGKey(11))
    flat = pi0_import.flatten(src)
    names = pi0_import.to_our_layout(flat)
    assert sorted(names) == OPENPI_PI0_NAMES
    path = tmp_path_factory.mktemp("openpi") / "pi0_tiny"
    pi0_import.save_openpi_flat(path, {k: np.asarray(flat[v]) for k, v in names.items()})
    return path, src, m


def test_pi0_import_reproduces_pi0_and_favla_starts_from_it(pi0_ckpt):
    path, src, m_pi0 = pi0_ckpt
    assert (path / "params").is_dir()
    fresh = fmodel.init_params(m_pi0, jax.random.PRNGKey(99))
    imported = pi0_import.load_pi0_params(path, fresh)
    for a, b in zip(jax.tree.leaves(imported), jax.tree.leaves(src)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    obs = _obs(m_pi0)
    noise = jax.random.normal(jax.random.PRNGKey(5), (2, m_pi0.action_horizon, m_pi0.action_dim))
    sample = jax.jit(fmodel.sample_actions, static_argnums=1)
    ref = sample(src, m_pi0, jax.random.PRNGKey(0), obs, noise)
    np.testing.assert_array_equal(np.asarray(sample(imported, m_pi0, jax.random.PRNGKey(0), obs, noise)),
                                  np.asarray(ref))

    # FAVLA's force adapter is zero-initialized: with the prefix extras (force tokens, variance token) off, a
    # pi0-initialized FAVLA expert computes exactly pi0's actions.
    m_ad = mcfg.get_model_config("favla_tiny", use_prefix_force=False, use_variance_head=False)
    p_ad, report = pi0_import.import_pi0(pi0_import.load_openpi_flat(path),
                                         fmodel.init_params(m_ad, jax.random.PRNGKey(3)))
    assert report["fresh"] and all(p.startswith(("force_", "variance_")) for p in report["fresh"])
    np.testing.assert_allclose(np.asarray(sample(p_ad, m_ad, jax.random.PRNGKey(0), obs, noise)),
                               np.asarray(ref), rtol=0, atol=1e-5)


_sample = jax.jit(fmodel.sample_actions, static_argnums=1)


def test_pi0_weights_sample_with_noise_on_every_padded_channel_as_pi0_does(pi0_ckpt, tmp_path, tiny_data):
    """pi0 draws its flow-matching noise at the padded action width (openpi: 32 channels, the tiny pi0 here: 8) and
    integrates every channel, the padding included; the actions are the first ``action_dim`` of the result.

    Reference: the source pi0 run with ``action_dim = padded_action_dim`` (no channel is padding, so nothing is masked:
    openpi's ``sample_actions`` on padded actions), its output sliced to the first 7 channels afterwards. The model the
    trainer builds for pi0 weights (``--init-from``; the ``<task>_paper`` presets) reproduces it at action_dim 7 from
    the same full-width noise; ``noise_on_padding=False`` (zeroed padding noise) does not."""
    path, src, m_pi0 = pi0_ckpt
    assert (m_pi0.action_dim, m_pi0.padded_action_dim) == (7, 8)
    cfg = std_cfg(tmp_path, tiny_data, variant="pi0", init_from=str(path))
    m_on = build_model_config(cfg)[0]
    assert m_on.noise_on_padding and m_on == dataclasses.replace(m_pi0, noise_on_padding=True)
    assert not build_model_config(dataclasses.replace(cfg, init_from=None))[0].noise_on_padding  # tiny from scratch
    assert build_model_config(configs.get_config("gear_paper"), platform="gpu")[0].noise_on_padding
    imported = pi0_import.load_pi0_params(path, fmodel.init_params(m_on, jax.random.PRNGKey(99)))
    obs = _obs(m_pi0)
    noise = jax.random.normal(jax.random.PRNGKey(5), (2, m_pi0.action_horizon, m_pi0.padded_action_dim))
    m_ref = dataclasses.replace(m_pi0, action_dim=m_pi0.padded_action_dim)
    ref = np.asarray(_sample(src, m_ref, jax.random.PRNGKey(0), obs, noise))[..., : m_pi0.action_dim]
    got = np.asarray(_sample(imported, m_on, jax.random.PRNGKey(0), obs, noise))
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)
    zeroed = np.asarray(_sample(imported, m_pi0, jax.random.PRNGKey(0), obs, noise))  # noise_on_padding=False
    assert np.max(np.abs(zeroed - ref)) > 1e-2


@pytest.mark.parametrize("variant,overrides", [("pi0", {}), ("favla", {"lora": True}),
                                               ("ta_vla", {"param_dtype": "bfloat16"})])
def test_streamed_pi0_import_is_bit_identical_to_the_whole_checkpoint_in_memory(pi0_ckpt, variant, overrides):
    """``load_pi0_params`` reads one array at a time through tensorstore; its params equal, bit for bit and dtype for
    dtype, ``import_pi0`` of the whole checkpoint read by orbax (``load_openpi_flat``): pi0 itself, FAVLA with LoRA
    (fresh modules and factors kept), TA-VLA (widened projections) in bfloat16 storage (converted)."""
    path, _, _ = pi0_ckpt
    m = mcfg.get_model_config(f"{variant}_tiny", **overrides)
    fresh = fmodel.init_params(m, jax.random.PRNGKey(4))
    want, report = pi0_import.import_pi0(pi0_import.load_openpi_flat(path), fresh)
    assert bool(report["widened"]) == (variant == "ta_vla") and bool(report["fresh"]) == (variant != "pi0")
    dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    got_host = pi0_import.load_pi0_params(path, fresh)
    got_dev = pi0_import.load_pi0_params(path, pi0_import.without_pi0_leaves(fresh), shardings=dev)
    paths = list(pi0_import.flatten(want))
    assert list(pi0_import.flatten(got_host)) == paths == list(pi0_import.flatten(got_dev))
    for p, w, h, g in zip(paths, jax.tree.leaves(want), jax.tree.leaves(got_host), jax.tree.leaves(got_dev)):
        assert isinstance(h, np.ndarray) and isinstance(g, jax.Array) and g.sharding == dev, p
        w = np.asarray(w)
        assert w.dtype == h.dtype == g.dtype and w.tobytes() == h.tobytes() == np.asarray(g).tobytes(), p
    # the leaves that keep their fresh value must be arrays: a tree of shapes alone is refused, in one line
    if variant != "pi0":
        with pytest.raises(pi0_import.Pi0ImportError, match=r"^params: \d+ leaves that keep their fresh value are "
                                                            r"jax.ShapeDtypeStruct \(.*\); pass the initialized"):
            pi0_import.load_pi0_params(path, jax.eval_shape(lambda: fmodel.init_params(m, jax.random.PRNGKey(4))))
    else:  # pi0 takes every leaf from the checkpoint: shapes suffice
        shapes_only = jax.eval_shape(lambda: fmodel.init_params(m, jax.random.PRNGKey(4)))
        for w, g in zip(jax.tree.leaves(want), jax.tree.leaves(pi0_import.load_pi0_params(path, shapes_only))):
            assert np.asarray(w).tobytes() == g.tobytes()


def test_streamed_pi0_import_peak_host_ram_in_a_fresh_process(tmp_path):
    """The streamed import's peak RSS above what its process held when it started, on the 131 MiB checkpoint of
    ``pi0_small`` (pi0's layout; its largest array 37% of it, like pi0's): at most 1.3x the checkpoint plus 0.1 GiB
    for tensorstore's and XLA's fixed allocations (~65 MiB on the 2-core test VM, where streamed measured ~1.5x in
    all and the whole checkpoint in memory ~2.9x). ``experiments/results/pi0_import_ram.md`` has the full-size
    proportions at 0.7 and 1.4 GiB."""
    from experiments import bench_pi0_import as bench

    ck = bench.build_checkpoint(tmp_path / "pi0_small", "pi0_small")
    r = bench.run_child("import", str(tmp_path / "pi0_small"), "pi0_small", "streamed")
    assert r["params_bytes"] == ck["array_bytes"]
    import_peak = (r["peak_mb"] - r["rss_before_import_mb"]) * 2**20
    assert import_peak <= 1.3 * ck["array_bytes"] + 0.1 * 2**30, (import_peak / ck["array_bytes"], r)


def test_pi0_import_errors_list_offending_keys(pi0_ckpt, tmp_path):
    path, src, m_pi0 = pi0_ckpt
    flat = pi0_import.load_openpi_flat(path)
    target = fmodel.init_params(m_pi0, jax.random.PRNGKey(1))
    extra = dict(flat, **{"PaliGemma/llm/bogus/w": np.zeros(3, np.float32)})
    with pytest.raises(pi0_import.Pi0ImportError, match="does not use.*PaliGemma/llm/bogus/w"):
        pi0_import.import_pi0(extra, target)
    missing = {k: v for k, v in flat.items() if k != "action_out_proj/kernel"}
    with pytest.raises(pi0_import.Pi0ImportError, match="not found.*action_io/action_out_proj/kernel"):
        pi0_import.import_pi0(missing, target)
    bad = dict(flat, **{"state_proj/bias": np.zeros(5, np.float32)})
    with pytest.raises(pi0_import.Pi0ImportError, match="shape mismatch.*state_proj/bias"):
        pi0_import.import_pi0(bad, target)
    unknown_target = dict(target, mystery={"w": jnp.zeros(2)})
    with pytest.raises(pi0_import.Pi0ImportError, match="neither.*mystery/w"):
        pi0_import.import_pi0(flat, unknown_target)
    with pytest.raises(pi0_import.Pi0ImportError, match="does not exist"):
        pi0_import.load_openpi_flat(tmp_path / "nope")
    # the streamed import: a checkpoint whose array data is cut short is one line naming the array and the fix
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(path, broken)
    data = max((f for f in (broken / "params").rglob("*") if f.is_file()), key=lambda f: f.stat().st_size)
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    with pytest.raises(pi0_import.Pi0ImportError, match=r"^init_from: cannot read \S+ \(params\.\S+\) from the "
                                                        r"checkpoint at .*copy it with cp -a\)$"):
        pi0_import.load_pi0_params(broken, target)


def test_trainer_init_from_pi0_checkpoint(pi0_ckpt, tmp_path, tiny_data):
    path, src, _ = pi0_ckpt
    cfg = std_cfg(tmp_path, tiny_data, variant="pi0", init_from=str(path), ema_decay=None)
    trainer = Trainer(cfg)
    state = trainer.init_state()
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(src)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    # pi0 weights train with noise on the padded channels; a resumed run keeps that without --init-from (read only at
    # step 0), while a new run of the same settings without pi0 weights has it off.
    assert trainer.model_cfg.noise_on_padding and trainer.model_kwargs["noise_on_padding"] is True
    ckpt.save_checkpoint(ckpt.make_manager(cfg.resolved_checkpoint_dir), state,
                         norm_stats_json=trainer.data.norm_stats_json, config_json=trainer.config_json())
    resumed = Trainer(dataclasses.replace(cfg, init_from=None, resume=True))
    assert resumed.model_cfg == trainer.model_cfg
    fresh = Trainer(dataclasses.replace(cfg, init_from=None, checkpoint_dir=str(tmp_path / "other")))
    assert not fresh.model_cfg.noise_on_padding


def test_init_from_is_checked_before_the_data_and_the_model(pi0_ckpt, tmp_path, tiny_data, monkeypatch):
    path, _, _ = pi0_ckpt
    built = []
    monkeypatch.setattr(tdata, "make_train_data", lambda *a, **k: built.append("data"))
    monkeypatch.setattr(Trainer, "_init_params", lambda *a, **k: built.append("params"))
    with pytest.raises(pi0_import.Pi0ImportError, match=r"init_from: .*/nope does not exist"):
        Trainer(std_cfg(tmp_path, tiny_data, variant="pi0", init_from=str(tmp_path / "nope")))
    (tmp_path / "empty").mkdir()
    with pytest.raises(pi0_import.Pi0ImportError, match=r"empty is not an orbax params checkpoint in openpi's layout"):
        pi0_import.check_pi0_checkpoint(tmp_path / "empty", {})
    assert built == []  # neither the data nor any parameter was touched
    monkeypatch.undo()
    small = jax.eval_shape(lambda: fmodel.init_params(mcfg.get_model_config("pi0_small"), jax.random.PRNGKey(0)))
    with pytest.raises(pi0_import.Pi0ImportError, match=r"does not fit the model .*shape mismatches"):
        pi0_import.check_pi0_checkpoint(path, small)  # metadata only: no array is read, nothing is allocated
    tiny = jax.eval_shape(lambda: fmodel.init_params(mcfg.get_model_config("pi0_tiny"), jax.random.PRNGKey(0)))
    assert len(pi0_import.check_pi0_checkpoint(path, tiny)) == len(OPENPI_PI0_NAMES)


# --------------------------------------------------------------------------------------------------- CLI smoke
@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> pathlib.Path:
    """The smallest dataset the simulator collects (one USB episode, 32 px)."""
    out = tmp_path_factory.mktemp("collected") / "usb"
    subprocess.run([sys.executable, "-m", "sim_tasks.collect", "--task", "usb", "--episodes", "1", "--out", str(out),
                    "--image-size", "32"], check=True, cwd=REPO, capture_output=True, timeout=300)
    return out


def test_cli_demo_writes_checkpoint_that_load_for_inference_reads(tmp_path, collected):
    ck = tmp_path / "ck"
    env = dict(os.environ, WANDB_MODE="offline")
    r = subprocess.run([sys.executable, "-m", "favla.train", "--config", "demo", "--task", "usb", "--num-train-steps", "2",
                        "--no-augment", "--data-dir", str(collected), "--checkpoint-dir", str(ck),
                        "--save-interval", "1", "--log-interval", "1"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "done: demo step 2" in r.stdout
    params, m, norm_stats, tcfg = ckpt.load_for_inference(ck)
    assert tcfg.name == "demo" and tcfg.num_train_steps == 2 and tcfg.data_dir == str(collected)
    assert m == mcfg.get_model_config("favla_tiny", dtype="float32", lora=None)
    abstract = jax.eval_shape(lambda: fmodel.init_params(m, jax.random.PRNGKey(0)))
    assert jax.tree.structure(params) == jax.tree.structure(abstract)
    assert all(a.shape == b.shape for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(abstract)))
    from favla.data import normalize

    from favla.data.lerobot import LeRobotDataset

    stored = normalize.load(normalize.default_path(LeRobotDataset(collected)))
    np.testing.assert_array_equal(norm_stats["actions"].mean, stored["actions"].mean)
    step, meta = ckpt.read_config(ck)
    assert step == 2 and meta["ema"] is True
    assert list((ck / "wandb").glob("offline-run-*")), "no offline wandb run written"
    with pytest.raises(ckpt.CheckpointError, match="step 7 not found"):
        ckpt.load_for_inference(ck, step=7)
    with pytest.raises(ckpt.CheckpointError, match="does not exist"):
        ckpt.load_for_inference(tmp_path / "none")
