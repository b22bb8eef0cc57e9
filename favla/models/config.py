"""Model configuration: one frozen dataclass per model, named ``<variant>_<size>``.

Variants (all share one implementation; flags select the paper's components):

- ``favla``: TCN force-history tokens + a learnable variance query token in the slow VLM prefix, force adapter
  (cross-attention to the latest force window) in the action expert, force variance head.
- ``favla_adapter_only``: the ablation "+ Force-Injected AE" (prefix force tokens + adapter, no variance head).
- ``pi0``: pi0 as published (no force anywhere).
- ``pi0_force``: TCN force-history tokens concatenated into the prefix; no adapter, no variance head.
- ``ta_vla``: one force-history token (flattened history -> Linear -> swish -> Linear) before the state token in the
  action expert, and joint flow-matching prediction of the future force chunk (loss weight ``force_loss_weight``).
- ``forcevla``: one force token (Linear 6 -> VLM width of the latest frame-rate reading) appended to the VLM's final
  prefix states, then one transformer block + a 4-expert top-1 MoE; its last H outputs are projected to the expert
  width and added to the action expert's outputs before ``action_out_proj`` at every denoising step.

Sizes: ``full`` (pi0 sizes: SigLIP So400m/14 @ 224, Gemma-2B, Gemma-300M, d_f = 1024), ``small`` (a few tens of M
parameters, 96 px images, for one-GPU sim experiments) and ``tiny`` (well under 1M parameters, for CPU tests).

``get_model_config("favla_small", dtype="bfloat16")`` returns a config with dataclass-field overrides applied.
Nested sub-configs can be overridden with a dict, e.g. ``vlm={"depth": 4}``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

VARIANTS = ("favla", "favla_adapter_only", "pi0", "pi0_force", "ta_vla", "forcevla")
SIZES = ("full", "small", "tiny")
DTYPES = ("float32", "bfloat16")
KERNEL_IMPLS = ("xla", "pallas")
"""How ``denoise`` runs a piece that has a Pallas kernel (``suffix_attention``, ``adapter_impl``)."""
ATTENTION_IMPLS = ("xla", "cudnn", "auto")
"""How the full-sequence attentions run (``vision_attention``, ``prefix_attention``, ``train_attention``): XLA's
einsums, ``jax.nn.dot_product_attention``'s cuDNN flash attention (one fused kernel, forward and backward; CUDA
only), or ``auto``: cuDNN where it can run these shapes (a CUDA device, bf16/fp16, a head size cuDNN supports),
XLA's einsums elsewhere (``transformer.attention``)."""


@dataclasses.dataclass(frozen=True)
class VisionConfig:
    """SigLIP-style ViT: patch embedding, learned position embedding, pre-norm blocks, final norm, projection."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    patch_size: int


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    """One Gemma-style decoder "expert" (width, depth, GeGLU MLP, grouped-query attention)."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int


