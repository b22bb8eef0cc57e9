"""Checkpoint -> policy loading: the inference layout (``prepare=True``) computes the same actions as the trained one."""

import jax
import numpy as np

from favla.models import model as fmodel
from favla.models.testing import make_obs
from favla.policy.loading import load_policy_parts


def test_prepared_policy_params_match_checkpoint_params(tiny_favla_checkpoint):
    ckpt = tiny_favla_checkpoint["checkpoint"]
    raw = load_policy_parts(ckpt, prepare=False)
    prepared = load_policy_parts(ckpt, prepare=True)
    assert not fmodel.is_prepared(raw.params) and fmodel.is_prepared(prepared.params)
    cfg = raw.model_cfg
    obs = make_obs(cfg, 2, seed=3)
    noise = fmodel.make_noise(cfg, jax.random.PRNGKey(7), 2)
    a_raw = fmodel.sample_actions(raw.params, cfg, jax.random.PRNGKey(0), obs, noise=noise)
    a_prep = fmodel.sample_actions(prepared.params, cfg, jax.random.PRNGKey(0), obs, noise=noise)
    np.testing.assert_allclose(np.asarray(a_prep), np.asarray(a_raw), rtol=1e-4, atol=1e-5)
