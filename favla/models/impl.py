"""How the model runs, apart from what it is: ``ImplConfig``.

``ModelConfig`` fixes the parameter tree and the function the model computes. ``ImplConfig`` holds the choices that
change only speed, memory or rounding: which attention implementation runs, how much masked padding the inference
calls add, whether the decoder layers are rematerialised in training, and the experimental kernels of
``favla.kernels``. Two ``ImplConfig``s give the same parameter tree and the same outputs up to rounding (the tests
check this), so a checkpoint does not store one: training, the policy runtime and the benchmarks each pass their own
to the model functions (``model.prefill(params, cfg, obs, impl=...)``), and ``ImplConfig()`` is XLA's path everywhere.

Named presets (:data:`PRESETS`): ``xla`` (XLA's ops only) and ``gpu_default`` (the defaults: cuDNN flash attention
where it can run, padding that saves XLA's pad kernels). Each number behind a default is in
``experiments/results/gpu_full.md``; ``docs/performance.md`` tells the story.

Older checkpoints stored these fields inside their model config; :func:`split_fields` separates such a dict into
the two configs' fields (``favla.training.checkpoint.model_config_from_json`` does this on load).
"""

from __future__ import annotations

import dataclasses
from typing import Any

KERNEL_IMPLS = ("xla", "pallas")
"""How ``denoise`` runs a piece that has a Pallas kernel (``suffix_attention``, ``adapter_impl``, ...)."""
ATTENTION_IMPLS = ("xla", "cudnn", "auto")
"""How the full-sequence attentions run (``vision_attention``, ``prefix_attention``, ``train_attention``): XLA's
einsums, ``jax.nn.dot_product_attention``'s cuDNN flash attention (one fused kernel, forward and backward; CUDA
only), or ``auto``: cuDNN where it can run these shapes (a CUDA device, bf16/fp16, a head size cuDNN supports),
XLA's einsums elsewhere (``transformer.attention``)."""
DEFAULT_STEP_KERNEL = "32:256:32:16:8:3:0:4:1:16"
"""``expert_step_kernel``'s default blocks: the fastest measured at full size on an H200
(``experiments/results/gpu_full.md``, "the step kernel's phases timed apart")."""


