"""One sharded train step equals the single-device step (8 fake CPU devices in a subprocess).

``XLA_FLAGS=--xla_force_host_platform_device_count=8`` must be set before JAX initializes, and the main test process
already has one CPU device, so the check runs in a fresh interpreter. The sharded run uses a (batch=4, fsdp=2) mesh:
the batch is split 8 ways over both axes (data parallel) and parameters over the fsdp axis (FSDP, with a low
size threshold so that the tiny model's weights really are split).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import textwrap

from favla.data.synthetic import make_synthetic_dataset

REPO = pathlib.Path(__file__).resolve().parent.parent

SCRIPT = textwrap.dedent(
    """
    import dataclasses, json, sys
    from favla.cache import enable_compilation_cache
    enable_compilation_cache()
    import jax, numpy as np
    from favla.training.config import TrainConfig
    from favla.training.trainer import Trainer, build_model_config
    from favla.training import data as tdata, sharding as shard

    assert len(jax.devices()) == 8, jax.devices()
    data_dir, ck = sys.argv[1], sys.argv[2]
    cfg = TrainConfig(name="s", task="gear", variant="pi0", model_size="tiny", model_overrides=("remat=False",),
                      augment=False, batch_size=8, dtype="float32", data_dir=data_dir, checkpoint_dir=ck,
                      wandb_mode="disabled", progress_bar=False, peak_lr=1e-3, warmup_steps=0)
    model_cfg, _ = build_model_config(cfg)
    data = tdata.make_train_data(cfg, model_cfg)
    batch = next(data.iterator(0))

    single = Trainer(cfg, mesh=shard.make_mesh(1, devices=jax.devices()[:1]), data=data)
    s1 = single.init_state()
    p0 = jax.device_get(s1.params)
    s1, m1 = single.step(s1, batch, 0)

    multi = Trainer(dataclasses.replace(cfg, fsdp_devices=2), data=data, min_fsdp_size=64)
    s8 = multi.init_state()
    init_diff = max(float(np.max(np.abs(np.asarray(a) - b))) for a, b in
                    zip(jax.tree.leaves(jax.device_get(s8.params)), jax.tree.leaves(p0)))
    specs = [x.sharding.spec for x in jax.tree.leaves(s8.params)]
    n_fsdp = sum(1 for s in specs if "fsdp" in tuple(s))
    s8, m8 = multi.step(s8, batch, 0)
    batch_spec = str(shard.shard_batch(batch, multi.mesh).actions.sharding.spec)

    d = np.concatenate([np.abs(np.asarray(a) - np.asarray(b)).ravel() for a, b in
                        zip(jax.tree.leaves(jax.device_get(s8.params)), jax.tree.leaves(jax.device_get(s1.params)))])
    mu1, mu8 = (jax.tree.leaves(jax.device_get(s.opt_state[1].mu)) for s in (s1, s8))
    mu_scale = max(float(np.max(np.abs(m))) for m in mu1)
    mu_diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(mu8, mu1))
    update = max(float(np.max(np.abs(np.asarray(a) - b))) for a, b in
                 zip(jax.tree.leaves(jax.device_get(s1.params)), jax.tree.leaves(p0)))
    print("RESULT", json.dumps({
        "mesh": dict(multi.mesh.shape), "n_params": len(specs), "n_fsdp_sharded": n_fsdp, "batch_spec": batch_spec,
        "init_diff": init_diff, "update": update, "mu_rel_diff": mu_diff / mu_scale,
        "param_max_diff": float(d.max()), "param_frac_close": float(np.mean(d <= 1e-6)),
        "loss": [float(m1["loss"]), float(m8["loss"])], "grad_norm": [float(m1["grad_norm"]), float(m8["grad_norm"])],
    }))
    """
)


def test_sharded_step_equals_single_device_step(tmp_path):
    data = make_synthetic_dataset(tmp_path / "d", num_episodes=1, lengths=[12], image_size=32, seed=1)
    # Keep the suite's cheap CPU codegen flags (conftest) next to the device count: without them this subprocess
    # alone compiled for ~2 minutes.
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(data), str(tmp_path / "ck")], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-4000:]
    res = json.loads(next(line for line in r.stdout.splitlines() if line.startswith("RESULT"))[len("RESULT "):])
    assert res["mesh"] == {"batch": 4, "fsdp": 2}
    assert res["n_fsdp_sharded"] > res["n_params"] // 2, res  # FSDP really splits the weights
    assert "batch" in res["batch_spec"] and "fsdp" in res["batch_spec"]
    assert res["init_diff"] == 0.0  # initialization does not depend on the sharding
    l1, l8 = res["loss"]
    assert abs(l1 - l8) <= 1e-5 * max(1.0, abs(l1)), res
    g1, g8 = res["grad_norm"]
    assert abs(g1 - g8) <= 1e-4 * max(1.0, abs(g1)), res
    # Gradients agree to float tolerance: Adam's first moment after one step is (1 - b1) * clipped gradient.
    assert res["mu_rel_diff"] <= 1e-4, res
    # Parameters: Adam's first step is ~lr * sign(g), so an element whose gradient is ~0 can flip sign from float
    # reassociation alone (at most 2 lr); everything else must agree.
    assert res["update"] > 1e-4, res
    assert res["param_frac_close"] >= 0.995 and res["param_max_diff"] <= 2e-3 + 1e-6, res
