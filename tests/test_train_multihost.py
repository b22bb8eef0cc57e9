"""Multi-process training (``jax.distributed``) equals one process with as many devices.

Two local processes with 4 fake CPU devices each (gloo collectives, a coordinator on a free localhost port)
against one process with 8, on the same (batch=4, fsdp=2) mesh shape: bit-identical losses, gradient norms and
train state step for step (``ordered_reduction``, which sums the devices' partial losses and gradients in mesh
order; XLA's own all-reduces round differently across processes, see docs/training.md), a checkpoint written by
the two that one process restores and continues, and one written by one process that the two continue. A failure
on one process ends both with its message. Each run is a fresh interpreter, since the device count and
``jax.distributed`` are fixed at JAX's start.
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from favla.data.synthetic import make_synthetic_dataset

REPO = pathlib.Path(__file__).resolve().parent.parent

# Runs in one interpreter, one after the other: each trains (or resumes) the tiny pi0 in `ck` until `stop` steps and
# prints the per-step losses. `coord` None = one process.
SCRIPT = textwrap.dedent(
    """
    import dataclasses, json, sys
    from favla.cache import enable_compilation_cache
    enable_compilation_cache()
    from favla.training.config import TrainConfig
    from favla.training import distributed, trainer

    a = json.loads(sys.argv[1])
    base = TrainConfig(name="mh", task="gear", variant="pi0", model_size="tiny", model_overrides=("remat=False",),
                       augment=False, batch_size=8, dtype="float32", data_dir=a["data"], wandb_mode="disabled",
                       progress_bar=False, peak_lr=1e-3, warmup_steps=0, ema_decay=0.9, num_train_steps=3,
                       save_interval=2, max_to_keep=None, fsdp_devices=2, seed=3, ordered_reduction=True,
                       coordinator_address=a.get("coord"), num_processes=a.get("n"), process_id=a.get("pid"))
    distributed.initialize(base)
    import hashlib
    import jax, numpy as np
    from jax.experimental import multihost_utils
    for run in a["runs"]:
        with distributed.failure_guard():
            cfg = dataclasses.replace(base, checkpoint_dir=run["ck"], resume=run["resume"])
            # a low FSDP threshold: most of the tiny model's weights (and Adam moments) are split over fsdp
            res = trainer.Trainer(cfg, min_fsdp_size=64).run(stop_after=run.get("stop"))
            # the whole train state (params, Adam moments, EMA, step), gathered on every process: a copy
            state = multihost_utils.process_allgather(res.state, tiled=True)
        digest = hashlib.sha256(b"".join(np.ascontiguousarray(x).tobytes() for x in jax.tree.leaves(state)))
        print("RESULT", json.dumps({"process": jax.process_index(), "processes": jax.process_count(),
                                    "devices": len(jax.devices()), "local": len(jax.local_devices()),
                                    "start": res.start_step, "losses": [h["loss"] for h in res.history],
                                    "grad_norms": [h["grad_norm"] for h in res.history],
                                    "param_norms": [h["param_norm"] for h in res.history],
                                    "state": digest.hexdigest()}))
    """
)


def _env(devices: int) -> dict[str, str]:
    # the suite's cheap CPU codegen flags (conftest) stay next to the device count
    flags = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}").strip()
    return dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _results(proc_out: str) -> list[dict]:
    return [json.loads(x[len("RESULT "):]) for x in proc_out.splitlines() if x.startswith("RESULT ")]


def run_single(data: pathlib.Path, *runs: dict) -> list[dict]:
    """``runs`` in one process of 8 devices."""
    r = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(dict(data=str(data), runs=list(runs)))], cwd=REPO,
                       env=_env(8), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]
    return _results(r.stdout)


def launch_pair(argvs: list[list[str]], timeout: float = 600) -> list[subprocess.CompletedProcess]:
    """Start two processes (4 fake devices each) at once and wait for both."""
    procs = [subprocess.Popen(argv, cwd=REPO, env=_env(4), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for argv in argvs]
    out = []
    try:
        for p in procs:
            so, se = p.communicate(timeout=timeout)
            out.append(subprocess.CompletedProcess(p.args, p.returncode, so, se))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return out


def run_pair(data: pathlib.Path, run: dict) -> list[dict]:
    """``run`` in two processes of 4 devices each: each process's result."""
    coord = f"localhost:{_free_port()}"
    args = dict(data=str(data), runs=[run], coord=coord, n=2)
    out = launch_pair([[sys.executable, "-c", SCRIPT, json.dumps(dict(args, pid=pid))] for pid in (0, 1)])
    for r in out:
        assert r.returncode == 0, r.stderr[-4000:]
    return [_results(r.stdout)[0] for r in out]


