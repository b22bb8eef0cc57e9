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


def test_model_config_of_an_older_checkpoint_rebuilds_quietly_and_names_real_changes():
    """A checkpoint stored before a ModelConfig field existed rebuilds with that field's default and no warning; a
    stored field that now rebuilds to another value is named."""
    import dataclasses
    import warnings

    import pytest

    from favla.models import config as mcfg
    from favla.training.checkpoint import _jsonable, model_config_from_json

    cfg = mcfg.get_model_config("favla_tiny")
    stored = _jsonable(cfg)
    del stored["noise_on_padding"]  # as a checkpoint written before the field existed
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = model_config_from_json({"model_config_name": "favla_tiny", "model_config_kwargs": {},
                                      "model_config": stored})
    assert got == cfg and dataclasses.asdict(got)["noise_on_padding"] is False
    stored["num_denoise_steps"] = 5  # trained under another default
    with pytest.warns(UserWarning, match=r"fields \['num_denoise_steps'\].*new fields at defaults: \['noise_on_padding'\]"):
        model_config_from_json({"model_config_name": "favla_tiny", "model_config_kwargs": {}, "model_config": stored})
