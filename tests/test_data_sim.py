"""The data pipeline on real simulator output: a tiny dataset from ``python -m sim_tasks.collect`` and live env frames."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from favla.data import labels, lerobot, loader, normalize, transforms
from favla.types import validate_observation

import sim_tasks.collect  # noqa: E402,F401  (fail loudly if the collector is missing)


@dataclasses.dataclass(frozen=True)
class Cfg:
    camera_names: tuple[str, ...] = ("head", "wrist")
    image_size: int = 16  # the dataset is collected at 32 px: exercises resizing
    state_dim: int = 7
    action_dim: int = 7
    force_history_len: int = 10
    force_latest_len: int = 10
    max_token_len: int = 48  # what the small and tiny model configs use
    action_horizon: int = 8
    vocab_size: int = 259


@pytest.fixture(scope="module")
def gear(tmp_path_factory):
    from sim_tasks import collect

    out = tmp_path_factory.mktemp("sim") / "gear"
    assert collect.main(["--task", "gear", "--episodes", "1", "--out", str(out), "--image-size", "32"]) == 0
    return lerobot.LeRobotDataset(out)


def test_collected_dataset_reads_and_batches(gear):
    info = json.loads((gear.root / "meta/info.json").read_text())
    assert gear.total_frames == info["total_frames"] > 32 and gear.sensor_rate_hz == 200
    ld = gear.lowdim(0)
    assert set(np.unique(ld.force_count).tolist()) <= {6, 7}
    assert gear.image(0, "head", 0).shape == (32, 32, 3)
    stats = normalize.compute_norm_stats(gear)
    cfg = Cfg()
    dl = loader.DataLoader(gear, cfg, stats, batch_size=4, seed=0)
    b = dl.batch(0)
    validate_observation(b.obs, camera_names=cfg.camera_names, image_size=(16, 16), state_dim=7, force_history_len=10,
                         force_latest_len=10, max_token_len=cfg.max_token_len)
    assert b.actions.shape == (4, 8, 7) and np.all(np.isfinite(b.actions))
    y = dl.labels.variance_target[0]
    assert y.min() >= 0 and y.max() < 1
    # Default sigma: the gear contact (insertion) phase reaches >= 0.5, sensor noise alone stays near 0.
    assert y.max() > 0.5
    noise = np.sqrt(labels.raw_variance(ld.force, ld.force_count, window=1))
    assert np.tanh(np.median(noise) / labels.LabelConfig().sigma) < 0.15


def test_live_env_stream_matches_random_access(gear):
    from sim_tasks import make_env

    stats = normalize.compute_norm_stats(gear)
    builder = transforms.ObservationBuilder(Cfg(), stats, instruction="mount the gear")
    env = make_env("gear", num_worlds=2, backend="cpu", image_size=32)
    try:
        state, obs = env.reset(seed=0)
        stream = builder.stream(2)
        frames = []
        rng = np.random.default_rng(0)
        low, high = env.action_limits
        for _ in range(12):
            frames.append(obs)
            got = stream.push(obs)
            action = rng.uniform(low, high, (2, 7)).astype(np.float32)
            state, obs = env.step(state, action)
    finally:
        env.close()
    force = np.stack([f["force"] for f in frames], 1)  # [B, T, K, 6]
    count = np.stack([f["force_count"] for f in frames], 1)
    for w in range(2):
        ref = builder.from_episode({c: np.stack([f["images"][c][w] for f in frames]) for c in ("head", "wrist")},
                                   np.stack([f["state"][w] for f in frames]), force[w], count[w], len(frames) - 1)
        np.testing.assert_array_equal(got.force_latest[w], ref.force_latest[0])
        np.testing.assert_array_equal(got.force_history[w], ref.force_history[0])
        np.testing.assert_array_equal(got.images["head"][w], ref.images["head"][0])


@pytest.mark.parametrize("size", ["tiny", "small"])
def test_every_task_instruction_fits_the_byte_tokenizer(size):
    """Models trained from scratch read the instruction through the byte tokenizer: none may be cut short."""
    from favla.data.tokenizer import ByteTokenizer
    from favla.models import config as mcfg
    from sim_tasks.tasks import TASK_NAMES, get_spec

    L = mcfg.get_model_config(f"favla_{size}").max_token_len
    for name in TASK_NAMES:
        spec = get_spec(name)
        ids, mask = ByteTokenizer().encode(spec.instruction, L)
        assert ByteTokenizer().decode(ids[mask]) == spec.instruction, (name, spec.instruction, L)
        assert not mask.all(), f"{name}: {spec.instruction!r} fills all {L} tokens (EOS cut)"


@pytest.mark.parametrize("task", ["usb", "gear", "box", "wipe"])
def test_task_preset_label_sigma_fits_the_experts_force_variance(task):
    """The preset's label sigma must keep the variance labels informative on that task's demonstrations.

    Eight fresh expert episodes (no rendering) give the sigma that maps their p90 of sqrt(EMA force variance) to
    tanh(1); the preset's sigma (``configs``, window = the small model's chunk) must be within 1.5x of it. On 8-episode
    subsets of 30-60 episodes that estimate varies by ~5-10 % (gear's 95th percentile: +40 %), so this fails only when
    a scene or expert change moved the forces (or a preset was mistyped), e.g. box at sigma 7.5 against 0.92.
    """
    import configs
    from favla.data.stats import label_config_from_train_config
    from sim_tasks import collect

    lc = label_config_from_train_config(configs.get_config(task))
    ema = []
    for seed in range(8):
        frames = collect.run_episode(task, seed, render=False)["frames"]
        nu = labels.raw_variance(np.stack(frames["force"]), np.asarray(frames["force_count"]), window=lc.window,
                                 weights=lc.weights, sensor_rate=lc.sensor_rate)
        ema.append(labels.ema(nu, lc.alpha))
    suggested = labels.pick_sigma(np.concatenate(ema), percentile=lc.percentile, target=lc.target)
    assert lc.window == 32 and 1 / 1.5 <= lc.sigma / suggested <= 1.5, (task, lc.sigma, suggested)
