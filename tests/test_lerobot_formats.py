"""LeRobot datasets in the layouts other tools write: mp4 video (h264, AV1), v3.0 multi-episode files, other key
names, no force, a [6] force per frame, read through ``--keys``; each is built here (PyAV's encoder, pyarrow) and
trained for a few steps, and training leaves every byte of the dataset as it was."""

from __future__ import annotations

import hashlib
import json
import pathlib
import warnings

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

av = pytest.importorskip("av")

from favla.data import lerobot, synthetic  # noqa: E402
from favla.data.force import per_frame_latest  # noqa: E402
from favla.data.hf_features import with_hf_metadata  # noqa: E402

FPS = 30
ALOHA = {"head": "observation.images.cam_high", "wrist": "observation.images.cam_left_wrist"}


def _episodes(lengths, image_size=32, seed=0):
    rng = np.random.default_rng(seed)
    return [synthetic.synthetic_episode(rng, n, image_size) for n in lengths]


def _fixed_list(x: np.ndarray) -> pa.Array:
    arr: pa.Array = pa.array(np.ascontiguousarray(x).reshape(-1))
    for n in reversed(x.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, n)
    return arr


def _encode(path: pathlib.Path, frames: np.ndarray, codec: str, fps: int = FPS) -> None:
    """Encode uint8 ``[T, h, w, 3]`` frames at ``fps`` with PyAV (frame k at k / fps; a keyframe every 4 frames, so
    random access has to seek)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=fps)
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        s.codec_context.gop_size = 4
        if codec == "libx264":
            s.options = {"crf": "12"}
        for img in frames:
            for pkt in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


def _decode_all(path: pathlib.Path) -> list[np.ndarray]:
    """Every frame of a video, in order (the reference the reader's random access must equal)."""
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]