@dataclasses.dataclass(frozen=True)
class ImplConfig:
    """Implementation choices of the model functions. Hashable: pass as a static jit argument (``impl=``)."""

    # --- attention over whole sequences (ATTENTION_IMPLS). SigLIP's in prefill and training, the prefix's joint
    # attention in prefill, the prefix + suffix joint attention in training. cuDNN is faster for SigLIP and training,
    # slower for the 565-token prefix at batch 1 (experiments/results/gpu_full.md).
    vision_attention: str = "auto"
    prefix_attention: str = "xla"
    train_attention: str = "auto"
    # --- masked padding (masked tokens change no output; 1 = off). prefill: the prefix up to a multiple of this
    # (XLA's bf16 GEMMs otherwise pad it themselves, in separate kernels). denoise, after the first Euler step: the
    # cached keys so that they and the action tokens make a multiple of this (likewise for the attention GEMMs).
    prefill_token_multiple: int = 8
    suffix_key_multiple: int = 128
    # denoise: the suffix's context tokens (state, [TA-VLA token]) do not attend to the action tokens, so their keys
    # and values are the same at every Euler step; take them from the first step and run only the H action tokens
    # after it (exact up to rounding; False recomputes them at every step, as training's layout does).
    cache_context_tokens: bool = True
    # training: rematerialise the decoder layers in the backward pass (less memory, one more forward).
    remat: bool = True
    # --- experimental Pallas kernels (favla.kernels, off by default; see favla/kernels/README.md) ---
    # the action tokens' attention over the prefix KV cache: key splits, keys per block, Triton warps, query heads of
    # one kv group per program
    suffix_attention: str = "xla"
    suffix_attention_splits: int = 1
    suffix_attention_block_k: int = 64
    suffix_attention_warps: int = 4
    suffix_attention_heads: int = 1
    # the force adapter's update: output columns per program, Triton warps
    adapter_impl: str = "xla"
    adapter_block_d: int = 128
    adapter_warps: int = 4
    # the expert's four weight products of the later Euler steps, each with its tile "BM:BN:BK:SPLIT:WARPS:STAGES"
    # ("" = expert_kernels.DEFAULT_TILES, "xla" = that product stays XLA's); needs the fused inference layout
    expert_matmul: str = "xla"
    expert_qkv_tile: str = ""
    expert_out_tile: str = ""
    expert_gate_tile: str = ""
    expert_down_tile: str = ""
    # every expert layer of an Euler step as one persistent kernel, with its blocks
    # "BN:BK:ABK:SPLITS:WARPS:STAGES:PROGRAMS[:SPLITK[:NK[:QBN]]]" ("" = StepKernel's field defaults)
    expert_step: str = "xla"
    expert_step_kernel: str = DEFAULT_STEP_KERNEL

    def __post_init__(self) -> None:
        for name in ("suffix_attention", "adapter_impl", "expert_matmul", "expert_step"):
            if getattr(self, name) not in KERNEL_IMPLS:
                raise ValueError(f"{name}: expected one of {KERNEL_IMPLS}, got {getattr(self, name)!r}")
        for name in ("vision_attention", "prefix_attention", "train_attention"):
            if getattr(self, name) not in ATTENTION_IMPLS:
                raise ValueError(f"{name}: expected one of {ATTENTION_IMPLS}, got {getattr(self, name)!r}")
        if any(getattr(self, f"expert_{k}_tile") for k in ("qkv", "out", "gate", "down")):
            self.expert_tiles  # noqa: B018 -- a malformed tile fails here, naming its field
        if self.expert_step_kernel != DEFAULT_STEP_KERNEL:
            self.expert_step_kernel_spec  # noqa: B018 -- likewise the step kernel's blocks
        if self.suffix_attention_splits < 1:
            raise ValueError(f"suffix_attention_splits: expected >= 1, got {self.suffix_attention_splits}")
        for name in ("suffix_attention_block_k", "adapter_block_d", "suffix_attention_warps", "adapter_warps",
                     "suffix_attention_heads"):
            v, least = getattr(self, name), (1 if name.endswith(("warps", "heads")) else 16)
            if not (isinstance(v, int) and v >= least and v & (v - 1) == 0):
                raise ValueError(f"{name}: expected a power of two >= {least}, got {v!r}")
        for name in ("suffix_key_multiple", "prefill_token_multiple"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name}: expected an integer >= 1, got {getattr(self, name)!r}")

    def check(self, cfg: Any) -> ImplConfig:
        """``self``, after the checks that need the model (``cfg``: a ``ModelConfig``)."""
        group = cfg.expert.num_heads // cfg.expert.num_kv_heads
        if group % self.suffix_attention_heads:
            raise ValueError(f"suffix_attention_heads: {self.suffix_attention_heads} must divide the expert's {group} "
                             "query heads per kv head")
        return self

    @property
    def expert_tiles(self) -> dict:
        """Each expert product's ``favla.kernels.expert_kernels.Tile`` (``expert_<kind>_tile``, or the default)."""
        from favla.kernels import expert_kernels

        tiles = {}
        for kind in expert_kernels.KINDS:
            spec = getattr(self, f"expert_{kind}_tile")
            try:
                tiles[kind] = expert_kernels.Tile.parse(spec) if spec else expert_kernels.DEFAULT_TILES[kind]
            except ValueError as e:
                raise ValueError(f"expert_{kind}_tile: {e}") from None
        return tiles

    @property
    def expert_step_kernel_spec(self):
        """``expert_step_kernel`` as a ``favla.kernels.expert_step.StepKernel``."""
        from favla.kernels import expert_step

        try:
            return expert_step.StepKernel.parse(self.expert_step_kernel)
        except ValueError as e:
            raise ValueError(f"expert_step_kernel: {e}") from None

    def prefill_len(self, cfg: Any) -> int:
        """Prefill's sequence for the model ``cfg``: ``cfg.prefix_len`` padded with masked tokens to a multiple of
        ``prefill_token_multiple`` (the length of the KV cache)."""
        return -(-cfg.prefix_len // self.prefill_token_multiple) * self.prefill_token_multiple


FIELDS = frozenset(f.name for f in dataclasses.fields(ImplConfig))

PRESETS: dict[str, ImplConfig] = {
    "gpu_default": ImplConfig(),
    "xla": ImplConfig(vision_attention="xla", train_attention="xla"),
}
"""Named implementation presets: ``gpu_default`` is ``ImplConfig()``; ``xla`` runs XLA's ops everywhere."""


def split_fields(fields: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(model fields, ImplConfig fields)`` of a dict that may hold both (an override list, or a model config
    stored by an older checkpoint)."""
    return ({k: v for k, v in fields.items() if k not in FIELDS}, {k: v for k, v in fields.items() if k in FIELDS})


def get_impl_config(preset: str = "gpu_default", **overrides: Any) -> ImplConfig:
    """The preset ``preset`` (:data:`PRESETS`) with field overrides."""
    if preset not in PRESETS:
        raise ValueError(f"ImplConfig preset {preset!r}: expected one of {sorted(PRESETS)}")
    unknown = sorted(set(overrides) - FIELDS)
    if unknown:
        raise ValueError(f"unknown ImplConfig fields: {unknown}")
    return dataclasses.replace(PRESETS[preset], **overrides)
