"""Shared test setup: float32 on CPU, the persistent compilation cache, offline wandb."""

import os

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from favla.cache import enable_compilation_cache, warp_kernel_cache_dir  # noqa: E402

enable_compilation_cache()
warp_kernel_cache_dir()