@dataclasses.dataclass(frozen=True)
class ForceConfig:
    """TCN force tokenizer (paper: 1x1 conv to d_f, residual causal dilated blocks, downsample to N_f tokens)."""

    d_f: int
    num_tokens: int = 4  # N_f
    kernel_size: int = 3
    dilations: tuple[int, ...] = (1, 2, 4, 8)
    dropout: float = 0.1


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
    """LoRA ranks/alphas for the VLM (expert 0) and the action expert (expert 1)."""

    vlm_rank: int = 16
    vlm_alpha: float = 16.0
    expert_rank: int = 32
    expert_alpha: float = 32.0


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes the model's shapes and behaviour. Hashable: pass as a static jit argument."""

    variant: str
    size: str
    vision: VisionConfig
    vlm: GemmaConfig
    expert: GemmaConfig
    force: ForceConfig
    camera_names: tuple[str, ...] = ("head", "wrist")
    image_size: int = 224
    max_token_len: int = 48
    vocab_size: int = 257152
    action_horizon: int = 32
    action_dim: int = 7
    state_dim: int = 7
    force_dim: int = 6
    padded_action_dim: int = 32
    force_history_len: int = 10
    force_latest_len: int = 10
    num_denoise_steps: int = 10
    variance_loss_weight: float = 0.1
    force_loss_weight: float = 0.1
    # Variance head: MLP on the variance token's final VLM states (see favla.models.heads for the 6144 decision).
    variance_hidden: tuple[int, ...] = (256, 128)
    variance_readout_layers: int = 3
    variance_dropout: float = 0.1
    # Which action-expert layers get a force adapter (None = all layers).
    adapter_layers: tuple[int, ...] | None = None
    # ForceVLA fusion block.
    forcevla_mlp_dim: int = 4096
    forcevla_num_experts: int = 4
    # TA-VLA force-history token MLP hidden width (None = expert width).
    ta_hidden: int | None = None
    # Noise on the zero padding channels of the action vector during training (openpi does this; off by default so that
    # a caller-supplied [b, H, action_dim] noise at inference matches what the model saw in training).
    noise_on_padding: bool = False
    dtype: str = "float32"  # compute dtype
    param_dtype: str = "float32"  # storage dtype of init_params
    remat: bool = True  # rematerialise decoder layers in the backward pass
    # denoise: the suffix's context tokens (state, [TA-VLA token]) do not attend to the action tokens, so their keys
    # and values are the same at every Euler step; take them from the first step and run only the H action tokens
    # after it (exact up to rounding; False recomputes them at every step, as training's layout does).
    cache_context_tokens: bool = True
    # denoise: attention of the action tokens over the prefix KV cache as XLA's ops ("xla") or one Pallas kernel
    # per layer-step ("pallas", favla.kernels.cached_attention; interpreted off CUDA), with its key splits.
    suffix_attention: str = "xla"
    suffix_attention_splits: int = 1
    # the kernel's keys per block and Triton warps (`python -m favla.kernels.bench` sweeps them on a GPU)
    suffix_attention_block_k: int = 64
    suffix_attention_warps: int = 4
    suffix_attention_heads: int = 1  # query heads of one kv group per program
    # denoise with XLA's attention: after the first Euler step the cached keys (prefix + context tokens) are padded
    # with masked zero keys so that they and the action tokens' keys make a multiple of this. Session 27's H100 HLO
    # (experiments/results/gpu_2026-12-21_s27_call8): XLA splits the probs x V product's key axis 8 ways and pads
    # 600 keys (566 + 2 + 32, the multiple 8 of sessions 10-26) to 640 with two pad kernels per layer-step (3.5 us,
    # ~0.55 ms per call); 640 keys from the start need neither. Masked keys change no output; 1 = off.
    suffix_key_multiple: int = 128
    # prefill: masked zero tokens appended to the prefix up to a multiple of this. At batch 1 the prefix's 565 tokens
    # are the rows (and keys) of every VLM GEMM, and XLA pads them to 568 for cuBLAS' bf16 GEMMs with five pad
    # kernels per layer (the GeGLU output alone 18 us; session 27's prefill HLO, experiments/results/
    # gpu_2026-12-21_s27_call8). Masked tokens change no output; training's sequence is left as it is.
    prefill_token_multiple: int = 8
    # denoise: the force adapter's update (query norm, both folded products, softmax, residual add) as XLA's ops or
    # one Pallas kernel per layer-step ("pallas", favla.kernels.adapter_kernel), where every expert layer is adapted;
    # its output columns per program and Triton warps.
    adapter_impl: str = "xla"
    adapter_block_d: int = 128
    adapter_warps: int = 4
    # denoise, after the first Euler step: the action expert's four weight products per layer (RMSNorm + Q/K/V +
    # RoPE, attention output + residual, RMSNorm + GeGLU, down projection + residual) as XLA's ops or as one
    # Pallas kernel each ("pallas", favla.kernels.expert_kernels; needs the fused inference layout), with each
    # product's tile "BM:BN:BK:SPLIT:WARPS:STAGES" ("" = expert_kernels.DEFAULT_TILES, "xla" = that product stays
    # XLA's ops). Off by default: on an H200 at favla_full, batch 1, the kernels take denoise 10.63 -> 10.97 ms (qkv,
    # out, down) and 10.89 -> 10.86 (out, down); session 28, experiments/results/gpu_full.md.
    expert_matmul: str = "xla"
    expert_qkv_tile: str = ""
    expert_out_tile: str = ""
    expert_gate_tile: str = ""
    expert_down_tile: str = ""
    # denoise, every Euler step: every action-expert layer (norms, Q/K/V + RoPE, the attention over the cached
    # keys, output, force adapter, GeGLU, down) as XLA's ops or as ONE persistent Pallas kernel per Euler step
    # ("pallas", favla.kernels.expert_step: resident programs meeting at grid barriers between the phases; needs
    # prepared params), with its blocks "BN:BK:ABK:SPLITS:WARPS:STAGES:PROGRAMS[:SPLITK[:NK[:QBN]]]" ("" =
    # StepKernel's field defaults). The default blocks are session 32's fastest at full size (H200: one later Euler
    # step 989-990 us against XLA's layers at 924-1000 us; denoise 12.35 against 11.88 ms, so "xla" stays).
    expert_step: str = "xla"
    expert_step_kernel: str = "32:256:32:16:8:3:0:4:1:16"
    # The attentions over whole sequences (ATTENTION_IMPLS): the SigLIP encoder's (prefill and training), the joint
    # prefix attention of prefill, and the joint prefix + suffix attention of training. H100, full size, session 27
    # (experiments/results/gpu_2026-12-21_s27_call1/): SigLIP's attention as one cuDNN kernel, in place of two GEMMs,
    # a softmax and four head-major transposes, takes prefill 8.16 -> 7.97 ms; the 565-token prefix attention
    # (head size 256) is slower in cuDNN at batch 1 (7.97 -> 8.94 ms), so prefill keeps XLA's; LoRA training at
    # batch 16 with both in cuDNN: 49.2 -> 52.4 samples/s (no float32 logits stored for the backward pass).
    vision_attention: str = "auto"
    prefix_attention: str = "xla"
    train_attention: str = "auto"
    lora: LoRAConfig | None = None
    # Variant flags (set from ``variant`` by get_model_config; overridable for experiments).
    use_prefix_force: bool = True
    use_force_adapter: bool = True
    use_variance_head: bool = True
    use_ta_force_token: bool = False
    predict_future_force: bool = False
    use_forcevla: bool = False

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant: expected one of {VARIANTS}, got {self.variant!r}")
        if self.dtype not in DTYPES or self.param_dtype not in DTYPES:
            raise ValueError(f"dtype/param_dtype: expected one of {DTYPES}, got {self.dtype!r}/{self.param_dtype!r}")
        if self.vlm.depth != self.expert.depth:
            raise ValueError("vlm.depth and expert.depth must match (the experts share every attention layer)")
        if (self.vlm.num_heads, self.vlm.num_kv_heads, self.vlm.head_dim) != (
            self.expert.num_heads,
            self.expert.num_kv_heads,
            self.expert.head_dim,
        ):
            raise ValueError("vlm and expert must share num_heads/num_kv_heads/head_dim (one joint attention)")
        if self.vlm.num_heads % self.vlm.num_kv_heads:
            raise ValueError("num_heads must be a multiple of num_kv_heads")
        if self.image_size % self.vision.patch_size:
            raise ValueError(f"image_size {self.image_size} must be a multiple of patch_size {self.vision.patch_size}")
        if self.padded_action_dim < max(self.action_dim, self.state_dim):
            raise ValueError("padded_action_dim must be >= action_dim and state_dim")
        if self.adapter_layers is not None and any(not 0 <= i < self.expert.depth for i in self.adapter_layers):
            raise ValueError(f"adapter_layers: indices must lie in [0, {self.expert.depth})")
        for name in ("suffix_attention", "adapter_impl", "expert_matmul", "expert_step"):
            if getattr(self, name) not in KERNEL_IMPLS:
                raise ValueError(f"{name}: expected one of {KERNEL_IMPLS}, got {getattr(self, name)!r}")
        for name in ("vision_attention", "prefix_attention", "train_attention"):
            if getattr(self, name) not in ATTENTION_IMPLS:
                raise ValueError(f"{name}: expected one of {ATTENTION_IMPLS}, got {getattr(self, name)!r}")
        self.expert_tiles  # noqa: B018 -- a malformed tile fails here, naming its field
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
        group = self.expert.num_heads // self.expert.num_kv_heads
        if group % self.suffix_attention_heads:
            raise ValueError(f"suffix_attention_heads: {self.suffix_attention_heads} must divide the expert's {group} "
                             "query heads per kv head")
        if self.use_variance_head and self.variance_readout_layers > self.vlm.depth:
            raise ValueError("variance_readout_layers must be <= vlm.depth")

    # ---- derived quantities ----
    @property
    def expert_tiles(self) -> dict:
        """Each expert product's ``expert_kernels.Tile`` (``expert_<kind>_tile``, or the module's default)."""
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
        """``expert_step_kernel`` as an ``expert_step.StepKernel``."""
        from favla.kernels import expert_step

        try:
            return expert_step.StepKernel.parse(self.expert_step_kernel)
        except ValueError as e:
            raise ValueError(f"expert_step_kernel: {e}") from None

    @property
    def has_variance_head(self) -> bool:
        return self.use_variance_head

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.vision.patch_size) ** 2

    @property
    def prefix_len(self) -> int:
        n = len(self.camera_names) * self.tokens_per_image + self.max_token_len
        n += self.force.num_tokens if self.use_prefix_force else 0
        n += 1 if self.use_variance_head else 0
        return n

    @property
    def prefill_len(self) -> int:
        """Prefill's sequence: ``prefix_len`` padded with masked tokens to a multiple of ``prefill_token_multiple``
        (the length of the KV cache)."""
        return -(-self.prefix_len // self.prefill_token_multiple) * self.prefill_token_multiple

    @property
    def suffix_len(self) -> int:
        return self.action_horizon + 1 + (1 if self.use_ta_force_token else 0)

    @property
    def flow_dim(self) -> int:
        """Width of the flow-matching variable: padded actions (+ future force for TA-VLA)."""
        return self.padded_action_dim + (self.force_dim if self.predict_future_force else 0)

    @property
    def adapter_layer_indices(self) -> tuple[int, ...]:
        if not self.use_force_adapter:
            return ()
        return tuple(range(self.expert.depth)) if self.adapter_layers is None else tuple(sorted(self.adapter_layers))

    @property
    def name(self) -> str:
        return f"{self.variant}_{self.size}"


def _size_defaults(size: str) -> dict[str, Any]:
    if size == "full":
        return dict(
            vision=VisionConfig(width=1152, depth=27, mlp_dim=4304, num_heads=16, patch_size=14),
            vlm=GemmaConfig(width=2048, depth=18, mlp_dim=16384, num_heads=8, num_kv_heads=1, head_dim=256),
            expert=GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
            force=ForceConfig(d_f=1024),
            image_size=224,
            max_token_len=48,
            vocab_size=257152,
            action_horizon=32,
            padded_action_dim=32,
            forcevla_mlp_dim=4096,
            lora=LoRAConfig(),
        )
    if size == "small":
        return dict(
            vision=VisionConfig(width=256, depth=6, mlp_dim=1024, num_heads=4, patch_size=12),
            vlm=GemmaConfig(width=512, depth=6, mlp_dim=2048, num_heads=8, num_kv_heads=1, head_dim=64),
            expert=GemmaConfig(width=256, depth=6, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=64),
            force=ForceConfig(d_f=256),
            image_size=96,
            max_token_len=48,
            vocab_size=259,
            action_horizon=32,
            padded_action_dim=8,
            forcevla_mlp_dim=1024,
            lora=None,
        )
    if size == "tiny":
        return dict(
            vision=VisionConfig(width=32, depth=2, mlp_dim=64, num_heads=2, patch_size=8),
            vlm=GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=16),
            expert=GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16),
            force=ForceConfig(d_f=32),
            image_size=32,
            max_token_len=48,  # every sim instruction (<= 46 bytes + BOS + EOS) fits the byte tokenizer
            vocab_size=259,
            action_horizon=8,
            padded_action_dim=8,
            forcevla_mlp_dim=64,
            variance_hidden=(32, 16),
            variance_readout_layers=2,
            lora=None,
        )
    raise ValueError(f"size: expected one of {SIZES}, got {size!r}")


