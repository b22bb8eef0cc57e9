"""Raw frames -> normalized ``favla.types.Observation``: the ONE transform shared by training and the policy runtime.

``ObservationBuilder(model_cfg, norm_stats, tokenizer=None, instruction=None)`` turns raw data into model inputs:

- images: uint8 ``[b, h, w, 3]`` per camera -> resized to ``model_cfg.image_size`` (square; bilinear, aspect ratio
  kept with black padding for non-square inputs, like openpi's ``resize_with_pad``) -> float32 in [-1, 1].
  A camera missing from the input gets a zero image and ``image_masks[cam] = False``.
- state ``[b, 7]`` normalized with ``norm_stats["state"]``.
- ``force_history`` ``[b, tau, 6]``: the per-frame newest valid sample of the last ``tau = force_history_len``
  frames (frame rate), padded at the episode start by repeating the first frame.
- ``force_latest`` ``[b, tau', 6]``: the last ``tau' = force_latest_len`` sensor-rate (200 Hz) samples, across
  frame boundaries, padded at the episode start by repeating the first sample (zeros before any sample arrived).
- both force windows normalized with ``norm_stats["force"]``; the instruction tokenized to ``max_token_len``.

Two forms with identical results (tested):

- random access (training): ``episode_force(lowdim)`` once per episode, then ``force_windows(ep_force, t)`` and
  ``build(images=..., state=..., force_history=..., force_latest=...)`` on stacked samples.
- streaming (policy): ``stream = builder.stream(num_worlds)``; ``obs = stream.push(env_obs)`` per control step with
  ``env_obs = {"images": {cam: u8[B,h,w,3]}, "state": f32[B,7], "force": f32[B,K,6], "force_count": int[B]}``
  (the ``sim_tasks`` observation dict); ``stream.reset(worlds)`` at episode starts (bool mask or None for all).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, Mapping, Sequence

import numpy as np
from jaxtyping import Bool, Float, Int, UInt8
from PIL import Image

from favla.data import force as force_lib
from favla.data import normalize as norm_lib
from favla.data.tokenizer import ByteTokenizer, Tokenizer
from favla.types import Observation


def resize_image(img: UInt8[np.ndarray, "h w 3"], size: int) -> UInt8[np.ndarray, "s s 3"]:
    """Resize to ``size x size`` keeping the aspect ratio (bilinear, black padding); no-op when already square."""
    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    resized = np.asarray(Image.fromarray(np.ascontiguousarray(img)).resize((nw, nh), Image.BILINEAR))
    if (nh, nw) == (size, size):
        return resized
    out = np.zeros((size, size, 3), np.uint8)
    top, left = (size - nh) // 2, (size - nw) // 2
    out[top : top + nh, left : left + nw] = resized
    return out


@dataclasses.dataclass(frozen=True)
class EpisodeForce:
    """Per-episode derived force views (see ``favla.data.force``)."""

    latest: Float[np.ndarray, "T 6"]
    samples: Float[np.ndarray, "N 6"]
    ends: Int[np.ndarray, " T"]


class ObservationBuilder:
    """Builds normalized ``Observation``s from raw frames (see the module docstring).

    Args:
      model_cfg: object with ``camera_names, image_size, state_dim, force_history_len, force_latest_len,
        max_token_len`` (``favla.models.config.ModelConfig``) and optionally ``vocab_size``.
      norm_stats: ``NormStats`` with keys ``state`` and ``force``.
      tokenizer: default ``ByteTokenizer()``.
      instruction: default instruction when a call gives none.
    """

    def __init__(self, model_cfg: Any, norm_stats: norm_lib.NormStats, tokenizer: Tokenizer | None = None,
                 instruction: str | None = None):
        self.cfg = model_cfg
        self.stats = norm_stats
        self.tokenizer = tokenizer if tokenizer is not None else ByteTokenizer()
        self.instruction = instruction
        self.camera_names = tuple(model_cfg.camera_names)
        self.image_size = int(model_cfg.image_size)
        self.tau = int(model_cfg.force_history_len)
        self.tau_latest = int(model_cfg.force_latest_len)
        self.max_token_len = int(model_cfg.max_token_len)
        self.state_dim = int(model_cfg.state_dim)
        vocab = getattr(model_cfg, "vocab_size", None)
        if vocab is not None and self.tokenizer.vocab_size > vocab:
            raise ValueError(
                f"tokenizer vocab_size {self.tokenizer.vocab_size} exceeds model_cfg.vocab_size {vocab}; "
                "use the tokenizer the model was configured for"
            )
        for key in ("state", "force"):
            norm_stats[key]  # noqa: B018 - raises a clear KeyError early
        if norm_stats["state"].mean.shape[0] != self.state_dim:
            raise ValueError(
                f"norm_stats['state'] has {norm_stats['state'].mean.shape[0]} dims, model_cfg.state_dim = {self.state_dim}"
            )
        self._tokens: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    # ----------------------------------------------------------------- pieces
    def tokenize(self, instruction: str | None) -> tuple[Int[np.ndarray, " L"], Bool[np.ndarray, " L"]]:
        text = instruction if instruction is not None else self.instruction
        if text is None:
            raise ValueError("no instruction: pass instruction= to the builder or to this call")
        if text not in self._tokens:
            ids, mask = self.tokenizer.encode(text, self.max_token_len)
            if mask.all() and self.tokenizer.encode(text, self.max_token_len + 1)[1].all():
                # Same truncation in training and at inference, so it is consistent, but the user should know.
                warnings.warn(f"instruction {text!r} is longer than max_token_len={self.max_token_len} tokens and is "
                              "truncated", stacklevel=2)
            self._tokens[text] = (ids, mask)
        return self._tokens[text]

    def process_images(
        self, images: Mapping[str, UInt8[np.ndarray, "b h w 3"]], batch: int
    ) -> tuple[dict[str, Float[np.ndarray, "b s s 3"]], dict[str, Bool[np.ndarray, " b"]]]:
        out, masks = {}, {}
        s = self.image_size
        for cam in self.camera_names:
            if cam not in images or images[cam] is None:
                out[cam] = np.zeros((batch, s, s, 3), np.float32)
                masks[cam] = np.zeros((batch,), bool)
                continue
            x = np.asarray(images[cam])
            if x.ndim != 4 or x.shape[0] != batch or x.shape[-1] != 3 or x.dtype != np.uint8:
                raise ValueError(f"images[{cam!r}]: expected uint8 [{batch}, h, w, 3], got {x.dtype} {list(x.shape)}")
            if x.shape[1:3] != (s, s):
                x = np.stack([resize_image(im, s) for im in x])
            y = np.multiply(x, np.float32(1 / 127.5), dtype=np.float32)  # one float temporary, then in place
            y -= np.float32(1.0)
            out[cam] = y
            masks[cam] = np.ones((batch,), bool)
        return out, masks

    def episode_force(self, force: Float[np.ndarray, "T k 6"], count: Int[np.ndarray, " T"]) -> EpisodeForce:
        """Precompute an episode's per-frame latest sample and its sensor-rate stream."""
        samples, ends = force_lib.flatten_samples(force, count)
        return EpisodeForce(force_lib.per_frame_latest(force, count), samples, ends)

    def force_windows(self, ep: EpisodeForce, t: int) -> tuple[Float[np.ndarray, "tau 6"], Float[np.ndarray, "tl 6"]]:
        """Raw (unnormalized) ``force_history`` and ``force_latest`` at frame ``t``."""
        return (force_lib.history_window(ep.latest, t, self.tau),
                force_lib.latest_window(ep.samples, int(ep.ends[t]), self.tau_latest))

    def build(
        self,
        *,
        images: Mapping[str, UInt8[np.ndarray, "b h w 3"]],
        state: Float[np.ndarray, "b s"],
        force_history: Float[np.ndarray, "b tau 6"],
        force_latest: Float[np.ndarray, "b tl 6"],
        instruction: str | Sequence[str] | None = None,
    ) -> Observation:
        """Assemble a normalized Observation from raw batched arrays (numpy leaves)."""
        state = np.asarray(state, np.float32)
        if state.ndim != 2 or state.shape[1] != self.state_dim:
            raise ValueError(f"state: expected [b, {self.state_dim}], got {list(state.shape)}")
        b = state.shape[0]
        for name, x, n in (("force_history", force_history, self.tau), ("force_latest", force_latest, self.tau_latest)):
            if np.shape(x) != (b, n, 6):
                raise ValueError(f"{name}: expected [{b}, {n}, 6], got {list(np.shape(x))}")
        imgs, masks = self.process_images(images, b)
        if instruction is None or isinstance(instruction, str):
            ids, mask = self.tokenize(instruction)
            ids, mask = np.broadcast_to(ids, (b, ids.shape[0])).copy(), np.broadcast_to(mask, (b, mask.shape[0])).copy()
        else:
            if len(instruction) != b:
                raise ValueError(f"instruction: {len(instruction)} strings for batch size {b}")
            pairs = [self.tokenize(s) for s in instruction]
            ids, mask = np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
        return Observation(
            images=imgs,
            image_masks=masks,
            state=norm_lib.normalize(state, self.stats, "state").astype(np.float32),
            force_history=norm_lib.normalize(np.asarray(force_history, np.float32), self.stats, "force").astype(np.float32),
            force_latest=norm_lib.normalize(np.asarray(force_latest, np.float32), self.stats, "force").astype(np.float32),
            tokenized_prompt=ids.astype(np.int32),
            tokenized_prompt_mask=mask.astype(bool),
        )

    # ----------------------------------------------------------------- forms
    def from_episode(self, images: Mapping[str, UInt8[np.ndarray, "T h w 3"]], state: Float[np.ndarray, "T s"],
                     force: Float[np.ndarray, "T k 6"], count: Int[np.ndarray, " T"], t: Sequence[int] | int,
                     instruction: str | None = None) -> Observation:
        """Random-access form: Observation(s) at frame(s) ``t`` of one episode given as whole arrays."""
        ts = np.atleast_1d(np.asarray(t, np.int64))
        ep = self.episode_force(np.asarray(force), np.asarray(count))
        wins = [self.force_windows(ep, int(i)) for i in ts]
        return self.build(images={c: np.asarray(v)[ts] for c, v in images.items()}, state=np.asarray(state)[ts],
                          force_history=np.stack([w[0] for w in wins]), force_latest=np.stack([w[1] for w in wins]),
                          instruction=instruction)

    def stream(self, num_worlds: int) -> "ObservationStream":
        """Streaming form for the policy runtime (one frame per ``push``, batched over worlds)."""
        return ObservationStream(self, num_worlds)


