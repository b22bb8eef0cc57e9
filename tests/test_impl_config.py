"""favla.models.impl.ImplConfig: how the model runs, apart from ModelConfig (what it is). Implementation choices
change neither the parameter tree nor the outputs, and checkpoints whose model config still holds them load."""

import warnings

import jax
import numpy as np
import pytest

from favla.models import config as mcfg
from favla.models import impl, model, testing
from favla.training.checkpoint import _jsonable, model_config_from_json

# A favla_tiny model config as checkpoints stored it while ModelConfig held the implementation fields.
OLD_IMPL_FIELDS = {
    "remat": False, "cache_context_tokens": True, "suffix_attention": "xla", "suffix_attention_splits": 1,
    "suffix_attention_block_k": 64, "suffix_attention_warps": 4, "suffix_attention_heads": 1,
    "suffix_key_multiple": 128, "prefill_token_multiple": 8, "adapter_impl": "xla", "adapter_block_d": 128,
    "adapter_warps": 4, "expert_matmul": "xla", "expert_qkv_tile": "", "expert_out_tile": "", "expert_gate_tile": "",
    "expert_down_tile": "", "expert_step": "xla", "expert_step_kernel": "32:256:32:16:8:3:0:4:1:16",
    "vision_attention": "auto", "prefix_attention": "xla", "train_attention": "auto",
}


def test_a_checkpoint_config_in_the_old_mixed_layout_loads():
    cfg = mcfg.get_model_config("favla_tiny", dtype="float32", lora=None)
    old = {"model_config_name": "favla_tiny",
           "model_config_kwargs": {"dtype": "float32", "lora": None, "remat": False},  # model_overrides remat=False
           "model_config": {**_jsonable(cfg), **OLD_IMPL_FIELDS}}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the implementation fields are dropped quietly
        got = model_config_from_json(old)
    assert got == cfg
    assert set(OLD_IMPL_FIELDS) == set(impl.FIELDS)  # every implementation field of the old layout is now here


def test_configs_split_a_mixed_override_list_and_name_misplaced_fields():
    cfg, ic = mcfg.get_configs("favla_tiny", dtype="bfloat16", remat=False, suffix_key_multiple=1)
    assert cfg == mcfg.get_model_config("favla_tiny", dtype="bfloat16")
    assert ic == impl.ImplConfig(remat=False, suffix_key_multiple=1)
    with pytest.raises(ValueError, match=r"\['remat'\]: ImplConfig fields"):
        mcfg.get_model_config("favla_tiny", remat=False)
    with pytest.raises(ValueError, match="unknown ImplConfig fields"):
        impl.get_impl_config(no_such_field=1)
    with pytest.raises(ValueError, match="ImplConfig preset 'fast'"):
        impl.get_impl_config("fast")


def test_two_impl_configs_give_one_param_tree_and_the_same_actions():
    cfg = mcfg.get_model_config("favla_tiny")
    plain = impl.get_impl_config("xla", prefill_token_multiple=1, suffix_key_multiple=1, cache_context_tokens=False)
    assert impl.ImplConfig().prefill_len(cfg) != plain.prefill_len(cfg)  # the padding differs
    params = model.init_params(cfg, jax.random.key(0))  # init_params takes no ImplConfig: one tree for all
    obs = testing.make_obs(cfg, 2)
    noise = model.make_noise(cfg, jax.random.key(1), 2)
    run = jax.jit(model.sample_actions, static_argnums=1, static_argnames="impl")
    a = run(params, cfg, jax.random.key(2), obs, noise, impl=impl.ImplConfig())
    b = run(params, cfg, jax.random.key(2), obs, noise, impl=plain)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
