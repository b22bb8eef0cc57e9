"""Shared test setup: float32 on CPU, the persistent compilation cache, offline wandb."""

import os

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Tests compile many small graphs once each: cheaper XLA CPU codegen roughly halves the cold-cache compile time
# (measured on test_model's KV-cache/LoRA tests: 162 s -> 99 s of CPU) and the tiny graphs barely run slower.
_FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FAST_COMPILE).strip()

from favla.cache import enable_compilation_cache, warp_kernel_cache_dir  # noqa: E402

enable_compilation_cache()
warp_kernel_cache_dir()


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_favla_checkpoint(tmp_path_factory):
    """A 2-episode gear dataset and a 2-step tiny FAVLA checkpoint (``favla.demo.build_tiny_checkpoint``), built
    once per session and shared by the evaluation, notebook and demo tests. Returns {data, checkpoint, task}."""
    from favla.demo import build_tiny_checkpoint

    return build_tiny_checkpoint(tmp_path_factory.mktemp("tiny_favla"), log=lambda msg: None)
