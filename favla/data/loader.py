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

Delayed prefix (``prefix_delay = D > 0``): sample ``i`` of step ``s`` also draws a delay
``d ~ U{0..D}`` (or, with ``prefix_delay_p0 = p``, d = 0 with probability p and else ``U{1..D}``) from
``default_rng([seed, s, PREFIX_DELAY_STREAM])`` and the prefix frame ``t' = max(t - d, 0)`` (clamped
at the episode start). ``Batch.obs`` is then the observation at ``t'`` (images, instruction, force history: what
the VLM reads) and ``Batch.expert_obs`` the one at ``t`` (state, latest-force window: what the action expert
reads); the action chunk and ``future_force`` start at ``t``, the variance target is the label at ``t'`` (the
slow branch predicts from its own frame), ``Batch.prefix_delay`` is ``t - t'`` (what a model with
``prefix_age_embedding`` is told). This is the runtime's pairing for an AE call ``d`` steps into a visual
cycle; with ``D = C - 1`` every call of a cycle of ``C`` steps is in the training distribution.

Several processes (multi-host training): ``rows=(start, stop)`` makes ``batch(step)`` build only those rows of the
global batch of ``step`` (its positions ``s*B+start .. s*B+stop-1`` and the same rows of the delay draws), so the
processes' shares of every step concatenate to exactly the batch one process would build.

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