def write_lerobot(root: pathlib.Path, eps: list[dict], *, version: str = "v2.1", video: str | None = None,
                  cams: dict[str, str] | None = None, extra_dims: int = 0, force: str | None = "window",
                  files: list[list[int]] | None = None, fps: int = FPS) -> pathlib.Path:
    """A LeRobot dataset as LeRobot lays it out: ``version`` v2.1 (a file per episode) or v3.0 (the episodes of
    each entry of ``files`` in one data file, each camera's video of all episodes in one mp4); images as PNG structs,
    or mp4 videos encoded with ``video`` (a PyAV codec); ``extra_dims`` more state/action dims (ALOHA's 14);
    ``force`` "window" ([7, 6] + count), "frame" (one [6] reading, no count) or None (no F/T column);
    ``fps`` the frame rate (info.json, timestamps, videos)."""
    cams = cams or {"head": "observation.images.head", "wrist": "observation.images.wrist"}
    h, w = eps[0]["images"]["head"].shape[1:3]
    feats: dict[str, dict] = {}
    for col in cams.values():
        feats[col] = {"dtype": "video" if video else "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]}
        if video:
            feats[col]["info"] = {"video.fps": fps, "video.codec": video, "video.pix_fmt": "yuv420p"}
    d = 7 + extra_dims
    feats["observation.state"] = {"dtype": "float32", "shape": [d], "names": None}
    feats["action"] = {"dtype": "float32", "shape": [d], "names": None}
    if force == "window":
        feats["observation.force"] = {"dtype": "float32", "shape": [7, 6], "names": None}
        feats["observation.force_count"] = {"dtype": "int64", "shape": [1], "names": None}
    elif force == "frame":
        feats["observation.force"] = {"dtype": "float32", "shape": [6], "names": None}
    for name, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                     ("index", "int64"), ("task_index", "int64")):
        feats[name] = {"dtype": dt, "shape": [1], "names": None}

    def table(i: int, ep: dict, start: int) -> pa.Table:
        n = len(ep["state"])
        pad = np.linspace(-1, 1, n * extra_dims, dtype=np.float32).reshape(n, extra_dims)
        cols: dict[str, pa.Array] = {}
        if not video:
            img_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
            for cam, col in cams.items():
                cols[col] = pa.array([{"bytes": synthetic._png(im), "path": None} for im in ep["images"][cam]],
                                     type=img_type)
        cols["observation.state"] = _fixed_list(np.concatenate([ep["state"], pad], 1))
        cols["action"] = _fixed_list(np.concatenate([ep["action"], pad], 1))
        if force == "window":
            cols["observation.force"] = _fixed_list(ep["force"])
            cols["observation.force_count"] = pa.array(np.asarray(ep["force_count"], np.int64))
        elif force == "frame":
            cols["observation.force"] = _fixed_list(per_frame_latest(ep["force"], np.asarray(ep["force_count"])))
        cols["timestamp"] = pa.array((np.arange(n) / fps).astype(np.float32))
        cols["frame_index"] = pa.array(np.arange(n, dtype=np.int64))
        cols["episode_index"] = pa.array(np.full(n, i, np.int64))
        cols["index"] = pa.array(np.arange(start, start + n, dtype=np.int64))
        cols["task_index"] = pa.array(np.zeros(n, np.int64))
        return with_hf_metadata(pa.table(cols), feats)

    starts = np.concatenate([[0], np.cumsum([len(e["state"]) for e in eps])]).astype(int)
    (root / "meta").mkdir(parents=True)
    task = "press the peg onto the plate"
    info = {"codebase_version": version, "robot_type": "aloha", "total_episodes": len(eps),
            "total_frames": int(starts[-1]), "total_tasks": 1, "chunks_size": 1000, "fps": fps,
            "splits": {"train": f"0:{len(eps)}"}, "features": feats}
    if version == "v3.0":
        files = files or [list(range(len(eps)))]
        info.update(data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                    video_path="videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4" if video else None)
        rows = []
        for f, members in enumerate(files):
            path = root / f"data/chunk-000/file-{f:03d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.concat_tables([table(i, eps[i], starts[i]) for i in members]), path)
            for i in members:
                rows.append({"episode_index": i, "tasks": [task], "length": len(eps[i]["state"]),
                             "data/chunk_index": 0, "data/file_index": f, "dataset_from_index": int(starts[i]),
                             "dataset_to_index": int(starts[i + 1]), "meta/episodes/chunk_index": 0,
                             "meta/episodes/file_index": 0})
        if video:
            for cam, col in cams.items():  # one file per camera: episodes back to back, each from its offset
                _encode(root / f"videos/{col}/chunk-000/file-000.mp4",
                        np.concatenate([e["images"][cam] for e in eps]), video, fps)
                for r in rows:
                    i = r["episode_index"]
                    r.update({f"videos/{col}/chunk_index": 0, f"videos/{col}/file_index": 0,
                              f"videos/{col}/from_timestamp": starts[i] / fps,
                              f"videos/{col}/to_timestamp": starts[i + 1] / fps})
        (root / "meta/episodes/chunk-000").mkdir(parents=True)
        rows.sort(key=lambda r: r["episode_index"])
        pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
        pq.write_table(pa.table({"task_index": pa.array([0], pa.int64()), "__index_level_0__": [task]}),
                       root / "meta/tasks.parquet")  # pandas' layout: the task string is the frame's index
        (root / "meta/stats.json").write_text("{}")
    else:
        info.update(data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                    video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
                    if video else None, total_chunks=1, total_videos=len(eps) * len(cams) if video else 0)
        for i, ep in enumerate(eps):
            path = root / f"data/chunk-000/episode_{i:06d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table(i, ep, starts[i]), path)
            if video:
                for cam, col in cams.items():
                    _encode(root / f"videos/chunk-000/{col}/episode_{i:06d}.mp4", ep["images"][cam], video, fps)
        (root / "meta/episodes.jsonl").write_text("".join(
            json.dumps({"episode_index": i, "tasks": [task], "length": len(e["state"])}) + "\n" for i, e in enumerate(eps)))
        (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": task}) + "\n")
    (root / "meta/info.json").write_text(json.dumps(info, indent=1))
    return root


def tree_digest(root: pathlib.Path) -> dict[str, str]:
    """SHA-256 of every file under ``root`` (and the set of files): what must not change when training reads it."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


_STD = dict(task="gear", variant="favla", model_size="tiny", model_overrides=("remat=False",), augment=False,
            batch_size=8, ema_decay=0.99, wandb_mode="disabled", progress_bar=False, dtype="float32", seed=0,
            peak_lr=3e-3, end_lr=3e-3, warmup_steps=10, num_train_steps=2, save_interval=1000, log_interval=1000)


def _train(tmp, data_dir, **kw):
    """Two steps of the tiny model (test_train's settings: the compiled step is shared through the cache)."""
    from favla.training.config import TrainConfig
    from favla.training.trainer import train

    cfg = TrainConfig(**dict(_STD, name="t", data_dir=str(data_dir), checkpoint_dir=str(tmp / "ckpt"), **kw))
    result = train(cfg)
    assert int(result.state.step) == 2 and np.isfinite(result.history[-1]["loss"])
    return result


# ------------------------------------------------------------------------------------------------------- video
@pytest.mark.parametrize("codec", ["libx264", "libsvtav1"])
def test_video_frames_are_the_decoded_frames_at_the_parquet_timestamps(tmp_path, codec):
    eps = _episodes([11, 9])
    root = write_lerobot(tmp_path / "v", eps, video=codec)
    ds = lerobot.LeRobotDataset(root)
    assert ds.video_cameras == ("head", "wrist")
    for e in (1, 0):
        ref = _decode_all(root / f"videos/chunk-000/observation.images.head/episode_{e:06d}.mp4")
        for t in (7, 2, 8, 0, 5):  # out of order: every read seeks to a keyframe
            np.testing.assert_array_equal(ds.image(e, "head", t), ref[t])
        err = np.abs(ds.image(e, "head", 5).astype(int) - eps[e]["images"]["head"][5]).mean()
        assert err < 12, err  # the encoder's loss, not a wrong frame
    fresh = lerobot.LeRobotDataset(root)
    assert fresh.verify() == 20
    np.testing.assert_array_equal(fresh.episode(1).images["wrist"],
                                  np.stack(_decode_all(root / "videos/chunk-000/observation.images.wrist/episode_000001.mp4")))


def test_video_out_of_step_with_its_timestamps_is_refused(tmp_path):
    root = write_lerobot(tmp_path / "v", _episodes([8]), video="libx264")
    path = root / "data/chunk-000/episode_000000.parquet"
    t = pq.read_table(path)
    ts = (np.arange(8) / FPS + 0.5 / FPS).astype(np.float32)  # half a frame late
    pq.write_table(t.set_column(t.schema.get_field_index("timestamp"), "timestamp", pa.array(ts)), path)
    with pytest.raises(lerobot.DatasetError, match=r"episode_000000\.mp4: episode 0 camera 'head': no video frame at "
                       r"0\.016667 s for frame 0 .*nearest decoded frame is at 0\.0(00000|33333) s, tolerance"):
        lerobot.LeRobotDataset(root)


def test_video_dataset_trains_and_stays_unchanged(tmp_path):
    root = write_lerobot(tmp_path / "v", _episodes([10]), video="libx264")
    before = tree_digest(root)
    _train(tmp_path, root)
    assert tree_digest(root) == before  # no stats, labels or anything else written into the dataset


# ------------------------------------------------------------------------------------------------------- v3.0
def test_v30_aloha_keys_without_force_reads_the_same_data_and_trains_pi0(tmp_path):
    eps = _episodes([9, 7, 8], seed=3)
    v3 = write_lerobot(tmp_path / "v3", eps, version="v3.0", video="libsvtav1", cams=ALOHA, extra_dims=7, force=None,
                       files=[[0, 1], [2]])
    keys = lerobot.DatasetKeys.from_dict({"images": ALOHA, "state": "observation.state[0:7]",
                                          "action": "action[0:7]", "force": None})
    ds = lerobot.LeRobotDataset(v3, keys=keys)
    assert (ds.version, ds.num_episodes, ds.total_frames, ds.has_force) == ("v3.0", 3, 24, False)
    assert [s.path.name for s in ds._segments] == ["file-000.parquet", "file-000.parquet", "file-001.parquet"]
    ref = _decode_all(v3 / "videos/observation.images.cam_high/chunk-000/file-000.mp4")  # all episodes, in order
    for e, start in ((2, 16), (1, 9), (0, 0)):
        np.testing.assert_array_equal(ds.lowdim(e).state, eps[e]["state"])
        np.testing.assert_array_equal(ds.lowdim(e).actions, eps[e]["action"])
        assert not ds.lowdim(e).force.any() and not ds.lowdim(e).force_count.any()
        for t in (len(eps[e]["state"]) - 1, 0, 3):
            np.testing.assert_array_equal(ds.image(e, "head", t), ref[start + t])
    assert ds.instruction(2) == "press the peg onto the plate" and ds.verify() == 24

    with pytest.raises(lerobot.DatasetError, match=r"features has no 'observation\.images\.head' .*map it with --keys "
                       r"'\{\"images\": \{\"CAMERA\": \"COLUMN\""):
        lerobot.LeRobotDataset(v3)
    with pytest.raises(lerobot.DatasetError, match=r"features has no 'observation\.force' \(the force column\).*"
                       r"--keys '\{\"force\": \"COLUMN\"\}', or pass '\{\"force\": null\}'"):
        lerobot.LeRobotDataset(v3, keys=lerobot.DatasetKeys.from_dict({"images": ALOHA}))
    with pytest.raises(lerobot.DatasetError, match=r"no force column .* variant 'favla' reads F/T data; map .* with "
                       r"--keys '\{\"force\": \"COLUMN\"\}', or train the pi0 baseline \(--config gear_pi0\)"):
        _train(tmp_path / "favla", v3, keys=keys)
    before = tree_digest(v3)
    result = _train(tmp_path / "pi0", v3, keys=keys, variant="pi0")
    assert tree_digest(v3) == before
    saved = json.loads((result.checkpoint_dir / "train_config.json").read_text())
    cfg = saved.get("train_config", saved)
    assert cfg["keys"]["images"] == [list(p) for p in ALOHA.items()] and cfg["keys"]["force"] is None


def test_keys_flag_of_favla_train_reaches_the_config():
    from favla import train as train_cli
    from favla.training.config import TrainConfig

    cfg, _ = train_cli.parse_args(["--config", "gear_pi0", "--keys", json.dumps(
        {"images": ALOHA, "state": "observation.state[0:7]", "force": None})])
    assert cfg.keys.images == tuple(ALOHA.items()) and cfg.keys.force is None and cfg.keys.action == "action"
    assert TrainConfig.from_dict(json.loads(cfg.to_json())) == cfg
    with pytest.raises(SystemExit):
        train_cli.parse_args(["--config", "gear_pi0", "--keys", '{"forces": null}'])


# ------------------------------------------------------------------------------------------------------ force
def test_per_frame_force_without_count_is_a_one_sample_window(tmp_path):
    eps = _episodes([10], seed=5)
    root = write_lerobot(tmp_path / "f6", eps, force="frame")
    with pytest.warns(UserWarning, match=r"'observation\.force' holds one F/T reading per frame: the force adapter "
                      r"and labels see a single sample per frame at the frame rate \(30 Hz\)"):
        ds = lerobot.LeRobotDataset(root)
    ld = ds.lowdim(0)
    assert ds.force_window == 1 and ds.sensor_rate_hz == 30 and (ld.force_count == 1).all()
    np.testing.assert_array_equal(ld.force[:, 0], per_frame_latest(eps[0]["force"], np.asarray(eps[0]["force_count"])))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        before = tree_digest(root)
        _train(tmp_path, root)
    assert tree_digest(root) == before

    window = write_lerobot(tmp_path / "w", eps)
    info = json.loads((window / "meta/info.json").read_text())
    del info["features"]["observation.force_count"]
    (window / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(lerobot.DatasetError, match=r"features has no 'observation\.force_count' \(the force count "
                       r"column\).*--keys '\{\"force_count\": \"COLUMN\"\}', or pass '\{\"force_count\": null\}'"):
        lerobot.LeRobotDataset(window)


# ------------------------------------------------------------------------------------------------------ frame rate
def test_a_foreign_frame_rate_reads_with_one_warning_and_a_bad_one_is_refused(tmp_path, recwarn):
    """ALOHA records at 50 fps: a LeRobot dataset without the favla fields reads at its own rate, with one warning
    (per dataset and rate) of what the model assumes; an fps that is not a positive number is refused in one line.
    (sim_tasks.collect's own datasets must be exactly 30 fps: test_reliability_data.)"""
    eps = _episodes([6], seed=7)
    root = write_lerobot(tmp_path / "aloha50", eps, fps=50)
    with pytest.warns(UserWarning) as got:
        ds = lerobot.LeRobotDataset(root)
    (w,) = [str(x.message) for x in got if "fps 50" in str(x.message)]
    assert w.startswith(f"{root / 'meta' / 'info.json'}: fps 50, read at its own rate") and "\n" not in w
    assert "H/50 s (not H/30 s)" in w and "10 frames by default) 200 ms (not 333 ms)" in w and "run at 30 Hz" in w
    assert ds.fps == 50.0 and not ds.sim_collected and ds.num_episodes == 1
    np.testing.assert_array_equal(ds.lowdim(0).actions, eps[0]["action"])
    recwarn.clear()
    lerobot.LeRobotDataset(root)  # the same dataset again (stats, training, verify): no second warning
    assert not [x for x in recwarn if "read at its own rate" in str(x.message)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # 30 fps is what the code assumes: nothing to warn about
        lerobot.LeRobotDataset(write_lerobot(tmp_path / "at30", eps))
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    for bad in (0, -5, "fast", None, True, float("nan")):
        info_path.write_text(json.dumps({**info, "fps": bad}))
        with pytest.raises(lerobot.DatasetError) as e:
            lerobot.LeRobotDataset(root)
        assert str(e.value) == (f"{info_path}: fps {bad!r} must be a positive number of frames per second (the rate "
                                "the episodes were recorded at); correct it in info.json")
