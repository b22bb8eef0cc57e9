"""Multi-process (multi-host) training on JAX's multi-controller runtime (``jax.distributed``).

A run of N processes is N copies of ``python -m favla.train`` with the same flags, one per host (or per group of
local devices). :func:`initialize` joins them through ``jax.distributed.initialize``: from ``--coordinator-address
--num-processes --process-id`` when given, else from what JAX detects in the environment (SLURM, Open MPI, a
``JAX_COORDINATOR_ADDRESS``; a detected cluster of one process stays single-process). After that,
``jax.devices()`` lists every process's devices and the trainer's mesh spans them all.

What runs where (the rest runs on every process, in the same order):

- process 0 alone writes what is written once: checkpoint checksums, ``train_config.json``, the dataset's derived
  files (norm stats, labels, the verify record: the others read them after it, :func:`main_first`), wandb and the
  console output (:func:`is_main`);
- decisions that must agree are made on process 0 and shared (:func:`agree`); the coordination service's
  key-value store and barriers carry them (the same client orbax uses for its own barriers);
- a failure on any process ends every process with that process's message (:func:`failure_guard`).

With one process every function here is a no-op or the obvious local answer, so single-host code paths are
unchanged.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import jax

from favla.training.config import ConfigError, TrainConfig

T = TypeVar("T")

ERROR_PREFIX = "favla/error/"
"""Key-value directory where a failing process publishes its message (key: its process index)."""
ACK_PREFIX = "favla/ack/"
BYE_PREFIX = "favla/bye/"
BARRIER_TIMEOUT_S = 24 * 3600
"""Longest wait at a barrier: process 0 may verify a large dataset or hash a large checkpoint meanwhile, and a
failure elsewhere ends the wait through :func:`failure_guard`, not through this timeout."""
ACK_TIMEOUT_S = 30.0
"""How long a failing process waits for the others to read its message, and process 0 for the others to end."""
POLL_S = 0.5

_counter = itertools.count()


def cluster_environment() -> Any | None:
    """The cluster environment ``jax.distributed.initialize()`` would detect (SLURM, Open MPI, Kubernetes, Cloud
    TPU; opt-in ones such as mpi4py excluded), or None. Reads JAX's own detector list (``jax._src.clusters``, which
    has no public accessor), so detection is exactly JAX's."""
    try:
        from jax._src import clusters
    except ImportError:
        return None
    for env in clusters.ClusterEnv._cluster_types:
        if not env.opt_in_only_method and env.is_env_present():
            return env
    return None


def requested(cfg: TrainConfig) -> bool:
    """Whether ``cfg`` or the environment asks for more than one process."""
    if cfg.coordinator_address is not None or cfg.num_processes is not None or cfg.process_id is not None:
        return cfg.num_processes != 1
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        return True
    env = cluster_environment()
    if env is None:
        return False
    try:
        return int(env.get_process_count()) > 1
    except Exception:  # a detector that cannot count: let jax.distributed.initialize decide
        return True