PREFIX_DELAY_STREAM = 0x5EED_DE1A  # third seed word of the prefix-delay draws (independent of the frame order)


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
      prefix_delay: D, the largest prefix delay in frames (module docstring); 0 = prefix and expert inputs from
        the same frame, ``Batch.expert_obs`` None.
      prefix_delay_p0: the probability of d = 0 (the rest spread equally over 1..D); None = ``U{0..D}``.
      rows: ``(start, stop)``, the rows of every global batch of ``batch_size`` this loader builds (a process's
        share, ``favla.training.sharding.process_rows``); None = all.
    """

    def __init__(self, dataset: LeRobotDataset, model_cfg: Any, norm_stats: norm_lib.NormStats, batch_size: int,
                 seed: int = 0, *, label_config: labels_lib.LabelConfig | None = None,
                 tokenizer: Tokenizer | None = None, prefetch: int = 4, num_workers: int = 2,
                 put_fn: Callable[[Batch], Any] | None = None, episodes: Any = None, prefix_delay: int = 0,
                 prefix_delay_p0: float | None = None, rows: tuple[int, int] | None = None):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        start, stop = (0, batch_size) if rows is None else (int(rows[0]), int(rows[1]))
        if not 0 <= start < stop <= batch_size:
            raise ValueError(f"rows: expected 0 <= start < stop <= batch_size ({batch_size}), got {rows!r}")
        self.rows = (start, stop)
        if not isinstance(prefix_delay, (int, np.integer)) or isinstance(prefix_delay, bool) or prefix_delay < 0:
            raise ValueError(f"prefix_delay: expected an integer >= 0 (frames), got {prefix_delay!r}")
        self.prefix_delay = int(prefix_delay)
        if prefix_delay_p0 is not None and not 0.0 <= float(prefix_delay_p0) <= 1.0:
            raise ValueError(f"prefix_delay_p0: expected a probability in [0, 1] or None, got {prefix_delay_p0!r}")
        self.prefix_delay_p0 = None if prefix_delay_p0 is None else float(prefix_delay_p0)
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
                f"(map them with --keys '{{\"images\": {{\"{missing[0]}\": \"COLUMN\", ...}}}}', or set the model's "
                f"cameras with --model-overrides camera_names='{tuple(dataset.camera_names)!r}')"
            )
        keys = dataset.keys
        if dataset.state_dim != model_cfg.state_dim:
            raise DatasetError(f"{dataset.info_path}: state {keys.state!r} has {dataset.state_dim} dims, the model's "
                               f"state_dim is {model_cfg.state_dim}; select {model_cfg.state_dim} with --keys "
                               f"'{{\"state\": \"COLUMN[0:{model_cfg.state_dim}]\"}}' or set --model-overrides "
                               f"state_dim={dataset.state_dim}")
        if dataset.action_dim != model_cfg.action_dim:
            raise DatasetError(f"{dataset.info_path}: action {keys.action!r} has {dataset.action_dim} dims, the "
                               f"model's action_dim is {model_cfg.action_dim}; select {model_cfg.action_dim} with "
                               f"--keys '{{\"action\": \"COLUMN[0:{model_cfg.action_dim}]\"}}' or set "
                               f"--model-overrides action_dim={dataset.action_dim}")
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
        """``(episode, frame)`` pairs of batch ``step`` (its ``rows``)."""
        N = len(self._frames)
        start, stop = self.rows
        pos = np.arange(step * self.batch_size + start, step * self.batch_size + stop, dtype=np.int64)
        out = []
        for p in pos:
            g = int(self._perm(int(p // N))[p % N])
            out.append(self.dataset.locate(g))
        return out

    def delays(self, step: int) -> np.ndarray:
        """int ``[rows]``: the prefix delay of each sample of batch ``step`` (its ``rows``; zeros when
        ``prefix_delay`` is 0)."""
        start, stop = self.rows
        if self.prefix_delay == 0:
            return np.zeros(stop - start, np.int64)
        rng = np.random.default_rng([self.seed, int(step), PREFIX_DELAY_STREAM])
        if self.prefix_delay_p0 is None:
            return rng.integers(0, self.prefix_delay + 1, size=self.batch_size)[start:stop]
        fresh = rng.random(self.batch_size) < self.prefix_delay_p0
        stale = rng.integers(1, self.prefix_delay + 1, size=self.batch_size)
        return np.where(fresh, 0, stale)[start:stop]

    def sample_batch(self, pairs: list[tuple[int, int]], delays: Any = None) -> Batch:
        """Build the batch for explicit ``(episode, frame)`` pairs (numpy leaves); ``delays`` (int per pair, or None
        for none) moves each pair's prefix ``d`` frames back (clamped at the episode start) and adds
        ``Batch.expert_obs``."""
        ds, H = self.dataset, self.horizon
        delayed = delays is not None
        d_all = np.zeros(len(pairs), np.int64) if delays is None else np.asarray(delays, np.int64).reshape(-1)
        if d_all.shape != (len(pairs),) or np.any(d_all < 0):
            raise ValueError(f"delays: expected {len(pairs)} integers >= 0, got {delays!r}")
        imgs: dict[str, list[np.ndarray]] = {c: [] for c in self.cfg.camera_names}
        state, hist, lat, acts, masks, var, fut, instr = [], [], [], [], [], [], [], []
        e_hist = []  # the expert frame's force history (TA-VLA's suffix token reads it)
        ages = []  # t - t': the delay after the clamp at the episode start (Batch.prefix_delay)
        for (ep, t), d in zip(pairs, d_all):
            ld = ds.lowdim(ep)
            tp = max(int(t) - int(d), 0)  # the prefix frame
            ages.append(int(t) - tp)
            for c in imgs:
                imgs[c].append(ds.image(ep, c, tp))
            state.append(ld.state[t])
            h, l = self.builder.force_windows(self._ep_force[ep], t)
            hp = self.builder.force_windows(self._ep_force[ep], tp)[0] if tp != t else h
            hist.append(hp)
            e_hist.append(h)
            lat.append(l)
            idx = np.arange(t, t + H)
            acts.append(ld.actions[np.minimum(idx, ld.length - 1)])
            masks.append(idx < ld.length)
            var.append(self.labels.variance_target[ep][tp])
            fut.append(labels_lib.future_force_chunk(self._ep_force[ep].latest, t, H)[0])
            instr.append(self._instructions[ep])
        obs = self.builder.build(images={c: np.stack(v) for c, v in imgs.items()}, state=np.stack(state),
                                 force_history=np.stack(hist), force_latest=np.stack(lat), instruction=instr)
        expert_obs = None
        if delayed:
            # the VLM fields of obs stay the prefix frame's; the expert reads state and force of frame t
            expert_obs = obs.replace(images={}, image_masks={}, force_history=norm_lib.normalize(
                np.stack(e_hist).astype(np.float32), self.stats, "force").astype(np.float32))
        return Batch(
            obs=obs,
            actions=norm_lib.normalize(np.stack(acts), self.stats, "actions").astype(np.float32),
            action_mask=np.stack(masks),
            variance_target=np.asarray(var, np.float32),
            future_force=norm_lib.normalize(np.stack(fut), self.stats, "force").astype(np.float32),
            expert_obs=expert_obs,
            prefix_delay=np.asarray(ages, np.int32) if delayed else None,
        )

    def batch(self, step: int) -> Batch:
        """Batch number ``step`` (pure function of dataset, seed, batch size and step)."""
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        return self.sample_batch(self.indices(step), self.delays(step) if self.prefix_delay else None)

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