def test_two_processes_equal_one_process_save_and_resume_across_layouts(tmp_path):
    from favla.training import checkpoint as ckpt

    data = make_synthetic_dataset(tmp_path / "d", num_episodes=2, lengths=[10, 9], image_size=32, seed=1)
    multi_ck, single_ck = tmp_path / "multi", tmp_path / "single"

    # 2 processes x 4 devices: steps 0, 1, then the step-2 checkpoint
    p0, p1 = run_pair(data, dict(ck=str(multi_ck), resume=False, stop=2))
    assert (p0["process"], p1["process"], p0["processes"]) == (0, 1, 2)
    assert (p0["devices"], p0["local"]) == (8, 4)
    assert p0["losses"] == p1["losses"] and len(p0["losses"]) == 2
    assert ckpt.checkpoint_steps(multi_ck) == [2]
    assert ckpt.verify_step(multi_ck / "2")  # process 0 wrote the checksums of the coordinated save
    saved = json.loads((multi_ck / "train_config.json").read_text())
    assert saved["processes"] == 2 and saved["train_config"]["num_processes"] is None

    # 1 process x 8 devices: the same two steps, then it continues the two processes' run (a resume across layouts)
    # and its own
    single, resumed_single, resumed_own = run_single(data, dict(ck=str(single_ck), resume=False, stop=2),
                                                     dict(ck=str(multi_ck), resume=True),
                                                     dict(ck=str(single_ck), resume=True))
    assert single["devices"] == 8 and single["processes"] == 1
    # Same global batches, same per-device programs, and every cross-device sum added in mesh order
    # (ordered_reduction): bit for bit the same steps. (XLA's all-reduces instead sum in the collective library's
    # order, gloo's ring across processes vs rank order in one: ~1 float32 ulp apart per step, docs/training.md.)
    for key in ("losses", "grad_norms", "param_norms", "state"):
        assert p0[key] == p1[key] == single[key], (key, p0[key], single[key])

    # the two layouts' step-2 checkpoints hold the same weights (read by this single-device process)
    multi_params = ckpt.load_for_inference(multi_ck, 2)[0]
    single_params = ckpt.load_for_inference(single_ck, 2)[0]
    import jax

    for a, b in zip(jax.tree.leaves(multi_params), jax.tree.leaves(single_params), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))

    # the one process continued the two processes' run from their step 2 (the reverse direction runs the same
    # restore code with the roles swapped; left out to keep the suite's time: a 2-process launch compiles twice)
    assert resumed_single["start"] == 2 and len(resumed_single["losses"]) == 1
    assert np.isfinite(resumed_single["losses"]).all()
    # step 3 from the two processes' checkpoint is step 3 from the one process's, bit for bit
    for key in ("losses", "grad_norms", "param_norms", "state"):
        assert resumed_single[key] == resumed_own[key], (key, resumed_single[key], resumed_own[key])
    assert ckpt.checkpoint_steps(multi_ck) == [2, 3] and ckpt.checkpoint_steps(single_ck) == [2, 3]


def test_failure_on_one_process_ends_both_with_its_message(tmp_path):
    """Process 1 has no dataset: it fails with the missing-dataset error, and process 0 (waiting for it to reach
    the data barrier) ends with the same message instead of hanging."""
    data = make_synthetic_dataset(tmp_path / "d", num_episodes=1, lengths=[8], image_size=32, seed=1)
    coord = f"localhost:{_free_port()}"
    common = ["--config", "demo", "--num-train-steps", "2", "--wandb-mode", "disabled", "--no-progress-bar",
              "--coordinator-address", coord, "--num-processes", "2"]
    argv = [[sys.executable, "-m", "favla.train", *common, "--process-id", str(pid), "--data-dir", str(d),
             "--checkpoint-dir", str(tmp_path / f"ck{pid}")] for pid, d in ((0, data), (1, tmp_path / "missing"))]
    r0, r1 = launch_pair(argv, timeout=180)
    assert r1.returncode == 2, r1.stderr[-3000:]
    assert f"error: data_dir: no LeRobot dataset at {tmp_path / 'missing'}" in r1.stderr
    assert r0.returncode == 1, r0.stderr[-3000:]
    assert f"error: process 1 of 2 failed: data_dir: no LeRobot dataset at {tmp_path / 'missing'}" in r0.stderr


def test_process_shares_concatenate_to_the_global_batch(tmp_path):
    """The loader's rows of two processes are the one-process batch, delayed prefixes included."""
    from favla.data import lerobot, loader, normalize
    from favla.models import config as mcfg

    data = make_synthetic_dataset(tmp_path / "d", num_episodes=2, lengths=[10, 9], image_size=32, seed=1)
    ds = lerobot.LeRobotDataset(data)
    model_cfg = mcfg.get_model_config("favla_tiny")
    stats = normalize.load_or_compute(ds)
    make = lambda rows: loader.DataLoader(ds, model_cfg, stats, 8, seed=5, prefix_delay=3, rows=rows)
    whole, first, second = make(None), make((0, 4)), make((4, 8))
    import jax

    for step in (0, 3):
        full = whole.batch(step)
        halves = [first.batch(step), second.batch(step)]
        assert first.indices(step) + second.indices(step) == whole.indices(step)
        np.testing.assert_array_equal(np.concatenate([first.delays(step), second.delays(step)]), whole.delays(step))
        for a, b, c in zip(jax.tree.leaves(full), *(jax.tree.leaves(h) for h in halves)):
            np.testing.assert_array_equal(np.concatenate([b, c]), a)
    with pytest.raises(ValueError, match=r"rows: expected 0 <= start < stop <= batch_size \(8\), got \(4, 9\)"):
        make((4, 9))