class ObservationStream:
    """Keeps per-world force buffers so that ``push(frame)`` equals the random-access form at that frame."""

    def __init__(self, builder: ObservationBuilder, num_worlds: int):
        self.builder = builder
        self.num_worlds = int(num_worlds)
        B = self.num_worlds
        self._hist = np.zeros((B, builder.tau, 6), np.float32)  # raw per-frame latest, oldest first
        self._lat = np.zeros((B, builder.tau_latest, 6), np.float32)  # raw sensor-rate samples, oldest first
        self._last = np.zeros((B, 6), np.float32)  # newest sample so far (carried over frames without samples)
        self._started = np.zeros((B,), bool)  # a frame was pushed since reset
        self._has_sample = np.zeros((B,), bool)  # a sample arrived since reset
        self.reset()

    def reset(self, worlds: Bool[np.ndarray, " B"] | None = None) -> None:
        """Start new episodes in ``worlds`` (bool mask; None = all)."""
        m = np.ones((self.num_worlds,), bool) if worlds is None else np.asarray(worlds, bool)
        if m.shape != (self.num_worlds,):
            raise ValueError(f"worlds: expected bool [{self.num_worlds}], got {list(m.shape)}")
        self._hist[m] = 0.0
        self._lat[m] = 0.0
        self._last[m] = 0.0
        self._started[m] = False
        self._has_sample[m] = False

    def _update_forces(self, force: np.ndarray, count: np.ndarray) -> None:
        n_lat = self._lat.shape[1]
        for b in range(self.num_worlds):
            new = force[b, : count[b]]
            if len(new):
                if not self._has_sample[b]:
                    self._lat[b] = new[0]  # pad the start with the first sample (as the random-access form)
                    self._has_sample[b] = True
                self._lat[b] = np.concatenate([self._lat[b], new])[-n_lat:]
                self._last[b] = new[-1]
            if not self._started[b]:
                self._hist[b] = self._last[b]  # pad the episode start with the first frame's value
                self._started[b] = True
            else:
                self._hist[b] = np.concatenate([self._hist[b, 1:], self._last[b][None]])

    def push(self, frame: Mapping[str, Any], instruction: str | None = None) -> Observation:
        """Add one frame for every world and return the Observation at that frame (numpy leaves)."""
        B = self.num_worlds
        for key in ("images", "state", "force", "force_count"):
            if key not in frame:
                raise ValueError(f"frame: missing {key!r}; expected keys images, state, force, force_count")
        force = np.asarray(frame["force"], np.float32)
        count = np.asarray(frame["force_count"]).astype(np.int64).reshape(-1)
        if force.ndim != 3 or force.shape[0] != B or force.shape[2] != 6:
            raise ValueError(f"force: expected [{B}, K, 6], got {list(force.shape)}")
        if count.shape != (B,) or np.any(count < 0) or np.any(count > force.shape[1]):
            raise ValueError(f"force_count: expected int [{B}] in 0..{force.shape[1]}, got {count.tolist()}")
        self._update_forces(force, count)
        return self.builder.build(images=frame["images"], state=np.asarray(frame["state"], np.float32),
                                  force_history=self._hist.copy(), force_latest=self._lat.copy(), instruction=instruction)