def initialize(cfg: TrainConfig) -> bool:
    """Join the multi-process run that ``cfg`` (``coordinator_address``, ``num_processes``, ``process_id``) or the
    environment describes; returns whether this is a multi-process run. Idempotent; must run before anything
    touches a JAX backend (``jax.devices()``, an array, orbax). CPU processes talk through gloo collectives."""
    if jax.distributed.is_initialized():
        return jax.process_count() > 1
    if not requested(cfg):
        return False
    detected = cluster_environment()
    for field, value in (("coordinator_address", cfg.coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS")),
                         ("num_processes", cfg.num_processes), ("process_id", cfg.process_id)):
        if value is None and detected is None:
            raise ConfigError(f"{field}: not set and no cluster environment (SLURM, Open MPI, ...) detected; pass "
                              "--coordinator-address HOST:PORT --num-processes N --process-id I on every process")
    # gloo is the CPU client's cross-process collective implementation (what CPU-only runs and tests need); it
    # does not change an accelerator backend's collectives
    if not jax.config.jax_cpu_collectives_implementation:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(cfg.coordinator_address, cfg.num_processes, cfg.process_id)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"coordinator_address/num_processes/process_id: jax.distributed.initialize refused "
                          f"{cfg.coordinator_address!r}, {cfg.num_processes!r}, {cfg.process_id!r} ({e})") from None
    if jax.process_count() > 1 and jax.default_backend() == "cpu":
        # A multi-process CPU step loaded from the persistent compilation cache (which only process 0 writes)
        # hangs in its first gloo collective (jax/jaxlib 0.10.2), on process 0 as on the others, where a freshly
        # compiled one runs: CPU processes compile every program themselves. The likely cause is not gloo: XLA's
        # CPU compiler orders all collectives of a program through one shared "communicator" resource, and the
        # executable's deserialization (as in XLA's thunk_proto_serdes of that time) gives every collective a
        # resource of its own, so a cached program may start independent collectives in a different order on
        # different devices, each waiting for the others. One process of 8 CPU devices shows it too (tiny-model
        # steps under plain GSPMD: 6 of 7 runs from the cache aborted, its devices waiting at different
        # collectives; 0 of 6 freshly compiled ones); docs/training.md.
        jax.config.update("jax_enable_compilation_cache", False)
    return jax.process_count() > 1


def multi_process() -> bool:
    """Whether this process is one of several (``jax.distributed`` joined more than one); starts no backend."""
    return jax.distributed.is_initialized() and jax.process_count() > 1


def process_index() -> int:
    return jax.process_index()


def process_count() -> int:
    return jax.process_count()


def is_main() -> bool:
    """Whether this process writes what is written once and prints (process 0; always True on one process)."""
    return jax.process_index() == 0


def main_print(*args: Any, **kwargs: Any) -> None:
    """``print`` on process 0 only."""
    if is_main():
        print(*args, **kwargs)


def _client():
    from jax._src import distributed as jdist

    client = jdist.global_state.client
    if client is None:
        raise RuntimeError("jax.distributed is not initialized (call favla.training.distributed.initialize first)")
    return client


def _unique(name: str) -> str:
    """A key / barrier id unique within the run: every process calls these helpers in the same order, so the
    n-th call gets the same id everywhere."""
    return f"favla/{name}/{next(_counter)}"


def barrier(name: str) -> None:
    """Wait until every process reaches this point (no-op on one process)."""
    if jax.process_count() > 1:
        _client().wait_at_barrier(_unique(name), BARRIER_TIMEOUT_S * 1000)


def agree(name: str, fn: Callable[[], str | None]) -> str | None:
    """``fn()`` on process 0, its result (a message, or None) on every process; the others do not run ``fn``."""
    if jax.process_count() == 1:
        return fn()
    key = _unique(name)
    if is_main():
        out = fn()
        _client().key_value_set(key, "" if out is None else "!" + out)
        return out
    got = _client().blocking_key_value_get(key, BARRIER_TIMEOUT_S * 1000)
    return got[1:] if got else None


def all_true(flag: bool) -> bool:
    """Whether ``flag`` holds on every process (a barrier)."""
    if jax.process_count() == 1:
        return bool(flag)
    key = _unique("all_true")
    client = _client()
    client.key_value_set(f"{key}/{jax.process_index()}", "1" if flag else "0")
    client.wait_at_barrier(key, BARRIER_TIMEOUT_S * 1000)
    return all(v == "1" for _, v in client.key_value_dir_get(key + "/"))


def main_first(fn: Callable[[], T]) -> T:
    """``fn()`` on process 0, then on the others: what ``fn`` writes into a shared cache (norm stats, labels) is
    computed once and read by the rest; a cache each host has for itself is filled by each."""
    if jax.process_count() == 1:
        return fn()
    if is_main():
        out = fn()
        barrier("main_first")
        return out
    barrier("main_first")
    return fn()


