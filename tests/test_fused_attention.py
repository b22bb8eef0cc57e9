"""The cuDNN attention option (``vision_attention`` / ``prefix_attention``) computes what XLA's einsums compute.

cuDNN itself needs CUDA; here ``jax.nn.dot_product_attention`` runs its XLA reference lowering, so these tests pin
everything the option changes around the kernel: the ``[b, t, heads, head_dim]`` layout, grouped kv heads, the
scale, the block-causal mask (fully masked padding rows included) and the gradient through it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from favla.models import config as mcfg
from favla.models import model
from favla.models import transformer as tfm
from favla.models.impl import ImplConfig
from favla.models.testing import make_batch, make_obs


@pytest.fixture
def reference_lowering(monkeypatch):
    """``jax.nn.dot_product_attention`` with ``implementation="cudnn"`` answered by its XLA lowering (no CUDA here)."""
    original = jax.nn.dot_product_attention
    calls = []

    def as_xla(*args, implementation=None, **kwargs):
        calls.append(implementation)
        return original(*args, implementation="xla", **kwargs)

    monkeypatch.setattr(jax.nn, "dot_product_attention", as_xla)
    return calls


def test_fused_attention_equals_einsum_attention():
    r = np.random.default_rng(0)
    b, t, n, kv, h = 2, 7, 4, 2, 16
    q = jnp.asarray(r.normal(size=(b, t, n, h)), jnp.float32) * h**-0.5
    k, v = (jnp.asarray(r.normal(size=(b, t, kv, h)), jnp.float32) for _ in range(2))
    input_mask = jnp.asarray([[True] * t, [True] * 4 + [False] * 3])  # padding rows see nothing
    mask = tfm.make_attn_mask(input_mask, jnp.asarray([False, False, False, True, False, True, True]))
    ref = tfm.attention(q, k, v, mask)
    got = tfm.fused_attention(q, k, v, mask[:, None], scale=1.0, implementation="xla")
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=1e-5)


def test_fused_attention_names_bad_shapes():
    q = jnp.zeros((1, 3, 4, 8))
    with pytest.raises(ValueError, match="fused_attention: q"):
        tfm.fused_attention(q, jnp.zeros((1, 3, 3, 8)), jnp.zeros((1, 3, 3, 8)), None, scale=1.0, implementation="xla")


def test_config_rejects_unknown_attention():
    with pytest.raises(ValueError, match="prefix_attention: expected one of"):
        ImplConfig(prefix_attention="flash")


XLA_ONLY = ImplConfig(vision_attention="xla", prefix_attention="xla", train_attention="xla")
CUDNN = ImplConfig(vision_attention="cudnn", prefix_attention="cudnn", train_attention="cudnn")


def test_cudnn_option_same_prefill_and_loss_gradient(reference_lowering):
    base = mcfg.get_model_config("favla_tiny", lora=True)
    params = model.init_params(base, jax.random.key(0))
    obs = make_obs(base, 2)
    prefill = jax.jit(model.prefill, static_argnums=1, static_argnames="impl")
    c_ref, c_got = prefill(params, base, obs, impl=XLA_ONLY), prefill(params, base, obs, impl=CUDNN)
    assert reference_lowering == ["cudnn", "cudnn"]  # the scanned layer bodies of the vision encoder and the decoder
    for a, b in ((c_got.k, c_ref.k), (c_got.v, c_ref.v), (c_got.variance, c_ref.variance)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-5)
    batch = make_batch(base, 2)

    def grads(impl):
        return jax.jit(jax.grad(lambda p: model.compute_loss(p, base, jax.random.key(1), batch, impl=impl)[0]))(params)

    g_ref, g_got = grads(XLA_ONLY), grads(CUDNN)
    for a, b in zip(jax.tree.leaves(g_got), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-5, rtol=1e-4)


def _attend(impl, dtype):
    r = np.random.default_rng(1)
    q, k, v = (jnp.asarray(r.normal(size=(1, 6, 2, 8)), dtype) for _ in range(3))
    return tfm.attention(q, k, v, jnp.ones((1, 6, 6), bool), impl=impl)


def test_auto_takes_cudnn_only_on_a_gpu_in_half_precision(reference_lowering, monkeypatch):
    _attend("auto", jnp.bfloat16)
    assert reference_lowering == []  # this CPU: XLA's einsums
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    _attend("auto", jnp.float32)
    assert reference_lowering == []  # cuDNN's kernels take bf16 / fp16 only
    got = _attend("auto", jnp.bfloat16)
    assert reference_lowering == ["cudnn", "cudnn"]  # the abstract VJP probe of "auto", then the call itself
    np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(_attend("xla", jnp.bfloat16), np.float32),
                               atol=2e-2)


def test_auto_falls_back_where_cudnn_rejects_the_shapes(monkeypatch):
    def unsupported(*args, **kwargs):
        raise NotImplementedError("Unsupported sequence length Q 6, KV 6 and head dim 8.")

    monkeypatch.setattr(jax.nn, "dot_product_attention", unsupported)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    np.testing.assert_array_equal(np.asarray(_attend("auto", jnp.bfloat16), np.float32),
                                  np.asarray(_attend("xla", jnp.bfloat16), np.float32))
    with pytest.raises(NotImplementedError, match="head dim"):  # asked for by name: no silent fallback
        _attend("cudnn", jnp.bfloat16)


def test_auto_falls_back_where_cudnn_rejects_only_the_backward(monkeypatch):
    """cuDNN may accept the forward call but reject the shapes in its VJP's forward rule, which ``jax.grad`` traces
    after the call returned: "auto" must still fall back to the einsums (the training step of the pi0 variant, 89
    tokens, hit this on an H100: the layers are a ``lax.scan``, whose body is differentiated from its traced jaxpr),
    and "cudnn" must still raise."""
    original = jax.nn.dot_product_attention

    @jax.custom_vjp
    def rejecting_grad(q, k, v):
        return original(q, k, v, implementation="xla")

    def fwd(q, k, v):
        raise NotImplementedError("Unsupported sequence length Q 89, KV 89.")

    rejecting_grad.defvjp(fwd, lambda res, g: (g, g, g))
    monkeypatch.setattr(jax.nn, "dot_product_attention",
                        lambda q, k, v, bias=None, mask=None, *, scale=None, implementation=None: rejecting_grad(q, k, v))
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    r = np.random.default_rng(2)
    q, k, v = (jnp.asarray(r.normal(size=(1, 6, 2, 8)), jnp.bfloat16) for _ in range(3))
    mask = jnp.ones((1, 6, 6), bool)
    def loss(impl):
        def layers(q):  # one scanned layer, as the model's stacked layers are
            body = lambda c, _: (tfm.attention(c, k, v, mask, impl=impl), None)
            return jax.lax.scan(body, q, None, length=1)[0].astype(jnp.float32).sum()
        return layers

    np.testing.assert_array_equal(np.asarray(jax.grad(loss("auto"))(q), np.float32),
                                  np.asarray(jax.grad(loss("xla"))(q), np.float32))
    with pytest.raises(NotImplementedError, match="Q 89"):
        jax.grad(loss("cudnn"))(q)
