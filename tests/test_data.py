"""Data pipeline: labels, normalization, tokenizer, augmentation, transforms, loader (favla.data)."""

from __future__ import annotations

import dataclasses
import io
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from favla.data import augment, labels, lerobot, loader, normalize, synthetic, tokenizer, transforms
from favla.types import validate_observation


@dataclasses.dataclass(frozen=True)
class Cfg:
    """The model-config fields the data pipeline reads (same names as favla.models.config.ModelConfig)."""

    camera_names: tuple[str, ...] = ("head", "wrist")
    image_size: int = 16
    state_dim: int = 7
    action_dim: int = 7
    force_history_len: int = 10
    force_latest_len: int = 10
    max_token_len: int = 32
    action_horizon: int = 8
    vocab_size: int = 259


CFG = Cfg()


@pytest.fixture(scope="module")
def ds_path(tmp_path_factory):
    return synthetic.make_synthetic_dataset(tmp_path_factory.mktemp("data") / "syn", lengths=[30, 41, 25], image_size=16)


@pytest.fixture(scope="module")
def ds(ds_path):
    return lerobot.LeRobotDataset(ds_path)


@pytest.fixture(scope="module")
def stats(ds):
    return normalize.compute_norm_stats(ds)


# ----------------------------------------------------------------------------------------------------- labels
def test_labels_per_frame_hand_computed():
    f = np.zeros((4, 6), np.float32)
    f[:, 0] = [0, 2, 0, 2]  # windows of 2: var 1, 1, 1, (single sample) 0
    f[:, 1] = [1, 1, 3, 3]  # windows of 2: var 0, 1, 0, 0   (weight 0.5)
    nu = labels.raw_variance(f, window=2, weights=(1, 0.5, 0, 0, 0, 0), sensor_rate=False)
    np.testing.assert_allclose(nu, [1.0, 1.5, 1.0, 0.0], atol=1e-6)
    nubar = labels.ema(nu, 0.5)
    np.testing.assert_allclose(nubar, [1.0, 1.25, 1.125, 0.5625], atol=1e-6)
    out = labels.force_variance_labels(f, window=2, weights=(1, 0.5, 0, 0, 0, 0), alpha=0.5, sigma=2.0, sensor_rate=False)
    np.testing.assert_allclose(out, np.tanh(np.array([1.0, 1.118034, 1.06066, 0.75]) / 2.0), atol=1e-5)


def test_labels_sensor_rate_hand_computed_ignores_padding():
    f = np.full((3, 3, 6), 100.0, np.float32)  # padded rows hold garbage: must be ignored
    f[..., 1:] = 0.0
    count = np.array([2, 3, 1])
    f[0, :2, 0] = [0, 4]
    f[1, :3, 0] = [4, 0, 4]
    f[2, :1, 0] = [1]
    # t=0: frames 0-1 -> [0,4,4,0,4]: mean 2.4, var (2*2.4^2 + 3*1.6^2)/5 = 3.84
    # t=1: frames 1-2 -> [4,0,4,1]: mean 2.25, var (2*1.75^2 + 2.25^2 + 1.25^2)/4 = 3.1875
    # t=2: frame 2 -> [1]: a single sample, variance 0
    nu = labels.raw_variance(f, count, window=2, weights=(1, 1, 1, 1, 1, 1))
    np.testing.assert_allclose(nu, [3.84, 3.1875, 0.0], atol=1e-5)
    out = labels.force_variance_labels(f, count, window=2, weights=(1,) * 6, alpha=1.0, sigma=1.5)
    np.testing.assert_allclose(out, np.tanh(np.sqrt([3.84, 3.1875, 0.0]) / 1.5), atol=1e-5)


def test_pick_sigma_maps_percentile_to_target():
    v = np.linspace(0, 9, 101) ** 2
    s = labels.pick_sigma(v, percentile=90, target=0.76)
    assert np.tanh(np.percentile(np.sqrt(v), 90) / s) == pytest.approx(0.76, abs=1e-6)


def test_label_defaults_free_space_near_zero_contact_high():
    ep = synthetic.synthetic_episode(np.random.default_rng(0), 150, 8, contact_start=0.6)
    y = labels.force_variance_labels(ep["force"], ep["force_count"])  # documented defaults
    assert y[:40].max() < 0.1  # free space: the 32-frame window does not reach contact (starts at frame 90)
    assert y[100:140].min() > 0.5 and y.max() <= 1.0


def test_labels_stored_and_keyed_by_config(ds):
    cfg = labels.LabelConfig(window=8)
    a = labels.load_or_compute_labels(ds, cfg)
    assert a.path is not None and a.path.is_file() and a.path.parent == ds.derived_dir
    assert not any(p.name.startswith("favla") for p in (ds.root / "meta").iterdir())  # nothing in the dataset
    b = labels.load_or_compute_labels(ds, cfg)  # read back from disk
    for x, y in zip(a.variance_target, b.variance_target):
        np.testing.assert_array_equal(x, y)
    other = labels.load_or_compute_labels(ds, dataclasses.replace(cfg, alpha=0.5))
    assert other.path != a.path
    auto = labels.load_or_compute_labels(ds, dataclasses.replace(cfg, sigma=None))
    assert auto.sigma > 0 and np.percentile(np.concatenate(auto.variance_target), 90) == pytest.approx(np.tanh(1.0), abs=1e-3)
    assert not list((ds.root / "meta").glob("*.tmp"))
    for ep in range(ds.num_episodes):
        ld = ds.lowdim(ep)
        want = labels.force_variance_labels(ld.force, ld.force_count, window=8, weights=cfg.weights, alpha=cfg.alpha,
                                            sigma=cfg.sigma)
        np.testing.assert_allclose(a.variance_target[ep], want, atol=1e-6)


