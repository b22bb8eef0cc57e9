"""Deterministic, prefetching training loader yielding ``favla.types.Batch``.

Order: every frame of every (selected) episode is one sample. Epoch ``e`` visits the frames in the permutation
``default_rng([seed, e]).permutation(num_frames)``; step ``s`` takes the ``batch_size`` consecutive positions
``s*B .. s*B+B-1`` of that endless sequence (epochs wrap seamlessly). Hence ``loader.batch(step)`` is a pure
function of ``(dataset, seed, step)`` and ``loader.iterate(start_step=k)`` yields exactly the batches an
uninterrupted run yields from step ``k`` on (resume).

Per sample ``(episode, t)``: ``Observation`` at ``t`` (``favla.data.transforms``), action chunk
``actions[t : t+H]`` normalized (past the episode end the last action is repeated and ``action_mask`` is False),
``variance_target`` = the stored force-variance label at ``t`` (``favla.data.labels``), ``future_force`` = per-frame
force at ``t .. t+H-1`` normalized with the force stats (same mask; TA-VLA's target).

Prefetch: ``iterate`` runs ``batch(step)`` for the next ``prefetch`` steps in ``num_workers`` background threads
(PNG decoding and numpy release the GIL) and yields them in order, so host work overlaps the accelerator step.
``put_fn`` (e.g. ``lambda b: jax.device_put(b, sharding)``) runs in the background too.
Augmentation is not applied here: call ``favla.data.augment.augment_batch`` inside the jitted train step.
"""

from __future__ import annotations

import concurrent.futures
import threading
from typing import Any, Callable, Iterator

import numpy as np

from favla.data import labels as labels_lib
from favla.data import normalize as norm_lib
from favla.data.lerobot import DatasetError, LeRobotDataset
from favla.data.tokenizer import Tokenizer
from favla.data.transforms import EpisodeForce, ObservationBuilder
from favla.types import Batch


