"""One place that decides where compiled artefacts are cached.

JAX's persistent compilation cache and Warp's kernel cache both live under the project's cache dir
(``$FAVLA_CACHE_DIR``, default ``<repo>/.cache``) so that tests, benchmarks and the demo reuse compiled
functions across processes instead of paying the 20-30 s MJX compile on every run.
"""

from __future__ import annotations

import os
import pathlib

_REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent


def cache_dir() -> pathlib.Path:
    """Root of the project's cache (created on first use)."""
    path = pathlib.Path(os.environ.get("FAVLA_CACHE_DIR", _REPO_ROOT / ".cache"))
    path.mkdir(parents=True, exist_ok=True)
    return path


def enable_compilation_cache() -> pathlib.Path:
    """Turn on JAX's persistent compilation cache under ``cache_dir()/jax``; returns the path."""
    import jax

    path = cache_dir() / "jax"
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Cache even quick compiles: on a 2-core CPU every MJX/transformer compile is worth keeping.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def warp_kernel_cache_dir() -> pathlib.Path:
    """Directory for Warp's kernel cache (set before ``warp.init()``)."""
    path = cache_dir() / "warp"
    path.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("WARP_CACHE_PATH", str(path))
    return path