# -------------------------------------------------------------------------------------------- normalization
@pytest.mark.parametrize("mode", ["zscore", "quantile"])
def test_normalize_round_trip_numpy_and_jax(ds, mode, tmp_path):
    st = normalize.compute_norm_stats(ds, mode=mode)
    x = np.concatenate([ds.lowdim(e).actions for e in range(ds.num_episodes)])
    z = normalize.normalize(x, st, "actions")
    if mode == "zscore":
        np.testing.assert_allclose(z.mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(normalize.unnormalize(z, st, "actions"), x, atol=1e-6)
    zj = jax.jit(lambda a: normalize.normalize(a, st, "actions"))(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(zj), z, atol=1e-5)
    # Padded dims pass through untouched (model pads actions to padded_action_dim with zeros).
    padded = np.concatenate([x, np.zeros((len(x), 3), np.float32)], -1)
    zp = normalize.normalize(padded, st, "actions")
    np.testing.assert_array_equal(zp[:, 7:], 0)
    np.testing.assert_allclose(zp[:, :7], z, atol=1e-6)
    # JSON round trip (atomic write, no temp files left).
    path = normalize.save(st, tmp_path / "s.json")
    loaded = normalize.load(path)
    assert loaded.mode == mode and list(tmp_path.iterdir()) == [path]
    np.testing.assert_allclose(normalize.normalize(x, loaded, "actions"), z, atol=1e-6)
    assert normalize.NormStats.from_dict(json.loads(path.read_text())).to_dict() == st.to_dict()


def test_normalize_std_floor_on_constant_dim():
    x = np.ones((20, 3), np.float32)
    x[:, 1] = np.linspace(0, 1, 20)
    st = normalize.NormStats({"k": normalize.KeyStats.from_samples(x)})
    z = normalize.normalize(x + 0.01, st, "k")
    assert np.all(np.isfinite(z)) and np.abs(z[:, 0]).max() == pytest.approx(0.01 / 1e-4, rel=1e-3)
    with pytest.raises(ValueError, match="2 dims"):
        normalize.normalize(x[:, :2], st, "k")


def test_norm_stats_force_over_valid_samples(ds, stats):
    samples = np.concatenate([ds.lowdim(e).force[np.arange(ds.force_window)[None] < ds.lowdim(e).force_count[:, None]]
                              for e in range(ds.num_episodes)])
    np.testing.assert_allclose(stats["force"].mean, samples.mean(0), rtol=1e-4, atol=1e-6)
    assert stats["force"].count == int(sum(ds.lowdim(e).force_count.sum() for e in range(ds.num_episodes)))


def test_stats_cli(ds_path, tmp_path, capsys):
    from favla.data import stats as cli

    out = tmp_path / "ns.json"
    assert cli.main(["--data-dir", str(ds_path), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["norm_stats"] == str(out) and summary["frames"] == 96 and summary["labels"]["sigma"] == 2.0
    ref = normalize.compute_norm_stats(lerobot.LeRobotDataset(ds_path))
    np.testing.assert_allclose(normalize.load(out)["state"].std, ref["state"].std)
    assert cli.main(["--data-dir", str(tmp_path / "missing")]) == 2


def test_content_digest_follows_the_values_not_the_files(tmp_path, ds_path, capsys):
    """Equal tables give one digest however they were written (row groups, compression); one changed value (or
    one changed image byte) gives another. ``--digest`` prints it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from favla.data import stats as cli

    ref = lerobot.LeRobotDataset(ds_path).content_digest()
    root, path = _broken_copy(tmp_path, ds_path)
    table = pq.read_table(path)
    pq.write_table(table, path, row_group_size=7, compression="zstd")
    assert path.read_bytes() != (ds_path / path.relative_to(root)).read_bytes()
    assert lerobot.LeRobotDataset(root).content_digest() == ref
    assert cli.main(["--data-dir", str(root), "--digest"]) == 0
    assert json.loads(capsys.readouterr().out)["content_digest"] == ref
    for column, change in (("observation.state", lambda rows: [[rows[0][0] + 1e-6] + rows[0][1:]] + rows[1:]),
                           ("observation.images.head", lambda rows: [{**rows[0], "bytes": rows[0]["bytes"][:-1]
                                                                      + bytes([rows[0]["bytes"][-1] ^ 1])}] + rows[1:])):
        col = table.column(column)
        changed = table.set_column(table.schema.get_field_index(column), column,
                                   pa.array(change(col.to_pylist()), type=col.type))
        pq.write_table(changed, path)
        assert lerobot.LeRobotDataset(root).content_digest() != ref, column
    pq.write_table(table, path)
    assert lerobot.LeRobotDataset(root).content_digest() == ref


def test_stats_cli_reads_every_value_and_image(tmp_path, ds_path, capsys):
    """Opening a dataset checks its schema; ``favla.data.stats`` (via ``verify``) also reads every value and decodes
    every image, so a corrupt PNG in a valid parquet file fails there, in one line naming file, column and frame,
    instead of when training first samples that episode. ``--no-verify`` skips the read."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from favla.data import stats as cli

    assert lerobot.LeRobotDataset(ds_path).verify() == lerobot.LeRobotDataset(ds_path).total_frames
    root, path = _broken_copy(tmp_path, ds_path)
    table, name = pq.read_table(path), "observation.images.wrist"
    col = table.column(name)
    rows = col.to_pylist()
    rows[3] = {**rows[3], "bytes": rows[3]["bytes"][:20]}  # a truncated PNG in frame 3
    pq.write_table(table.set_column(table.schema.get_field_index(name), name, pa.array(rows, type=col.type)), path)
    lerobot.LeRobotDataset(root)  # the schema is fine
    assert cli.main(["--data-dir", str(root), "--no-labels"]) == 2
    err = capsys.readouterr().err
    assert f"{path}: column 'observation.images.wrist' frame 3: cannot decode image" in err
    assert cli.main(["--data-dir", str(root), "--no-labels", "--no-verify", "--out", str(tmp_path / "s.json")]) == 0


# ------------------------------------------------------------------------------------------------ tokenizer
def test_byte_tokenizer_padding_truncation():
    tok = tokenizer.make_tokenizer()
    assert tok.vocab_size == 259
    ids, mask = tok.encode("  ab \n c ", 8)
    assert ids.dtype == np.int32 and mask.dtype == bool and ids.shape == mask.shape == (8,)
    assert ids.tolist() == [1, ord("a") + 3, ord("b") + 3, ord(" ") + 3, ord("c") + 3, 2, 0, 0]
    assert mask.tolist() == [True] * 6 + [False] * 2
    ids, mask = tok.encode("abcdefgh", 4)
    assert ids.tolist() == [1, ord("a") + 3, ord("b") + 3, ord("c") + 3] and mask.all()
    assert tok.decode(tok.encode("gear: 12", 16)[0]) == "gear: 12"
    assert tok.encode("é", 6)[0].max() < tok.vocab_size


def test_sentencepiece_tokenizer(tmp_path):
    import sentencepiece as spm
    corpus = ["insert the usb stick into the socket", "put the gear on the shaft", "flip the box", "wipe the board"] * 30
    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(sentence_iterator=iter(corpus), model_writer=buf, vocab_size=60, model_type="bpe",
                                   minloglevel=2)
    path = tmp_path / "t.model"
    path.write_bytes(buf.getvalue())
    tok = tokenizer.make_tokenizer(path)
    sp = spm.SentencePieceProcessor(model_file=str(path))
    assert tok.vocab_size == 60
    ids, mask = tok.encode("flip  the box", 12)
    want = sp.encode("flip the box", add_bos=True) + sp.encode("\n")
    assert ids[: len(want)].tolist() == want and mask.sum() == len(want) and not ids[mask.sum():].any()
    ids, mask = tok.encode("insert the usb stick into the socket", 3)
    assert ids.tolist() == want_prefix(sp, "insert the usb stick into the socket", 3) and mask.all()
    with pytest.raises(FileNotFoundError):
        tokenizer.make_tokenizer(tmp_path / "nope.model")


def want_prefix(sp, text, n):
    return sp.encode(text, add_bos=True)[:n]


# --------------------------------------------------------------------------------------------- augmentation
def test_augment_shapes_ranges_and_cameras():
    rng = jax.random.key(0)
    x = np.random.default_rng(1).uniform(-1, 1, (3, 16, 16, 3)).astype(np.float32)
    imgs = {"head": jnp.asarray(x), "wrist": jnp.asarray(x)}
    out = {k: np.asarray(v) for k, v in augment.augment_images(rng, imgs, wrist_names=("wrist",)).items()}
    for k in imgs:
        assert out[k].shape == x.shape and out[k].dtype == x.dtype
        assert out[k].min() >= -1.0 and out[k].max() <= 1.0
        assert np.abs(out[k][0] - out[k][1]).max() > 0  # per-sample draws differ (same input)
    geo_only = augment.augment_images(rng, imgs, brightness=0.0, contrast=0.0, saturation=0.0)
    np.testing.assert_allclose(geo_only["wrist"], x, atol=1e-6)  # the wrist camera is never cropped/rotated
    assert np.abs(np.asarray(geo_only["head"]) - x).max() > 0.05
    again = augment.augment_images(rng, imgs)
    np.testing.assert_array_equal(again["head"], out["head"])  # same rng -> same result


def test_augment_geometry_and_colour_math():
    img = np.random.default_rng(0).uniform(-1, 1, (9, 9, 3)).astype(np.float32)
    zero = np.zeros(3, np.float32)

    @jax.jit  # one compile for all cases (eager op-by-op dispatch is slow on a busy CPU)
    def cases(im):
        return (augment._warp(zero, im, 1.0, 15.0), augment._color(zero, im, 0.2, 0.2, 0.2),
                augment._warp(np.array([0.0, 0.0, 1.0], np.float32), im, 1.0, 90.0), augment._warp(zero, im, 0.5, 0.0),
                augment._color(np.array([1.0, 0.0, 0.0], np.float32), im, 0.2, 0.2, 0.2))

    ident_warp, ident_color, rot, zoom, bright = (np.asarray(a) for a in cases(img))
    np.testing.assert_allclose(ident_warp, img, atol=1e-6)  # no crop, no rotation
    np.testing.assert_allclose(ident_color, img, atol=1e-6)  # factors of 1
    # A full-angle draw with max 90 deg is an exact quarter turn (square image, pixel grid maps onto itself).
    np.testing.assert_allclose(rot, np.rot90(np.asarray(img), k=-1, axes=(0, 1)), atol=1e-5)
    # Crop scale 0.5 at a centred offset is a 2x zoom about the centre: the centre pixel stays.
    np.testing.assert_allclose(zoom[4, 4], img[4, 4], atol=1e-6)
    np.testing.assert_allclose(zoom[4, 6], img[4, 5], atol=1e-6)
    # Brightness +0.2 scales [0, 1] intensities by 1.2 (then clips).
    np.testing.assert_allclose(bright, np.clip((np.asarray(img) + 1) / 2 * 1.2, 0, 1) * 2 - 1, atol=1e-5)


# ---------------------------------------------------------------------------------------- dataset reading
def test_reader_basic(ds):
    assert ds.num_episodes == 3 and ds.total_frames == 96 and ds.camera_names == ("head", "wrist")
    ld = ds.lowdim(1)
    assert ld.state.shape == (41, 7) and ld.force.shape == (41, 7, 6) and set(ld.force_count.tolist()) <= {6, 7}
    img = ds.image(1, "head", 5)
    assert img.shape == (16, 16, 3) and img.dtype == np.uint8
    assert ds.instruction(0) == "press the peg onto the plate"
    assert ds.locate(30) == (1, 0) and ds.locate(29) == (0, 29) and ds.locate(95) == (2, 24)
    ep = ds.episode(2)
    assert ep.images["wrist"].shape == (25, 16, 16, 3)
    np.testing.assert_array_equal(ep.images["head"][5], ds.image(2, "head", 5))


def test_reader_accepts_variable_length_lists(tmp_path, ds_path):
    import pyarrow as pa
    import pyarrow.parquet as pq
    import shutil

    root = tmp_path / "var"
    shutil.copytree(ds_path, root)
    path = root / "data/chunk-000/episode_000000.parquet"
    t = pq.read_table(path)
    state = pa.array(t.column("observation.state").to_pylist(), type=pa.list_(pa.float32()))
    force = pa.array(t.column("observation.force").to_pylist(), type=pa.list_(pa.list_(pa.float32())))
    t = t.set_column(t.schema.get_field_index("observation.state"), "observation.state", state)
    t = t.set_column(t.schema.get_field_index("observation.force"), "observation.force", force)
    pq.write_table(t, path)
    ds2 = lerobot.LeRobotDataset(root)
    ref = lerobot.LeRobotDataset(ds_path)
    np.testing.assert_array_equal(ds2.lowdim(0).force, ref.lowdim(0).force)
    np.testing.assert_array_equal(ds2.lowdim(0).state, ref.lowdim(0).state)


def _broken_copy(tmp_path, ds_path):
    import shutil

    root = tmp_path / "broken"
    shutil.copytree(ds_path, root)
    return root, root / "data/chunk-000/episode_000001.parquet"


def test_schema_error_missing_column(tmp_path, ds_path):
    import pyarrow.parquet as pq

    root, path = _broken_copy(tmp_path, ds_path)
    pq.write_table(pq.read_table(path).drop_columns(["observation.force_count"]), path)
    with pytest.raises(lerobot.DatasetError, match=r"episode_000001\.parquet.*'observation\.force_count' missing"):
        lerobot.LeRobotDataset(root)


def test_schema_error_wrong_shape(tmp_path, ds_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root, path = _broken_copy(tmp_path, ds_path)
    t = pq.read_table(path)
    bad = pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(t.num_rows * 6, np.float32)), 6)
    t = t.set_column(t.schema.get_field_index("observation.state"), "observation.state", bad)
    pq.write_table(t, path)
    with pytest.raises(lerobot.DatasetError, match=r"episode_000001\.parquet: column 'observation\.state': per-frame shape \[6\], expected \[7\]"):
        lerobot.LeRobotDataset(root)


def test_schema_error_truncated_parquet(tmp_path, ds_path):
    root, path = _broken_copy(tmp_path, ds_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(lerobot.DatasetError, match=r"episode_000001\.parquet: not a readable parquet file \(truncated"):
        lerobot.LeRobotDataset(root)


def test_schema_error_meta(tmp_path, ds_path):
    root, _ = _broken_copy(tmp_path, ds_path)
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    bad = dict(info, codebase_version="v1.6")
    info_path.write_text(json.dumps(bad))
    with pytest.raises(lerobot.DatasetError, match=r"info\.json: codebase_version 'v1\.6'"):
        lerobot.LeRobotDataset(root)
    bad = json.loads(json.dumps(info))
    bad["features"]["observation.force"]["shape"] = [7, 3]
    info_path.write_text(json.dumps(bad))
    with pytest.raises(lerobot.DatasetError, match=r"features\['observation\.force'\]\.shape \[7, 3\]"):
        lerobot.LeRobotDataset(root)
    info_path.write_text(json.dumps(info))
    eps = (root / "meta/episodes.jsonl").read_text().splitlines()
    row = json.loads(eps[2])
    row["length"] += 1
    (root / "meta/episodes.jsonl").write_text("\n".join(eps[:2] + [json.dumps(row)]) + "\n")
    with pytest.raises(lerobot.DatasetError, match="lengths sum to 97 but info.json total_frames = 96"):
        lerobot.LeRobotDataset(root)
    info_path.write_text(json.dumps(dict(info, total_frames=97)))
    with pytest.raises(lerobot.DatasetError, match=r"episode_000002\.parquet: 25 rows but .*episodes\.jsonl says episode 2 has length 26"):
        lerobot.LeRobotDataset(root)
    with pytest.raises(lerobot.DatasetNotFoundError, match="info.json: not found"):
        lerobot.LeRobotDataset(tmp_path)
    with pytest.raises(lerobot.DatasetError, match="'observation.images.top'.*camera image"):
        lerobot.LeRobotDataset(ds_path, keys=lerobot.DatasetKeys(images=(("head", "observation.images.top"),)))


# ----------------------------------------------------------------------------------------------- transforms
def test_force_windows_hand_checked():
    force = np.zeros((3, 7, 6), np.float32)
    count = np.array([2, 0, 3])
    force[0, :2, 0] = [1, 2]
    force[2, :3, 0] = [3, 4, 5]
    latest = transforms.force_lib.per_frame_latest(force, count)
    np.testing.assert_array_equal(latest[:, 0], [2, 2, 5])  # frame 1 has no sample: carries frame 0's
    samples, ends = transforms.force_lib.flatten_samples(force, count)
    np.testing.assert_array_equal(samples[:, 0], [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(transforms.force_lib.history_window(latest, 1, 4)[:, 0], [2, 2, 2, 2])
    np.testing.assert_array_equal(transforms.force_lib.latest_window(samples, int(ends[2]), 4)[:, 0], [2, 3, 4, 5])
    np.testing.assert_array_equal(transforms.force_lib.latest_window(samples, int(ends[0]), 4)[:, 0], [1, 1, 1, 2])


def test_streaming_equals_random_access(ds, stats):
    b = transforms.ObservationBuilder(CFG, stats, instruction="press the peg")
    eps = [ds.episode(i) for i in range(3)]
    # An extra episode whose first frames carry no sample (count 0) exercises the zero/carry rules.
    e3 = eps[0].lowdim
    cnt = e3.force_count.copy()
    cnt[:2] = 0
    cnt[10] = 0
    stream = b.stream(2)
    # World 0 runs episode 0 then (after a reset) episode 2; world 1 runs episode 1 with modified counts.
    plan0 = [(0, t) for t in range(eps[0].length)] + [(2, t) for t in range(eps[1].length - eps[0].length)]
    for step in range(eps[1].length):
        e0, t0 = plan0[step]
        if step == eps[0].length:
            stream.reset(np.array([True, False]))
        frames = []
        for e, t, c in ((e0, t0, eps[e0].lowdim.force_count), (1, step, None)):
            ld = eps[e].lowdim
            cc = ld.force_count if c is None else c
            if e == 1:
                cc = cc.copy()
                cc[:2] = 0
                cc[10] = 0
            frames.append((e, t, cc))
        obs = stream.push({
            "images": {c: np.stack([eps[e].images[c][t] for e, t, _ in frames]) for c in CFG.camera_names},
            "state": np.stack([eps[e].lowdim.state[t] for e, t, _ in frames]),
            "force": np.stack([eps[e].lowdim.force[t] for e, t, _ in frames]),
            "force_count": np.array([cc[t] for e, t, cc in frames]),
        })
        for w, (e, t, cc) in enumerate(frames):
            ref = b.from_episode(eps[e].images, eps[e].lowdim.state, eps[e].lowdim.force, cc, t)
            for name in ("state", "force_history", "force_latest", "tokenized_prompt"):
                np.testing.assert_array_equal(getattr(obs, name)[w], getattr(ref, name)[0], err_msg=f"{name} w{w} t{t}")
            for c in CFG.camera_names:
                np.testing.assert_array_equal(obs.images[c][w], ref.images[c][0])
    validate_observation(obs, camera_names=CFG.camera_names, image_size=(16, 16), state_dim=7, force_history_len=10,
                         force_latest_len=10, max_token_len=CFG.max_token_len)


def test_image_resize_and_missing_camera(stats):
    b = transforms.ObservationBuilder(dataclasses.replace(CFG, image_size=8), stats, instruction="x")
    img = np.zeros((1, 4, 8, 3), np.uint8)
    img[..., 0] = 255
    obs = b.build(images={"head": img}, state=np.zeros((1, 7)), force_history=np.zeros((1, 10, 6)),
                  force_latest=np.zeros((1, 10, 6)))
    head = obs.images["head"][0]
    assert head.shape == (8, 8, 3) and obs.image_masks["head"].all() and not obs.image_masks["wrist"].any()
    np.testing.assert_allclose(head[2:6, :, 0], 1.0)  # the 4x8 image letterboxed into rows 2..5
    np.testing.assert_allclose(head[:2], -1.0)
    np.testing.assert_array_equal(obs.images["wrist"], 0.0)
    with pytest.raises(ValueError, match="state: expected"):
        b.build(images={}, state=np.zeros((1, 6)), force_history=np.zeros((1, 10, 6)), force_latest=np.zeros((1, 10, 6)))


# --------------------------------------------------------------------------------------------------- loader
def test_loader_determinism_and_resume(ds, stats):
    dl = loader.DataLoader(ds, CFG, stats, batch_size=5, seed=3, prefetch=3, num_workers=2)
    first = [b for _, b in dl.iterate(0, num_steps=8)]
    resumed = [b for _, b in dl.iterate(start_step=5, num_steps=3)]
    fresh = loader.DataLoader(ds, CFG, stats, batch_size=5, seed=3).batch(6)
    for a, b in zip(first[5:], resumed):
        jax.tree.map(np.testing.assert_array_equal, a, b)
    jax.tree.map(np.testing.assert_array_equal, first[6], fresh)
    other = loader.DataLoader(ds, CFG, stats, batch_size=5, seed=4)
    assert other.indices(0) != dl.indices(0)
    # One epoch (96 frames; 19 full batches + 1 frame of the next) visits every frame exactly once.
    seen = [p for s in range(19) for p in dl.indices(s)] + dl.indices(19)[:1]
    assert len(set(seen)) == 96
    validate_observation(first[0].obs, camera_names=CFG.camera_names, image_size=(16, 16), state_dim=7,
                         force_history_len=10, force_latest_len=10, max_token_len=CFG.max_token_len)


def test_loader_labels_default_to_the_model_horizon(ds, stats):
    """Without a label_config the variance labels use W = the model's action horizon (what training uses), not the
    LabelConfig class default."""
    dl = loader.DataLoader(ds, CFG, stats, batch_size=2, seed=0)
    assert dl.labels.config.window == CFG.action_horizon != labels.LabelConfig().window
    ref = loader.DataLoader(ds, CFG, stats, batch_size=2, seed=0, label_config=labels.LabelConfig(window=8))
    np.testing.assert_array_equal(dl.batch(0).variance_target, ref.batch(0).variance_target)


def test_dataset_indices_are_bounds_checked(ds):
    """A negative frame would wrap silently in numpy; every out-of-range index names the valid range."""
    n0 = int(ds.episode_lengths[0])
    for call, message in ((lambda: ds.image(0, "head", -1), rf"frame -1 out of range \[0, {n0}\) of episode 0"),
                          (lambda: ds.image(0, "head", 10**5), r"frame 100000 out of range"),
                          (lambda: ds.image(3, "head", 0), r"episode 3 out of range \[0, 3\)"),
                          (lambda: ds.image(0, "front", 0), r"no camera 'front'; cameras are \['head', 'wrist'\]"),
                          (lambda: ds.lowdim(-1), r"episode -1 out of range"),
                          (lambda: ds.locate(-1), r"frame index -1 out of range \[0, 96\)"),
                          (lambda: ds.locate(96), r"frame index 96 out of range")):
        with pytest.raises(lerobot.DatasetError, match=message):
            call()
    assert ds.locate(95) == (2, 24) and ds.locate(30) == (1, 0)


def test_loader_action_chunk_mask_and_targets(ds, stats):
    dl = loader.DataLoader(ds, CFG, stats, batch_size=2, seed=0, label_config=labels.LabelConfig(window=8))
    T = ds.episode_lengths[1]
    b = dl.sample_batch([(1, T - 3), (1, 0)])
    ld = ds.lowdim(1)
    np.testing.assert_array_equal(b.action_mask[0], [True] * 3 + [False] * 5)
    assert b.action_mask[1].all()
    want = normalize.normalize(ld.actions[[T - 3, T - 2, T - 1] + [T - 1] * 5], stats, "actions")
    np.testing.assert_allclose(b.actions[0], want, atol=1e-6)
    np.testing.assert_allclose(b.actions[1], normalize.normalize(ld.actions[:8], stats, "actions"), atol=1e-6)
    assert b.variance_target[0] == dl.labels.variance_target[1][T - 3]
    latest = transforms.force_lib.per_frame_latest(ld.force, ld.force_count)
    np.testing.assert_allclose(b.future_force[1], normalize.normalize(latest[:8], stats, "force"), atol=1e-6)
    np.testing.assert_allclose(b.future_force[0, 3:], np.repeat(b.future_force[0, 2:3], 5, 0))
    ref = transforms.ObservationBuilder(CFG, stats).from_episode(
        ds.episode(1).images, ld.state, ld.force, ld.force_count, [T - 3, 0], instruction=ds.instruction(1))
    jax.tree.map(np.testing.assert_array_equal, b.obs, ref)


def test_loader_delayed_prefix_takes_the_prefix_from_t_minus_d(ds, stats):
    """prefix_delay: obs (images, instruction, force history) and the variance label of frame max(t - d, 0);
    expert_obs (state, latest force, the expert frame's force history) and the targets of frame t."""
    dl = loader.DataLoader(ds, CFG, stats, batch_size=3, seed=0, label_config=labels.LabelConfig(window=8),
                           prefix_delay=3)
    ld = ds.lowdim(1)
    b = dl.sample_batch([(1, 20), (1, 2), (1, 7)], delays=[3, 3, 0])  # 2 - 3 clamps at the episode start
    build = transforms.ObservationBuilder(CFG, stats).from_episode
    ref = lambda ts: build(ds.episode(1).images, ld.state, ld.force, ld.force_count, ts, instruction=ds.instruction(1))
    prefix, expert = ref([17, 0, 7]), ref([20, 2, 7])
    for cam in CFG.camera_names:
        np.testing.assert_array_equal(b.obs.images[cam], prefix.images[cam])
    np.testing.assert_array_equal(b.obs.force_history, prefix.force_history)
    np.testing.assert_array_equal(b.obs.tokenized_prompt, prefix.tokenized_prompt)
    assert b.expert_obs.images == {}
    for name in ("state", "force_latest", "force_history"):
        np.testing.assert_array_equal(getattr(b.expert_obs, name), getattr(expert, name))
    # frames 17 and 20 differ in every field compared, so the test would notice a swapped field
    for name in ("state", "force_latest", "force_history"):
        assert not np.array_equal(getattr(prefix, name)[0], getattr(expert, name)[0]), name
    assert not np.array_equal(prefix.images["head"][0], expert.images["head"][0])
    np.testing.assert_allclose(b.actions[0], normalize.normalize(ld.actions[20:28], stats, "actions"), atol=1e-6)
    np.testing.assert_array_equal(b.variance_target, dl.labels.variance_target[1][[17, 0, 7]])
    # the model is told the delay after the clamp: frame 2 with d = 3 has its prefix 2 frames back
    np.testing.assert_array_equal(b.prefix_delay, [3, 2, 0])
    assert b.prefix_delay.dtype == np.int32
    latest = transforms.force_lib.per_frame_latest(ld.force, ld.force_count)
    np.testing.assert_allclose(b.future_force[0], normalize.normalize(latest[20:28], stats, "force"), atol=1e-6)
    # the delays are a pure function of (seed, step), uniform over 0..D, and D = 0 changes nothing
    d0, d1 = dl.delays(4), loader.DataLoader(ds, CFG, stats, batch_size=3, seed=0, prefix_delay=3).delays(4)
    np.testing.assert_array_equal(d0, d1)
    many = np.concatenate([dl.delays(s) for s in range(200)])
    assert set(many.tolist()) == {0, 1, 2, 3} and abs(many.mean() - 1.5) < 0.2
    plain = loader.DataLoader(ds, CFG, stats, batch_size=3, seed=0, label_config=labels.LabelConfig(window=8))
    assert plain.batch(2).expert_obs is None and plain.batch(2).prefix_delay is None
    jax.tree.map(np.testing.assert_array_equal, plain.batch(2).obs, dl.sample_batch(dl.indices(2), [0, 0, 0]).obs)
    assert dl.indices(2) == plain.indices(2)  # the frame order does not depend on the delays
    with pytest.raises(ValueError, match="prefix_delay: expected an integer >= 0"):
        loader.DataLoader(ds, CFG, stats, batch_size=3, prefix_delay=-1)


def test_loader_prefix_delay_p0_weights_the_fresh_prefix(ds, stats):
    """prefix_delay_p0 = p: d = 0 with probability p, the rest uniform over 1..D; p = 1 is all fresh, p = 0 never
    fresh; the frame order is that of the uniform draw's loader; the config refuses p outside [0, 1] or D = 0."""
    from favla.training.config import ConfigError, TrainConfig

    make = lambda p0: loader.DataLoader(ds, CFG, stats, batch_size=8, seed=3, prefix_delay=3, prefix_delay_p0=p0)
    half = np.concatenate([make(0.5).delays(s) for s in range(500)])  # 4000 draws
    freq = np.bincount(half, minlength=4) / half.size
    np.testing.assert_allclose(freq, [0.5, 1 / 6, 1 / 6, 1 / 6], atol=0.03)
    assert not np.any(np.concatenate([make(1.0).delays(s) for s in range(50)]))
    never = np.concatenate([make(0.0).delays(s) for s in range(50)])
    assert never.min() == 1 and never.max() == 3
    assert make(0.5).indices(7) == make(None).indices(7)
    np.testing.assert_array_equal(make(0.5).delays(9), make(0.5).delays(9))  # a pure function of (seed, step)
    with pytest.raises(ValueError, match="prefix_delay_p0"):
        make(1.5)
    with pytest.raises(ConfigError, match="prefix_delay_p0: expected a probability"):
        TrainConfig(prefix_delay=3, prefix_delay_p0=-0.1)
    with pytest.raises(ConfigError, match="prefix_delay is 0"):
        TrainConfig(prefix_delay_p0=0.5)


def test_stats_cli_with_config(ds_path, tmp_path, capsys, monkeypatch):
    import configs
    from favla.data import stats as cli

    cfg = configs.get_config("demo")
    out = tmp_path / "ns.json"
    assert cli.main(["--config", "demo", "--data-dir", str(ds_path), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["labels"]["config"]["window"] == cli.label_config_from_train_config(cfg).window
    assert out.is_file()
    # the config's own data_dir (./data/<task>) missing: the error gives the command that collects it
    monkeypatch.chdir(tmp_path)
    assert cli.main(["--config", "gear"]) == 2
    err = capsys.readouterr().err
    assert "data/gear: dataset directory does not exist" in err
    assert f"create it with: {configs.get_config('gear').collect_command()}" in err


def test_norm_stats_recomputed_when_dataset_changes(tmp_path):
    root = synthetic.make_synthetic_dataset(tmp_path / "d", lengths=[20, 20], image_size=8)
    a = normalize.load_or_compute(lerobot.LeRobotDataset(root))
    assert normalize.default_path(lerobot.LeRobotDataset(root)).is_file() and a.fingerprint is not None
    synthetic.make_synthetic_dataset(root, lengths=[20, 20, 30], image_size=8, seed=1)  # re-collected
    b = normalize.load_or_compute(lerobot.LeRobotDataset(root))
    assert b.fingerprint != a.fingerprint and b["state"].count == 70
    assert normalize.load(normalize.default_path(lerobot.LeRobotDataset(root))).fingerprint == b.fingerprint


def test_schema_error_image_shape(tmp_path, ds_path):
    root, _ = _broken_copy(tmp_path, ds_path)
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.images.wrist"]["shape"] = [24, 16, 3]
    info_path.write_text(json.dumps(info))
    with pytest.raises(lerobot.DatasetError, match=r"episode_000000\.parquet: column 'observation\.images\.wrist' frame 0: decoded image shape \[16, 16, 3\]"):
        lerobot.LeRobotDataset(root)


def test_other_layout_mapped_by_keys(tmp_path, ds_path, stats):
    """A v2.1 dataset with other column names and the wrench inside the state vector (ForceVLA-style)."""
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    root = tmp_path / "other"
    shutil.copytree(ds_path, root)
    ref = lerobot.LeRobotDataset(ds_path)
    info = json.loads((root / "meta/info.json").read_text())
    f = info["features"]
    f["observation.images.top"] = f.pop("observation.images.head")
    f["observation.state"]["shape"] = [13]
    f["actions"] = f.pop("action")
    del f["observation.force"], f["observation.force_count"]
    (root / "meta/info.json").write_text(json.dumps(info))
    for ep, path in enumerate(sorted((root / "data/chunk-000").glob("*.parquet"))):
        ld = ref.lowdim(ep)
        latest = transforms.force_lib.per_frame_latest(ld.force, ld.force_count)
        t = pq.read_table(path).drop_columns(["observation.force", "observation.force_count"])
        t = t.rename_columns(["observation.images.top" if c == "observation.images.head" else "actions" if c == "action" else c
                              for c in t.column_names])
        state13 = pa.array(np.concatenate([ld.state, latest], 1).tolist(), type=pa.list_(pa.float32()))
        t = t.set_column(t.schema.get_field_index("observation.state"), "observation.state", state13)
        pq.write_table(t, path)
    keys = lerobot.DatasetKeys.from_dict({
        "images": {"head": "observation.images.top", "wrist": "observation.images.wrist"},
        "state": "observation.state[0:7]", "force": "observation.state[7:13]", "force_count": None, "action": "actions",
    })
    other = lerobot.LeRobotDataset(root, keys=keys)
    ld, ld_ref = other.lowdim(1), ref.lowdim(1)
    np.testing.assert_array_equal(ld.state, ld_ref.state)
    np.testing.assert_array_equal(ld.actions, ld_ref.actions)
    np.testing.assert_array_equal(ld.force[:, 0], transforms.force_lib.per_frame_latest(ld_ref.force, ld_ref.force_count))
    assert other.force_window == 1 and (ld.force_count == 1).all()
    np.testing.assert_array_equal(other.image(1, "head", 3), ref.image(1, "head", 3))
    b = loader.DataLoader(other, CFG, stats, batch_size=3, seed=0).batch(0)
    assert b.obs.force_latest.shape == (3, 10, 6) and np.isfinite(b.obs.force_latest).all()
    with pytest.raises(lerobot.DatasetError, match=r"'observation\.state\[13:20\]' selects nothing"):
        lerobot.LeRobotDataset(root, keys=dataclasses.replace(keys, force="observation.state[13:20]"))


def test_loader_episode_subset(ds, stats):
    dl = loader.DataLoader(ds, CFG, stats, batch_size=4, seed=0, episodes=[0, 2])
    seen = {p for s in range(len(dl)) for p in dl.indices(s)}
    assert {e for e, _ in seen} == {0, 2} and len(dl) == (30 + 25) // 4
    with pytest.raises(ValueError, match="episodes"):
        loader.DataLoader(ds, CFG, stats, batch_size=4, episodes=[5])


def test_long_instruction_warns_once(stats):
    b = transforms.ObservationBuilder(dataclasses.replace(CFG, max_token_len=8), stats)
    with pytest.warns(UserWarning, match="truncated"):
        ids, mask = b.tokenize("a long instruction")
    assert mask.all() and ids.shape == (8,)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b.tokenize("a long instruction")  # cached: no second warning
        b.tokenize("fits")  # 4 bytes + bos + eos


def test_corrupt_image_error_reaches_the_consumer(tmp_path, ds_path, stats):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root, path = _broken_copy(tmp_path, ds_path)  # episode 1
    t = pq.read_table(path)
    col = t.column("observation.images.head").to_pylist()
    col[3] = {"bytes": b"\x89PNG not really", "path": None}
    t = t.set_column(t.schema.get_field_index("observation.images.head"), "observation.images.head",
                     pa.array(col, type=t.schema.field("observation.images.head").type))
    pq.write_table(t, path)
    broken = lerobot.LeRobotDataset(root)  # frame 0 of episode 0 is fine: opening succeeds
    with pytest.raises(lerobot.DatasetError, match=r"episode_000001\.parquet: column 'observation\.images\.head' frame 3: cannot decode"):
        broken.image(1, "head", 3)
    tagged = []
    dl = loader.DataLoader(broken, CFG, stats, batch_size=2, seed=0, put_fn=lambda b: tagged.append(1) or b)
    bad_step = next(s for s in range(100) if (1, 3) in dl.indices(s))
    it = dl.iterate(bad_step - 1 if bad_step else 0)
    if bad_step:
        next(it)
        assert tagged  # put_fn ran (in the background) on the good batch
    with pytest.raises(lerobot.DatasetError, match="frame 3: cannot decode"):
        next(it)