class DataLoader:
    """See the module docstring.

    Args:
      dataset: a ``LeRobotDataset``.
      model_cfg: model config (camera_names, image_size, state_dim, action_dim, action_horizon, force windows...).
      norm_stats: ``NormStats`` with ``state``, ``actions``, ``force``.
      batch_size, seed: the order is a pure function of these and the step.
      label_config: force-variance label settings (labels loaded from / stored to the dataset's meta dir); None =
        the defaults with window W = ``model_cfg.action_horizon`` (the paper's W = H, what training uses unless a
        config sets ``label_*``).
      tokenizer: default ``ByteTokenizer``.
      prefetch: batches computed ahead in ``iterate``; num_workers: background threads.
      put_fn: applied to each batch in the background (device transfer / sharding).
      episodes: restrict sampling to these episodes (positions in ``dataset.episodes``; e.g. a train/val split);
        None = all. The order is then a permutation of those episodes' frames.
    """

    def __init__(self, dataset: LeRobotDataset, model_cfg: Any, norm_stats: norm_lib.NormStats, batch_size: int,
                 seed: int = 0, *, label_config: labels_lib.LabelConfig | None = None,
                 tokenizer: Tokenizer | None = None, prefetch: int = 4, num_workers: int = 2,
                 put_fn: Callable[[Batch], Any] | None = None, episodes: Any = None):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.dataset = dataset
        self.cfg = model_cfg
        self.stats = norm_stats
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.horizon = int(model_cfg.action_horizon)
        self.prefetch = max(1, int(prefetch))
        self.num_workers = max(1, int(num_workers))
        self.put_fn = put_fn
        missing = [c for c in model_cfg.camera_names if c not in dataset.camera_names]
        if missing:
            raise DatasetError(
                f"{dataset.root}: model cameras {missing} not in the dataset's cameras {list(dataset.camera_names)} "
                "(map them with DatasetKeys(images=...))"
            )
        if dataset.state_dim != model_cfg.state_dim:
            raise DatasetError(f"{dataset.info_path}: state dim {dataset.state_dim}, model_cfg.state_dim = {model_cfg.state_dim}")
        if dataset.action_dim != model_cfg.action_dim:
            raise DatasetError(
                f"{dataset.info_path}: action dim {dataset.action_dim}, model_cfg.action_dim = {model_cfg.action_dim}"
            )
        self.builder = ObservationBuilder(model_cfg, norm_stats, tokenizer)
        if label_config is None:
            label_config = labels_lib.LabelConfig(window=self.horizon)
        self.labels = labels_lib.load_or_compute_labels(dataset, label_config)
        self._ep_force: list[EpisodeForce] = []
        for ep in range(dataset.num_episodes):
            ld = dataset.lowdim(ep)
            self._ep_force.append(self.builder.episode_force(ld.force, ld.force_count))
        self._instructions = [dataset.instruction(ep) for ep in range(dataset.num_episodes)]
        eps = np.arange(dataset.num_episodes) if episodes is None else np.asarray(sorted(set(int(e) for e in episodes)))
        if eps.size == 0 or eps.min() < 0 or eps.max() >= dataset.num_episodes:
            raise ValueError(f"episodes: expected a non-empty subset of 0..{dataset.num_episodes - 1}, got {episodes}")
        self.episodes = eps
        # Global frame indices this loader samples from (all frames of the selected episodes).
        self._frames = np.concatenate([dataset.episode_starts[e] + np.arange(dataset.episode_lengths[e]) for e in eps])
        self._perms: dict[int, np.ndarray] = {}
        self._perm_lock = threading.Lock()

    def __len__(self) -> int:
        """Steps per epoch (rounded down)."""
        return len(self._frames) // self.batch_size

    def _perm(self, epoch: int) -> np.ndarray:
        with self._perm_lock:
            p = self._perms.get(epoch)
            if p is None:
                p = self._frames[np.random.default_rng([self.seed, epoch]).permutation(len(self._frames))]
                if len(self._perms) > 4:  # only the current and next epochs are ever needed
                    self._perms.pop(min(self._perms))
                self._perms[epoch] = p
            return p

    def indices(self, step: int) -> list[tuple[int, int]]:
        """``(episode, frame)`` pairs of batch ``step``."""
        N = len(self._frames)
        pos = np.arange(step * self.batch_size, (step + 1) * self.batch_size, dtype=np.int64)
        out = []
        for p in pos:
            g = int(self._perm(int(p // N))[p % N])
            out.append(self.dataset.locate(g))
        return out

    def sample_batch(self, pairs: list[tuple[int, int]]) -> Batch:
        """Build the batch for explicit ``(episode, frame)`` pairs (numpy leaves)."""
        ds, H = self.dataset, self.horizon
        imgs: dict[str, list[np.ndarray]] = {c: [] for c in self.cfg.camera_names}
        state, hist, lat, acts, masks, var, fut, instr = [], [], [], [], [], [], [], []
        for ep, t in pairs:
            ld = ds.lowdim(ep)
            for c in imgs:
                imgs[c].append(ds.image(ep, c, t))
            state.append(ld.state[t])
            h, l = self.builder.force_windows(self._ep_force[ep], t)
            hist.append(h)
            lat.append(l)
            idx = np.arange(t, t + H)
            acts.append(ld.actions[np.minimum(idx, ld.length - 1)])
            masks.append(idx < ld.length)
            var.append(self.labels.variance_target[ep][t])
            fut.append(labels_lib.future_force_chunk(self._ep_force[ep].latest, t, H)[0])
            instr.append(self._instructions[ep])
        obs = self.builder.build(images={c: np.stack(v) for c, v in imgs.items()}, state=np.stack(state),
                                 force_history=np.stack(hist), force_latest=np.stack(lat), instruction=instr)
        return Batch(
            obs=obs,
            actions=norm_lib.normalize(np.stack(acts), self.stats, "actions").astype(np.float32),
            action_mask=np.stack(masks),
            variance_target=np.asarray(var, np.float32),
            future_force=norm_lib.normalize(np.stack(fut), self.stats, "force").astype(np.float32),
        )

    def batch(self, step: int) -> Batch:
        """Batch number ``step`` (pure function of dataset, seed, batch size and step)."""
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        return self.sample_batch(self.indices(step))

    def iterate(self, start_step: int = 0, num_steps: int | None = None) -> Iterator[tuple[int, Any]]:
        """Yield ``(step, batch)`` from ``start_step`` (endless unless ``num_steps``), prefetched in threads."""
        stop = None if num_steps is None else start_step + num_steps

        def make(step: int):
            b = self.batch(step)
            return self.put_fn(b) if self.put_fn is not None else b

        pool = concurrent.futures.ThreadPoolExecutor(self.num_workers, thread_name_prefix="favla-loader")
        pending: dict[int, concurrent.futures.Future] = {}
        nxt = start_step
        try:
            step = start_step
            while stop is None or step < stop:
                while len(pending) < self.prefetch and (stop is None or nxt < stop):
                    pending[nxt] = pool.submit(make, nxt)
                    nxt += 1
                yield step, pending.pop(step).result()
                step += 1
        finally:
            for f in pending.values():
                f.cancel()
            pool.shutdown(wait=True, cancel_futures=True)

    def __iter__(self) -> Iterator[Any]:
        for _, b in self.iterate(0):
            yield b