def _variant_flags(variant: str) -> dict[str, bool]:
    flags = dict(
        use_prefix_force=False,
        use_force_adapter=False,
        use_variance_head=False,
        use_ta_force_token=False,
        predict_future_force=False,
        use_forcevla=False,
    )
    if variant == "favla":
        flags.update(use_prefix_force=True, use_force_adapter=True, use_variance_head=True)
    elif variant == "favla_adapter_only":
        flags.update(use_prefix_force=True, use_force_adapter=True)
    elif variant == "pi0_force":
        flags.update(use_prefix_force=True)
    elif variant == "ta_vla":
        flags.update(use_ta_force_token=True, predict_future_force=True)
    elif variant == "forcevla":
        flags.update(use_forcevla=True)
    elif variant != "pi0":
        raise ValueError(f"variant: expected one of {VARIANTS}, got {variant!r}")
    return flags


def get_model_config(name: str, **overrides: Any) -> ModelConfig:
    """Build the config ``<variant>_<size>`` (e.g. ``favla_full``, ``pi0_tiny``) with field overrides.

    Sub-config overrides may be dataclass instances or dicts of their fields (``vlm={"depth": 4}``);
    ``lora`` may be ``None``, a ``LoRAConfig``, a dict, or ``True`` for the paper's ranks.
    """
    variant, _, size = name.rpartition("_")
    if variant not in VARIANTS or size not in SIZES:
        raise ValueError(f"model config {name!r}: expected '<variant>_<size>' with variant in {VARIANTS}, size in {SIZES}")
    kwargs: dict[str, Any] = dict(variant=variant, size=size, **_size_defaults(size), **_variant_flags(variant))
    sub_types = {"vision": VisionConfig, "vlm": GemmaConfig, "expert": GemmaConfig, "force": ForceConfig}
    for key, value in overrides.items():
        if key in sub_types and isinstance(value, dict):
            value = dataclasses.replace(kwargs[key], **value)
        elif key == "lora":
            if value is True:
                value = LoRAConfig()
            elif isinstance(value, dict):
                value = LoRAConfig(**value)
            elif value is False:
                value = None
        elif key in ("camera_names", "variance_hidden", "adapter_layers") and isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    field_names = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = set(kwargs) - field_names
    if unknown:
        raise ValueError(f"unknown ModelConfig fields: {sorted(unknown)}")
    return ModelConfig(**kwargs)