@pytest.mark.parametrize("variant", ["favla", "ta_vla"])
def test_loss_shares_add_up_to_the_whole_batch_loss(variant):
    """``compute_loss(axis_name=...)`` (the ordered step's loss): a device's share is its rows' sums over the whole
    batch's counts. Four lanes of a named vmap that each hold the full batch (and key) return a quarter of its
    loss each: the action-step count (half of sample 0's chunk is masked), the variance mean (favla) and the
    future-force term (ta_vla) are all normalized over the lanes."""
    import jax

    from favla.models import config as mcfg
    from favla.models import model as fmodel
    from favla.models.impl import ImplConfig
    from favla.models.testing import make_batch

    cfg, impl = mcfg.get_model_config(f"{variant}_tiny"), ImplConfig(remat=False)
    params = fmodel.init_params(cfg, jax.random.PRNGKey(0))
    batch, rng = make_batch(cfg, 2), jax.random.PRNGKey(1)
    whole = jax.jit(lambda p: fmodel.compute_loss(p, cfg, rng, batch, impl=impl))(params)
    shares = jax.jit(jax.vmap(lambda p: fmodel.compute_loss(p, cfg, rng, batch, impl=impl, axis_name="d"),
                              in_axes=None, axis_size=4, axis_name="d"))(params)
    assert set(shares[1]) == set(whole[1])
    expected = ["loss", "action_loss", "variance_loss"] + (["force_loss"] if variant == "ta_vla" else [])
    for k in expected:
        np.testing.assert_allclose(4 * np.asarray(shares[1][k]), float(whole[1][k]), rtol=1e-6, err_msg=k)
    assert float(whole[1]["variance_loss"]) > 0 or variant != "favla"
    np.testing.assert_allclose(4 * np.asarray(shares[0]), float(whole[0]), rtol=1e-6)


def test_ordered_step_on_one_device_matches_the_plain_step_and_keeps_its_optimizer_state_tree():
    """The ordered step's plumbing on a one-device mesh, with a loss that draws nothing (so both steps see the same
    numbers): the gradient, the clip with the norm passed in (clipping here: the norm is far above 1), Adam, the
    EMA and the metrics agree with the plain step to float rounding, and both optimizers have the same state tree
    (so either setting restores the other's checkpoints)."""
    import jax
    import jax.numpy as jnp
    import optax

    from favla.training import optimizer as optim
    from favla.training import reduction
    from favla.training import sharding as shard
    from favla.training import state as tstate
    from favla.training.config import TrainConfig

    rng = np.random.default_rng(0)
    params = {"w": jnp.asarray(rng.normal(size=(5, 3)), jnp.float32), "b": jnp.zeros((3,), jnp.float32)}
    batch = (jnp.asarray(rng.normal(size=(8, 5)), jnp.float32), jnp.asarray(rng.normal(size=(8, 3)) * 30, jnp.float32))

    def loss_fn(p, key, rows, axis_name=None):
        x, y = rows
        sq = jnp.sum(jnp.square(x @ p["w"] + p["b"] - y))
        n = x.shape[0] * (1 if axis_name is None else reduction.axis_size(axis_name))
        return sq / n, {"sq": sq / n}

    mesh = shard.make_mesh(1, devices=jax.devices()[:1])
    out = {}
    for ordered in (False, True):
        cfg = TrainConfig(peak_lr=1e-2, warmup_steps=0, ordered_reduction=ordered)
        tx = optim.make_optimizer(cfg)
        state = tstate.init_train_state(params, (True, True), tx, jax.random.PRNGKey(1), use_ema=True)
        step = jax.jit(tstate.make_train_step(loss_fn, tx, 0.9, ordered_mesh=mesh if ordered else None))
        metrics = []
        for i in range(3):
            state, m = step(state, batch, np.float32(1e-2))
            metrics.append(jax.device_get(m))
        out[ordered] = state, metrics
    (plain, m_plain), (ordered, m_ordered) = out[False], out[True]
    assert jax.tree.structure(plain.opt_state) == jax.tree.structure(ordered.opt_state)
    assert m_plain[0]["grad_norm"] > 10  # the clip is active
    for a, b in zip(m_plain, m_ordered, strict=True):
        assert set(a) == set(b)
        for k in a:
            np.testing.assert_allclose(b[k], a[k], rtol=1e-5, err_msg=k)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(ordered), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-7)
    assert isinstance(optim.make_optimizer(TrainConfig(ordered_reduction=True)), optax.GradientTransformationExtraArgs)
    assert float(reduction.fixed_sum([jnp.float32(x) for x in (1e8, 1.0, -1e8, 1.0)])) == 0.0  # (a + b) + (c + d)