def _errors(client) -> dict[int, str]:
    try:
        return {int(k.rsplit("/", 1)[-1]): v for k, v in client.key_value_dir_get(ERROR_PREFIX)}
    except Exception:  # the coordination service is gone (process 0 exited): JAX's own error handling takes over
        return {}


def _count(client, prefix: str) -> int:
    try:
        return len(client.key_value_dir_get(prefix))
    except Exception:
        return 0


def _wait_for(client, prefix: str, n: int) -> None:
    """Wait (at most :data:`ACK_TIMEOUT_S`) until ``n`` keys exist under ``prefix``."""
    deadline = time.monotonic() + ACK_TIMEOUT_S
    while _count(client, prefix) < n and time.monotonic() < deadline:
        time.sleep(POLL_S / 5)


class _Watch(threading.Thread):
    """Polls the key-value store for another process's failure; prints its message and ends this process."""

    def __init__(self):
        super().__init__(name="favla-failure-watch", daemon=True)
        self.client = _client()
        self.me = jax.process_index()
        self.failing = False
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(POLL_S):
            others = {p: m for p, m in _errors(self.client).items() if p != self.me}
            if not others:
                continue
            if not self.failing:  # a failing process reports its own error and only acknowledges the others'
                p = min(others)
                print(f"error: process {p} of {jax.process_count()} failed: {others[p]}", file=sys.stderr, flush=True)
            for p in others:
                with contextlib.suppress(Exception):
                    self.client.key_value_set(f"{ACK_PREFIX}{p}/{self.me}", "1")
            if not self.failing:
                leave(1)


@contextlib.contextmanager
def failure_guard(plain: tuple[type[BaseException], ...] = (ConfigError,)) -> Iterator[None]:
    """Run a multi-process block so that an error on any process ends all of them with its message.

    An exception here publishes its message (prefixed with its type unless it is one of ``plain``, the errors
    whose message stands alone, as the CLI prints them) under :data:`ERROR_PREFIX`, waits (at most
    :data:`ACK_TIMEOUT_S`) until every other process has read it, and propagates: the caller prints it and ends
    with :func:`leave`. On every other process a watch thread prints ``error: process P of N failed: <message>``
    and ends it with status 1 (:func:`leave`), wherever its main thread is waiting (a barrier, a collective,
    orbax). A process that dies without a word (killed, out of memory) is caught by JAX's own heartbeat instead
    (about 100 s). No-op on one process."""
    if jax.process_count() == 1:
        yield
        return
    watch = _Watch()
    watch.start()
    try:
        yield
    except BaseException as e:
        watch.failing = True
        msg = str(e).strip() or type(e).__name__
        if not isinstance(e, plain):
            msg = f"{type(e).__name__}: {msg}"
        with contextlib.suppress(Exception):
            watch.client.key_value_set(f"{ERROR_PREFIX}{watch.me}", msg[:4000])
        # every live process's watch acknowledges, a failing one's too
        _wait_for(watch.client, f"{ACK_PREFIX}{watch.me}/", jax.process_count() - 1)
        raise
    finally:
        watch.stopped.set()


def leave(code: int) -> int:
    """End a failed multi-process run now with ``code`` (flushing output): a normal interpreter exit would wait for
    the other, already ended processes at JAX's shutdown barrier. Process 0 hosts the coordination service, so it
    goes last (waiting at most :data:`ACK_TIMEOUT_S`): the service's end would abort the others mid-message.
    Returns ``code`` on one process."""
    if not multi_process():
        return code
    sys.stdout.flush()
    sys.stderr.flush()
    from jax._src import distributed as jdist

    client, me = jdist.global_state.client, jax.process_index()
    if client is not None:
        with contextlib.suppress(Exception):
            client.key_value_set(f"{BYE_PREFIX}{me}", "1")
        if me == 0:
            _wait_for(client, BYE_PREFIX, jax.process_count())
    os._exit(code)
