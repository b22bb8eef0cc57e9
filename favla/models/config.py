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

``get_model_config("favla_small", dtype="bfloat16")`` returns a config with dataclass-field overrides applied;
``get_configs(name, **overrides)`` also returns the ``ImplConfig`` of the implementation fields among them.
Nested sub-configs can be overridden with a dict, e.g. ``vlm={"depth": 4}``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from favla.models import impl

VARIANTS = ("favla", "favla_adapter_only", "pi0", "pi0_force", "ta_vla", "forcevla")
SIZES = ("full", "small", "tiny")
DTYPES = ("float32", "bfloat16")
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
    """LoRA ranks/alphas for the VLM (expert 0) and the action expert (expert 1), and what LoRA fine-tuning freezes
    (``favla.models.model.trainable_mask``): the experts' pretrained weights always, SigLIP only with
    ``freeze_vision`` (it has no LoRA factors; openpi's pi0 LoRA fine-tune trains it in full, the default here too)."""

    vlm_rank: int = 16
    vlm_alpha: float = 16.0
    expert_rank: int = 32
    expert_alpha: float = 32.0
    freeze_vision: bool = False


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The architecture: everything that fixes the parameter tree and the function the model computes. Hashable:
    pass as a static jit argument. How it runs (attention implementations, padding, remat, kernels) is
    ``favla.models.impl.ImplConfig``."""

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
    # Flow-matching noise on the padding channels (action_dim..padded_action_dim) in training and sampling, and their
    # error in the loss: pi0 does this (its weights expect noise on all 32 channels). Off, the padding is held at 0 so
    # that a caller's [b, H, action_dim] noise is the whole training distribution. The trainer turns it on for pi0
    # weights (favla.training.trainer.default_noise_on_padding); a checkpoint rebuilds with the value it stored.
    noise_on_padding: bool = False
    # Prefix age: 0 = off. A > 0: a learned embedding of d, the frames between the observation the prefix cache was
    # built from and the one the action expert reads (the k-th AE call of a visual cycle runs d = its cycle offset
    # later), is added to the state token; d is clipped to A. Zero-initialized, so an untrained table computes what
    # the model without it computes. Trained with TrainConfig.prefix_delay (d = the drawn delay, else 0).
    prefix_age_embedding: int = 0
    dtype: str = "float32"  # compute dtype
    param_dtype: str = "float32"  # storage dtype of init_params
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
        if (not isinstance(self.prefix_age_embedding, int) or isinstance(self.prefix_age_embedding, bool)
                or self.prefix_age_embedding < 0):
            raise ValueError(f"prefix_age_embedding: expected an integer >= 0 (the largest prefix age in frames; "
                             f"0 = off), got {self.prefix_age_embedding!r}")
        if self.use_variance_head and self.variance_readout_layers > self.vlm.depth:
            raise ValueError("variance_readout_layers must be <= vlm.depth")

    # ---- derived quantities ----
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
    _, impl_kw = impl.split_fields(kwargs)
    if impl_kw:
        raise ValueError(f"{sorted(impl_kw)}: ImplConfig fields (how the model runs, not what it is); pass them as "
                         "favla.models.impl.ImplConfig(...), or use get_configs(name, **overrides) to split a mixed list")
    unknown = set(kwargs) - field_names
    if unknown:
        raise ValueError(f"unknown ModelConfig fields: {sorted(unknown)}")
    return ModelConfig(**kwargs)


def get_configs(name: str, **overrides: Any) -> tuple[ModelConfig, impl.ImplConfig]:
    """``(get_model_config(name, **model fields), ImplConfig(**impl fields))`` from one mixed override dict (the
    form of ``--model-overrides`` and of the model configs that older checkpoints stored)."""
    model_kw, impl_kw = impl.split_fields(overrides)
    cfg = get_model_config(name, **model_kw)
    return cfg, impl.get_impl_config(**impl_kw).check(cfg)
