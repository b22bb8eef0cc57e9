"""Reader for LeRobot datasets (v2.0, v2.1 and v3.0; images in parquet or mp4 video), with up-front validation.

Layouts::

    v2.0 / v2.1 (one file per episode; what ``python -m sim_tasks.collect`` writes)
      meta/info.json        codebase_version, fps, features {name: {dtype, shape, names}}, data_path, video_path
      meta/episodes.jsonl   {"episode_index": i, "tasks": [str], "length": n, ...}
      meta/tasks.jsonl      {"task_index": k, "task": str}
      data/chunk-000/episode_000000.parquet
      videos/chunk-000/<video_key>/episode_000000.mp4          (``video`` features)
    v3.0 (many episodes per file, lerobot >= 0.4)
      meta/info.json        data_path "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", video_path
                            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
      meta/episodes/chunk-000/file-000.parquet   one row per episode: episode_index, tasks, length,
                            data/chunk_index, data/file_index, dataset_from_index, dataset_to_index,
                            videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp}
      meta/tasks.parquet    task_index and the task string (column ``task``, or the pandas index)

Which columns hold what is a :class:`DatasetKeys` (``--keys`` on the command line), so any dataset with cameras,
a state and an action can be read; the F/T column is optional (``force=None``: only the ``pi0`` variant trains on
such data, ``favla.training.data`` refuses the others).

Validation happens in the constructor and fails with :class:`DatasetError`, one line naming the file, the field
and, for a column the mapping does not find, the ``--keys`` flag that maps it: ``info.json`` version and features
(dtype, shape) of every mapped column, the episode table, every data file exists and is a readable parquet file (a
truncated file is reported as such), the mapped columns are present with the right nesting, each episode's row
count equals its ``length`` (each ``episode_index`` once, 0..N-1), ``fps`` is a positive number (and, for a dataset
``sim_tasks.collect`` wrote, i.e. one whose ``info.json`` has the ``favla`` fields, ``fps`` and the F/T
``sensor_rate_hz`` are exactly the rates the code's timing assumes, :data:`FPS` and :data:`SENSOR_RATE_HZ`; any
other dataset is read at its own rate with a one-time warning of what the model assumes), every low-dimensional
column's per-frame shape,
dtype, finiteness and range (actions within the limits ``info.json`` states, every value within
+-:data:`VALUE_LIMIT`), and every video file exists. ``info.json`` is the commit point of an append: one
``episodes.jsonl`` entry past its ``total_episodes`` (a collection killed between the two writes) is left out with a
warning, and a dataset with fewer episodes than its collection requested warns. Images are PNG structs ``{bytes, path}`` decoded with Pillow, or video frames decoded with PyAV (the
FFmpeg bindings: h264, AV1 through libdav1d, and whatever else the wheel's FFmpeg has; chosen over torchcodec because
it needs no torch). A video frame is addressed by the parquet ``timestamp`` (plus the episode's ``from_timestamp``
in a v3.0 file) and must match a decoded frame's presentation time within ``video_tolerance_s``, else the read fails
naming the file and both times: a video out of step with its parquet is never silently read off by a frame.

Nothing is ever written into the dataset directory: derived files (norm stats, labels) go to
:func:`derived_dir`, a cache folder keyed by the dataset's :meth:`LeRobotDataset.fingerprint`.

Caching: low-dimensional arrays of every episode are read once at construction (small). Compressed image bytes and
decoded frames are kept in byte-budgeted LRU caches (``image_cache_bytes``, default 1 GiB decoded), so small datasets
end up fully in memory and large ones stream from disk. A video frame that is not cached is decoded from the
keyframe before it, and every frame decoded on the way is cached. All caches are thread-safe (the loader prefetches
in threads).
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import io
import json
import os
import pathlib
import threading
import time
import warnings
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from jaxtyping import Float, Int, UInt8
from PIL import Image

from favla.data.keys import KEYS_FLAG, DatasetKeys, KeysError, split_spec  # noqa: F401 - re-exported

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
FPS = 30  # frame (control) rate the pipeline assumes: the runtime's cycles, label windows, traces' time axis
SENSOR_RATE_HZ = 200  # F/T sample rate force_latest's window is sized for (model configs' force_latest_len)
VALUE_LIMIT = 1e6  # any low-dim value beyond +-VALUE_LIMIT (m, rad, N, N m) is corrupt, whatever the column
_RATE_WARNED: set[tuple[str, float]] = set()  # (dataset root, fps): foreign frame rates already warned about
VERIFIED_DIR = "verified"  # cache_dir()/verified/<hash of the dataset path>.json: the last full verify()
_split_spec = split_spec


class DatasetError(ValueError):
    """A dataset does not match the expected schema; the message names the file and the field."""


class DatasetNotFoundError(DatasetError, FileNotFoundError):
    """The dataset directory or its ``meta/info.json`` does not exist."""


def _int_field(value: Any, field: str, where: Any, minimum: int = 0) -> int:
    """``value`` as an integer >= ``minimum`` (JSON ints only: not bools, strings or fractions), else DatasetError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or value < minimum:
        raise DatasetError(f"{where}: {field} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _float_field(value: Any, field: str, where: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise DatasetError(f"{where}: {field} must be a finite number, got {value!r}")
    return float(value)


def derived_dir(fingerprint: str) -> pathlib.Path:
    """Where files derived from a dataset (norm stats, force-variance labels) are kept: ``favla.cache.cache_dir()
    / "datasets" / <fingerprint>``, outside the dataset, so reading a dataset never changes it."""
    from favla.cache import cache_dir

    return cache_dir() / "datasets" / fingerprint


@dataclasses.dataclass(frozen=True)
class LowDim:
    """The low-dimensional (non-image) columns of one episode, as numpy arrays (raw units)."""

    state: Float[np.ndarray, "T s"]
    actions: Float[np.ndarray, "T a"]
    force: Float[np.ndarray, "T k 6"]  # sensor-rate samples per frame, zero padded at the end (zeros: no F/T data)
    force_count: Int[np.ndarray, " T"]  # valid rows of ``force`` per frame (all 0 without F/T data)
    task_index: int

    @property
    def length(self) -> int:
        return int(self.state.shape[0])


@dataclasses.dataclass(frozen=True)
class Episode:
    """A fully decoded episode (images decoded for every frame)."""

    index: int
    instruction: str
    images: dict[str, UInt8[np.ndarray, "T h w 3"]]
    lowdim: LowDim

    @property
    def length(self) -> int:
        return self.lowdim.length


@dataclasses.dataclass(frozen=True)
class _Segment:
    """Where one episode's rows are: ``path`` rows ``start:stop``."""

    path: pathlib.Path
    start: int
    stop: int


@dataclasses.dataclass(frozen=True)
class _VideoSegment:
    """Where one episode's frames of one camera are: ``path`` from ``from_ts`` seconds on."""

    path: pathlib.Path
    from_ts: float


class _LRU:
    """Byte-budgeted LRU cache, thread-safe."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._data: collections.OrderedDict[Any, tuple[Any, int]] = collections.OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            hit = self._data.get(key)
            if hit is None:
                return None
            self._data.move_to_end(key)
            return hit[0]

    def put(self, key, value, nbytes: int) -> None:
        if nbytes > self.max_bytes:
            return
        with self._lock:
            if key in self._data:
                return
            self._data[key] = (value, nbytes)
            self._bytes += nbytes
            while self._bytes > self.max_bytes and self._data:
                _, (_, n) = self._data.popitem(last=False)
                self._bytes -= n


def _read_jsonl(path: pathlib.Path) -> list[dict]:
    if not path.is_file():
        raise DatasetError(f"{path}: file not found (required by the LeRobot v2 layout)")
    rows = []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise DatasetError(f"{path}:{lineno}: invalid JSON ({e})") from None
    return rows


def _read_parquet(path: pathlib.Path, columns: list[str] | None = None) -> pa.Table:
    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as e:
        raise DatasetError(f"{path}: not a readable parquet file (truncated or corrupt?): {e}") from None


def _column_to_numpy(col: pa.ChunkedArray | pa.Array, where: str) -> np.ndarray:
    """Convert a (possibly nested) list column to a dense numpy array ``[rows, *per_frame_shape]``."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if arr.null_count:
        raise DatasetError(f"{where}: {arr.null_count} null value(s)")
    rows = len(arr)
    shape: list[int] = [rows]
    while pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type) or pa.types.is_fixed_size_list(arr.type):
        if pa.types.is_fixed_size_list(arr.type):
            n = arr.type.list_size
        else:
            lens = np.diff(np.asarray(arr.offsets))
            if len(lens) and not np.all(lens == lens[0]):
                raise DatasetError(
                    f"{where}: ragged per-frame lists (lengths {sorted(set(lens.tolist()))[:5]}); expected a fixed shape"
                )
            n = int(lens[0]) if len(lens) else 0
        arr = arr.flatten()  # respects a sliced array's offset
        if arr.null_count:
            raise DatasetError(f"{where}: {arr.null_count} null value(s) inside lists")
        shape.append(n)
    if not (pa.types.is_integer(arr.type) or pa.types.is_floating(arr.type) or pa.types.is_boolean(arr.type)):
        raise DatasetError(f"{where}: expected numeric values, got arrow type {arr.type}")
    return np.asarray(arr.to_numpy(zero_copy_only=False)).reshape(shape)


def _hwc(shape: tuple[int, ...], names: Any) -> tuple[int, int, int] | None:
    """``[H, W, 3]`` of an image/video feature declared as HWC or CHW (LeRobot writes both); None if neither."""
    if len(shape) != 3:
        return None
    if isinstance(names, (list, tuple)) and len(names) == 3 and str(names[0]).lower() in ("c", "channel", "channels"):
        return (shape[1], shape[2], shape[0]) if shape[0] == 3 else None
    if shape[2] == 3:
        return shape  # type: ignore[return-value]
    if shape[0] == 3:
        return (shape[1], shape[2], shape[0])
    return None


class LeRobotDataset:
    """A LeRobot dataset on disk (see the module docstring).

    Args:
      root: dataset directory (holds ``meta/`` and ``data/``).
      keys: column mapping (defaults match ``sim_tasks.collect``).
      image_cache_bytes: budget of the decoded-frame LRU cache.
      bytes_cache_bytes: budget of the compressed PNG-bytes LRU cache.
      video_tolerance_s: largest difference between a frame's parquet timestamp and the presentation time of the
        video frame read for it (LeRobot's own default, 1e-4 s).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        keys: DatasetKeys = DatasetKeys(),
        image_cache_bytes: int = 1 << 30,
        bytes_cache_bytes: int = 1 << 30,
        video_tolerance_s: float = 1e-4,
    ):
        self.root = pathlib.Path(root)
        self.keys = keys
        self.video_tolerance_s = float(video_tolerance_s)
        self._frames = _LRU(image_cache_bytes)
        self._bytes = _LRU(bytes_cache_bytes)
        try:
            self._validate_meta()
            self._read_episodes()
            self._locate_data()
            self._lowdim: list[LowDim] = self._read_all_lowdim()
        except DatasetError:
            raise
        except (TypeError, ValueError, KeyError, AttributeError, IndexError, OverflowError) as e:
            # a field of the wrong type somewhere the checks above do not name: still one error naming the dataset
            raise DatasetError(f"{self.root / 'meta'}: malformed metadata ({type(e).__name__}: {e})") from None
        lengths = np.array([ld.length for ld in self._lowdim], dtype=np.int64)
        self.episode_lengths: Int[np.ndarray, " E"] = lengths
        self.episode_starts: Int[np.ndarray, " E"] = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        for cam in self.camera_names:  # decode one frame per camera now: a wrong image shape fails up front
            self.image(0, cam, 0)

    # ------------------------------------------------------------------ validation
    def _missing(self, name: str, role: str, field: str, extra: str = "") -> DatasetError:
        feats = self.info["features"]
        example = {"images": None}.get(field, "COLUMN")
        flag = (f"{KEYS_FLAG} '{{\"images\": {{\"CAMERA\": \"COLUMN\", ...}}}}'" if field == "images"
                else self.keys.flag(field, example))
        return DatasetError(f"{self.info_path}: features has no {name!r} (the {role} column); available: "
                            f"{sorted(feats)}; map it with {flag}{extra}")

    def _feature(self, name: str, role: str, field: str, extra: str = "") -> dict:
        feats = self.info["features"]
        if name not in feats:
            raise self._missing(name, role, field, extra)
        feat = feats[name]
        if not isinstance(feat, dict) or "dtype" not in feat or "shape" not in feat:
            raise DatasetError(f"{self.info_path}: features[{name!r}] must have 'dtype' and 'shape'")
        return feat

    def _validate_meta(self) -> None:
        if not self.root.is_dir():
            raise DatasetNotFoundError(f"{self.root}: dataset directory does not exist")
        self.info_path = self.root / "meta" / "info.json"
        if not self.info_path.is_file():
            raise DatasetNotFoundError(f"{self.info_path}: not found (not a LeRobot dataset directory)")
        try:
            self.info: dict = json.loads(self.info_path.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{self.info_path}: invalid JSON ({e})") from None
        for field in ("codebase_version", "fps", "features", "data_path", "total_episodes", "total_frames"):
            if field not in self.info:
                raise DatasetError(f"{self.info_path}: missing required field {field!r}")
        version = self.info["codebase_version"]
        if version not in SUPPORTED_VERSIONS:
            raise DatasetError(
                f"{self.info_path}: codebase_version {version!r} is not supported (expected one of {SUPPORTED_VERSIONS})"
            )
        self.version = str(version)
        self.chunks_size = _int_field(self.info.get("chunks_size", 1000), "chunks_size", self.info_path, minimum=1)
        extras = self.info.get("favla", {}) or {}
        if not isinstance(extras, dict):
            raise DatasetError(f"{self.info_path}: 'favla' must be an object, got {type(extras).__name__}")
        self.extras: dict = dict(extras)
        # the favla fields mark a dataset sim_tasks.collect (or favla.data.synthetic) wrote at the code's rates
        self.sim_collected: bool = "favla" in self.info
        self.fps = self._check_rates()
        rate = None
        if extras.get("sensor_rate_hz") is not None:
            rate = _float_field(extras["sensor_rate_hz"], "favla.sensor_rate_hz", self.info_path)
        if rate is not None and rate != SENSOR_RATE_HZ:
            raise DatasetError(f"{self.info_path}: favla.sensor_rate_hz {extras['sensor_rate_hz']!r}, but the models' "
                               f"force_latest window is sized for {SENSOR_RATE_HZ} Hz F/T samples "
                               f"(favla.data.lerobot.SENSOR_RATE_HZ); recollect at {SENSOR_RATE_HZ} Hz")
        requested = extras.get("episodes_requested")
        self.episodes_requested: int | None = (None if requested is None else
                                               _int_field(requested, "favla.episodes_requested", self.info_path))
        k = self.keys

        # Images: parquet PNG structs ("image") or mp4 files ("video").
        self.image_shapes: dict[str, tuple[int, int, int]] = {}
        self.video_cameras: tuple[str, ...] = ()
        video = []
        for cam, col in k.images:
            feat = self._feature(col, f"{cam!r} camera image", "images")
            if feat["dtype"] not in ("image", "video"):
                raise DatasetError(f"{self.info_path}: features[{col!r}].dtype is {feat['dtype']!r}, expected 'image' "
                                   "or 'video'")
            shape = _hwc(tuple(int(s) for s in feat["shape"]), feat.get("names"))
            if shape is None:
                raise DatasetError(f"{self.info_path}: features[{col!r}].shape {list(feat['shape'])} is not [H, W, 3] "
                                   "or [3, H, W]")
            self.image_shapes[cam] = shape
            if feat["dtype"] == "video":
                video.append(cam)
                if not self.info.get("video_path"):
                    raise DatasetError(f"{self.info_path}: features[{col!r}] is a video but video_path is "
                                       f"{self.info.get('video_path')!r}")
        self.video_cameras = tuple(video)

        self._decl_shapes: dict[str, tuple[int, ...]] = {}

        def vec_feature(spec: str, role: str, kinds: str, field: str, extra: str = "") -> tuple[int, ...]:
            col, sl = split_spec(spec)
            feat = self._feature(col, role, field, extra)
            dt = str(feat["dtype"])
            ok = (("float" in dt) and "f" in kinds) or (("int" in dt or dt == "bool") and "i" in kinds)
            if not ok:
                raise DatasetError(
                    f"{self.info_path}: features[{col!r}].dtype is {dt!r}, expected {'a float' if kinds == 'f' else 'an int'} "
                    f"type (the {role} column; map another with {self.keys.flag(field)})"
                )
            shape = tuple(int(s) for s in feat["shape"])
            self._decl_shapes[col] = shape
            if sl is not None:
                n = len(range(*sl.indices(shape[-1]))) if shape else 0
                if n == 0:
                    raise DatasetError(f"{self.info_path}: {spec!r} selects nothing of features[{col!r}].shape {list(shape)}")
                shape = shape[:-1] + (n,)
            return shape

        state_shape = vec_feature(k.state, "state", "f", "state")
        action_shape = vec_feature(k.action, "action", "f", "action")
        for col, shape in ((k.state, state_shape), (k.action, action_shape)):
            if len(shape) != 1:
                raise DatasetError(f"{self.info_path}: features[{col!r}].shape {list(shape)} must be 1-D (select a "
                                   f"slice with \"column[a:b]\")")
        self.state_dim, self.action_dim = state_shape[0], action_shape[0]

        # Force: a [K, 6] window per frame (with a valid-row count), a single [6] reading, or none at all.
        self.has_force = k.force is not None
        self._force_count_col: str | None = k.force_count
        if self.has_force:
            force_shape = vec_feature(k.force, "force", "f", "force",
                                      extra=", or pass '{\"force\": null}' for a dataset without F/T data (pi0 only)")
            if force_shape == (6,):
                self.force_window = 1
            elif len(force_shape) == 2 and force_shape[1] == 6:
                self.force_window = force_shape[0]
            else:
                raise DatasetError(f"{self.info_path}: features[{k.force!r}].shape {list(force_shape)}, expected "
                                   f"[K, 6] or [6] (select the 6 F/T channels with \"column[a:b]\" in {KEYS_FLAG})")
            self._force_shape = force_shape
            if k.force_count is not None and k.force_count not in self.info["features"] and self.force_window == 1:
                self._force_count_col = None  # one reading per frame needs no count
            if self._force_count_col is not None:
                shape = vec_feature(self._force_count_col, "force count", "i", "force_count",
                                    extra=", or pass '{\"force_count\": null}' if every row of the force window is valid")
                if shape not in ((), (1,)):
                    raise DatasetError(f"{self.info_path}: features[{k.force_count!r}].shape {list(shape)}, expected [1]")
            if self.force_window == 1:
                warnings.warn(f"{self.info_path}: {k.force!r} holds one F/T reading per frame: the force adapter and "
                              f"labels see a single sample per frame at the frame rate ({self.fps:g} Hz), not a "
                              "sensor-rate window", stacklevel=3)
        else:
            self.force_window = 1
            self._force_shape = (6,)
            self._force_count_col = None
        # one reading per frame (no stated sensor rate): the samples come at the frame rate
        self.sensor_rate_hz: float | None = (rate if rate is not None
                                             else self.fps if self.has_force and self.force_window == 1 else None)
        if k.task not in self.info["features"]:
            raise self._missing(k.task, "task index", "task")
        if self.video_cameras and k.timestamp not in self.info["features"]:
            raise self._missing(k.timestamp, "timestamp (addresses the video frames)", "timestamp")

    def _check_rates(self) -> float:
        """``info.json``'s ``fps`` as a float: any positive number, and exactly :data:`FPS` for a dataset with the
        ``favla`` fields (``sim_tasks.collect``'s, whose timing the code assumes). A foreign rate warns once per
        dataset and rate: the model then runs on frames, not seconds."""
        fps = self.info["fps"]
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (0 < fps < float("inf")):
            raise DatasetError(f"{self.info_path}: fps {fps!r} must be a positive number of frames per second "
                               f"(the rate the episodes were recorded at); correct it in info.json")
        if self.sim_collected:
            if float(fps) != FPS:
                raise DatasetError(f"{self.info_path}: fps {fps!r}, but sim_tasks.collect data runs at {FPS} "
                                   f"frames/s (favla.data.lerobot.FPS: control cycles, label windows, the sim "
                                   f"evaluation); recollect it with sim_tasks.collect")
            return float(fps)
        key = (str(self.root.resolve()), float(fps))
        if float(fps) != FPS and key not in _RATE_WARNED:
            _RATE_WARNED.add(key)
            f = float(fps)
            warnings.warn(
                f"{self.info_path}: fps {f:g}, read at its own rate; the model counts frames, not seconds, and its "
                f"timing was designed for {FPS} fps: an action chunk of H frames and the variance labels' window span "
                f"H/{f:g} s (not H/{FPS} s), the force history (force_history_len, 10 frames by default) "
                f"{10 / f * 1e3:.0f} ms (not {10 / FPS * 1e3:.0f} ms), the latest-force window (force_latest_len, 10 "
                f"F/T samples by default) 50 ms at {SENSOR_RATE_HZ} Hz ({10 / f * 1e3:.0f} ms with one reading per "
                f"frame); favla.evaluate's sim and favla.serve's real-time clock run at {FPS} Hz, so step the robot "
                f"at {f:g} Hz through the synchronous mode", stacklevel=4)
        return float(fps)

    def _read_episodes(self) -> None:
        """``self.episodes`` (dicts with at least episode_index and length, sorted) and ``self.tasks``."""
        meta = self.root / "meta"
        if self.version == "v3.0":
            self._episodes_where = meta / "episodes"
            files = sorted(self._episodes_where.glob("chunk-*/file-*.parquet"))
            if not files:
                raise DatasetError(f"{self._episodes_where}: no chunk-*/file-*.parquet (the v3.0 episode table)")
            rows: list[dict] = []
            for path in files:
                rows += _read_parquet(path).drop_columns(
                    [c for c in pq.read_schema(path).names if c.startswith("stats/")]).to_pylist()
            need = ["episode_index", "length", "data/chunk_index", "data/file_index"]
            for cam in self.video_cameras:
                col = dict(self.keys.images)[cam]
                need += [f"videos/{col}/chunk_index", f"videos/{col}/file_index", f"videos/{col}/from_timestamp"]
            for row in rows:
                for field in need:
                    if row.get(field) is None:
                        raise DatasetError(f"{self._episodes_where}: episode {row.get('episode_index')} has no "
                                           f"{field!r}")
            self.episodes = rows
            tasks_path = meta / "tasks.parquet"
            if not tasks_path.is_file():
                raise DatasetError(f"{tasks_path}: file not found (required by the LeRobot v3.0 layout)")
            t = _read_parquet(tasks_path)
            text = next((c for c in ("task", "__index_level_0__") if c in t.column_names), None)
            if "task_index" not in t.column_names or text is None:
                raise DatasetError(f"{tasks_path}: expected columns 'task_index' and 'task' (or the pandas index), "
                                   f"got {t.column_names}")
            self.tasks = {int(i): str(s) for i, s in zip(t.column("task_index").to_pylist(), t.column(text).to_pylist())}
        else:
            self._episodes_where = meta / "episodes.jsonl"
            self.episodes = _read_jsonl(self._episodes_where)
            for i, ep in enumerate(self.episodes):
                if not isinstance(ep, dict):
                    raise DatasetError(f"{self._episodes_where}: line {i + 1} is not an object")
                for field in ("episode_index", "length"):
                    if field not in ep:
                        raise DatasetError(f"{self._episodes_where}: line {i + 1} has no {field!r}")
                    ep[field] = _int_field(ep[field], field, f"{self._episodes_where}: line {i + 1}")
            self.tasks = {int(t["task_index"]): str(t["task"]) for t in _read_jsonl(meta / "tasks.jsonl")}
        ep_path = self._episodes_where
        line = "line" if self.version != "v3.0" else "row"
        seen: dict[int, int] = {}
        for i, ep in enumerate(self.episodes):
            idx = _int_field(ep["episode_index"], "episode_index", f"{ep_path}: {line} {i + 1}")
            if idx in seen:
                raise DatasetError(f"{ep_path}: episode_index {idx} appears twice ({line}s {seen[idx]} and {i + 1}); "
                                   f"remove the duplicate {line}")
            seen[idx] = i + 1
        self.episodes.sort(key=lambda e: int(e["episode_index"]))
        total = _int_field(self.info["total_episodes"], "total_episodes", self.info_path)
        _int_field(self.info["total_frames"], "total_frames", self.info_path)
        # info.json is the commit point of an append (sim_tasks.collect writes episodes.jsonl, then info.json): a
        # writer killed between the two leaves exactly one entry past total_episodes, not yet part of the dataset.
        self.uncommitted: list[dict] = []
        if len(self.episodes) == total + 1 and int(self.episodes[-1]["episode_index"]) == total:
            self.uncommitted = self.episodes[-1:]
            self.episodes = self.episodes[:-1]
            warnings.warn(f"{ep_path}: episode {total} is not in info.json yet (a collection was interrupted while "
                          f"adding it); reading the {total} committed episodes (sim_tasks.collect --resume "
                          "continues the collection)", stacklevel=4)
        if len(self.episodes) != total:
            raise DatasetError(
                f"{ep_path}: {len(self.episodes)} episodes but info.json total_episodes = {self.info['total_episodes']}"
            )
        if [int(e["episode_index"]) for e in self.episodes] != list(range(total)):
            gaps = sorted(set(range(total)) - set(seen))[:5]
            raise DatasetError(f"{ep_path}: episode_index must run 0..{total - 1}; missing {gaps}")
        if len(self.episodes) == 0:
            raise DatasetError(f"{ep_path}: dataset has no episodes")
        for ep in self.episodes:
            if _int_field(ep["length"], "length", f"{ep_path}: episode {ep['episode_index']}") < 1:
                raise DatasetError(f"{ep_path}: episode {ep['episode_index']} has length {ep['length']} (must be >= 1)")
        if self.episodes_requested is not None and total < self.episodes_requested:
            warnings.warn(f"{self.info_path}: {total} of the {self.episodes_requested} episodes its collection "
                          f"asked for (interrupted?); `python -m sim_tasks.collect ... --out {self.root} --resume` "
                          "completes it", stacklevel=4)
        total = sum(int(e["length"]) for e in self.episodes)
        if total != int(self.info["total_frames"]):
            raise DatasetError(f"{ep_path}: lengths sum to {total} but info.json total_frames = {self.info['total_frames']}")

    def _needed_columns(self) -> list[str]:
        k = self.keys
        cols = [col for cam, col in k.images if cam not in self.video_cameras]
        cols += [split_spec(c)[0] for c in (k.state, k.action)] + [k.task]
        cols += [split_spec(k.force)[0]] if self.has_force else []
        cols += [self._force_count_col] if self._force_count_col is not None else []
        cols += [k.timestamp] if self.video_cameras else []
        return list(dict.fromkeys(cols))

    def _check_schema(self, path: pathlib.Path) -> pa.Schema:
        """Readable footer, mapped columns present, image columns PNG structs; the file's arrow schema."""
        try:
            schema = pq.ParquetFile(path).metadata.schema.to_arrow_schema()
        except (pa.ArrowException, OSError) as e:
            raise DatasetError(f"{path}: not a readable parquet file (truncated or corrupt?): {e}") from None
        k = self.keys
        field_of = {col: "images" for _, col in k.images}
        field_of.update({split_spec(k.state)[0]: "state", split_spec(k.action)[0]: "action", k.task: "task",
                         k.timestamp: "timestamp"})
        if self.has_force:
            field_of[split_spec(k.force)[0]] = "force"
        if self._force_count_col is not None:
            field_of[self._force_count_col] = "force_count"
        for col in self._needed_columns():
            if schema.get_field_index(col) < 0:
                field = field_of.get(col, "images")
                flag = (f"{KEYS_FLAG} '{{\"images\": {{\"CAMERA\": \"COLUMN\"}}}}'" if field == "images"
                        else self.keys.flag(field))
                raise DatasetError(f"{path}: column {col!r} missing; columns are {schema.names} (map the {field} "
                                   f"column with {flag})")
        for cam, col in k.images:
            if cam in self.video_cameras:
                continue
            t = schema.field(col).type
            if not (pa.types.is_struct(t) and t.get_field_index("bytes") >= 0):
                raise DatasetError(f"{path}: column {col!r} has type {t}, expected struct<bytes, path> (PNG image)")
        return schema

    def _locate_data(self) -> None:
        """``self._segments`` (rows of each episode) and ``self._videos`` (video file of each camera and episode)."""
        self._segments: list[_Segment] = []
        self._schemas: dict[pathlib.Path, pa.Schema] = {}
        ep_where = self._episodes_where
        data_path = str(self.info["data_path"])
        if self.version == "v3.0":
            by_file: dict[pathlib.Path, np.ndarray] = {}
            for ep in self.episodes:
                idx = int(ep["episode_index"])
                path = self.root / data_path.format(chunk_index=int(ep["data/chunk_index"]),
                                                    file_index=int(ep["data/file_index"]))
                if not path.is_file():
                    raise DatasetError(f"{path}: parquet file for episode {idx} not found (data_path {data_path!r}, "
                                       f"{ep_where})")
                if path not in by_file:
                    self._schemas[path] = self._check_schema(path)
                    if "episode_index" not in self._schemas[path].names:
                        raise DatasetError(f"{path}: column 'episode_index' missing (a v3.0 data file holds several "
                                           "episodes and names each row's)")
                    by_file[path] = _column_to_numpy(_read_parquet(path, ["episode_index"]).column(0),
                                                     f"{path}: column 'episode_index'").reshape(-1)
                rows = np.flatnonzero(by_file[path] == idx)
                n = int(ep["length"])
                if len(rows) != n or (n and rows[-1] - rows[0] + 1 != n):
                    raise DatasetError(f"{path}: {len(rows)} rows of episode {idx} (contiguous: "
                                       f"{bool(len(rows)) and rows[-1] - rows[0] + 1 == len(rows)}) but {ep_where} "
                                       f"says its length is {n}")
                self._segments.append(_Segment(path, int(rows[0]), int(rows[0]) + n))
        else:
            for ep in self.episodes:
                idx = int(ep["episode_index"])
                path = self.root / data_path.format(episode_chunk=idx // self.chunks_size, episode_index=idx)
                if not path.is_file():
                    raise DatasetError(f"{path}: parquet file for episode {idx} not found (data_path {data_path!r})")
                self._schemas[path] = self._check_schema(path)
                rows = pq.ParquetFile(path).metadata.num_rows
                if rows != int(ep["length"]):
                    raise DatasetError(f"{path}: {rows} rows but {ep_where} says episode {idx} has length {ep['length']}")
                self._segments.append(_Segment(path, 0, rows))
        self.parquet_paths: list[pathlib.Path] = [s.path for s in self._segments]

        self._videos: dict[str, list[_VideoSegment]] = {}
        video_path = str(self.info.get("video_path") or "")
        for cam in self.video_cameras:
            col = dict(self.keys.images)[cam]
            segs = []
            for ep in self.episodes:
                idx = int(ep["episode_index"])
                if self.version == "v3.0":
                    rel = video_path.format(video_key=col, chunk_index=int(ep[f"videos/{col}/chunk_index"]),
                                            file_index=int(ep[f"videos/{col}/file_index"]))
                    from_ts = float(ep[f"videos/{col}/from_timestamp"])
                else:
                    rel = video_path.format(episode_chunk=idx // self.chunks_size, video_key=col, episode_index=idx)
                    from_ts = 0.0
                path = self.root / rel
                if not path.is_file():
                    raise DatasetError(f"{path}: video of camera {cam!r} ({col!r}) for episode {idx} not found "
                                       f"(video_path {video_path!r})")
                segs.append(_VideoSegment(path, from_ts))
            self._videos[cam] = segs

    def _read_columns(self, ep: int, columns: list[str] | None) -> pa.Table:
        seg = self._segments[ep]
        try:
            table = pq.read_table(seg.path, columns=columns)
        except (pa.ArrowException, OSError) as e:
            raise DatasetError(f"{seg.path}: failed reading columns {columns} (truncated or corrupt?): {e}") from None
        if (seg.start, seg.stop) != (0, table.num_rows):
            table = table.slice(seg.start, seg.stop - seg.start)
        return table

    def _lowdim_columns(self, path: pathlib.Path) -> list[str]:
        k = self.keys
        cols = [c for c in self._needed_columns() if c not in {col for _, col in k.images}]
        for opt in (k.frame_index, k.timestamp):  # optional: checked when present
            if opt in self._schemas[path].names:
                cols.append(opt)
        return list(dict.fromkeys(cols))

    def _read_all_lowdim(self) -> list[LowDim]:
        """Every episode's low-dimensional arrays, reading each data file once."""
        tables: dict[pathlib.Path, pa.Table] = {}
        out: list[LowDim] = []
        self._timestamps: list[np.ndarray | None] = []
        for ep, seg in enumerate(self._segments):
            if seg.path not in tables:
                tables = {seg.path: _read_parquet(seg.path, self._lowdim_columns(seg.path))}  # files come in order
            table = tables[seg.path]
            if (seg.start, seg.stop) != (0, table.num_rows):
                table = table.slice(seg.start, seg.stop - seg.start)
            out.append(self._lowdim_from(ep, table))
        return out

    def _lowdim_from(self, ep: int, table: pa.Table) -> LowDim:
        k = self.keys
        path = self._segments[ep].path
        n = int(self.episodes[ep]["length"])
        where_ep = f" (episode {self.episodes[ep]['episode_index']})" if self.version == "v3.0" else ""
        ranges, ranges_src = self._value_ranges()

        def get(spec: str, shape: tuple[int, ...], kind: str) -> np.ndarray:
            col, sl = split_spec(spec)
            where = f"{path}: column {col!r}{where_ep}"
            x = _column_to_numpy(table.column(col), where)
            full = self._decl_shapes.get(col, shape)
            if x.shape[1:] != full and not (full in ((1,), ()) and x.shape[1:] in ((1,), ())):
                raise DatasetError(f"{where}: per-frame shape {list(x.shape[1:])}, expected {list(full)}")
            if sl is not None:
                x = x[..., sl]
            if kind == "f":
                if not np.issubdtype(x.dtype, np.floating):
                    raise DatasetError(f"{where}: dtype {x.dtype}, expected float")
                if not np.all(np.isfinite(x)):
                    bad = int(np.argwhere(~np.isfinite(x.reshape(n, -1)))[0, 0])
                    raise DatasetError(f"{where}: non-finite value at frame {bad}")
                lo, hi = ranges.get(spec, (-VALUE_LIMIT, VALUE_LIMIT))
                out = (x < lo) | (x > hi)
                if np.any(out):
                    frame, dim = (int(v) for v in np.argwhere(out.reshape(n, -1))[0])
                    value = x.reshape(n, -1)[frame, dim]
                    lo_d, hi_d = (np.broadcast_to(b, x.shape[1:]).reshape(-1)[dim] for b in (lo, hi))
                    raise DatasetError(f"{where}: value {value:.6g} at frame {frame} (dim {dim}) is outside "
                                       f"[{lo_d:.6g}, {hi_d:.6g}] ({ranges_src.get(spec, 'any low-dim value')}); "
                                       "the data are corrupt: recollect or fix this episode")
                return x.astype(np.float32)
            if not np.issubdtype(x.dtype, np.integer):
                raise DatasetError(f"{where}: dtype {x.dtype}, expected integer")
            return x.reshape(n).astype(np.int64)

        state = get(k.state, (self.state_dim,), "f")
        actions = get(k.action, (self.action_dim,), "f")
        if self.has_force:
            force = get(k.force, self._force_shape, "f")
            if force.ndim == 2:
                force = force[:, None, :]
        else:
            force = np.zeros((n, 1, 6), np.float32)
        if self._force_count_col is not None:
            count = get(self._force_count_col, (1,), "i")
            if np.any(count < 0) or np.any(count > self.force_window):
                bad = int(np.argmax((count < 0) | (count > self.force_window)))
                raise DatasetError(
                    f"{path}: column {self._force_count_col!r}{where_ep} = {count[bad]} at frame {bad}, expected "
                    f"0..{self.force_window}"
                )
        else:
            count = np.full((n,), self.force_window if self.has_force else 0, np.int64)
        task = get(k.task, (1,), "i")
        if k.frame_index in table.column_names:
            fi = get(k.frame_index, (1,), "i")
            if not np.array_equal(fi, np.arange(n)):
                bad = int(np.argmax(fi != np.arange(n)))
                raise DatasetError(f"{path}: column {k.frame_index!r}{where_ep} is not 0..{n - 1} (frame {bad} has "
                                   f"{fi[bad]})")
        ts = None
        if k.timestamp in table.column_names:
            ts = _column_to_numpy(table.column(k.timestamp), f"{path}: column {k.timestamp!r}").reshape(n)
            ts = ts.astype(np.float64)
            if not np.all(np.isfinite(ts)) or np.any(np.diff(ts) <= 0):
                bad = int(np.argmax(~np.isfinite(ts[1:]) | (np.diff(ts) <= 0))) + 1
                raise DatasetError(f"{path}: column {k.timestamp!r}{where_ep} is not increasing (frame {bad}: "
                                   f"{ts[bad]} after {ts[bad - 1]})")
        self._timestamps.append(ts)
        arrays = dict(state=state, actions=actions, force=force, force_count=count.astype(np.int32))
        for a in arrays.values():
            a.setflags(write=False)  # shared by every loader thread: nobody may modify them in place
        return LowDim(**arrays, task_index=int(task[0]))

    def _value_ranges(self) -> tuple[dict[str, tuple[Any, Any]], dict[str, str]]:
        """Stated ranges per column spec: the action limits ``info.json`` records (``favla.action_low/high``, as
        ``sim_tasks.collect`` writes them), else +-VALUE_LIMIT for every low-dim value."""
        ranges: dict[str, tuple[Any, Any]] = {}
        src: dict[str, str] = {}
        low, high = self.extras.get("action_low"), self.extras.get("action_high")
        if low is not None and high is not None:
            low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
            if low.shape == high.shape == (self.action_dim,):
                tol = 1e-6 * np.maximum(high - low, 1.0)
                ranges[self.keys.action] = (low - tol, high + tol)
                src[self.keys.action] = "the action limits in info.json favla.action_low/action_high"
        return ranges, src

    # ------------------------------------------------------------------ access
    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def total_frames(self) -> int:
        return int(self.info["total_frames"])

    @property
    def camera_names(self) -> tuple[str, ...]:
        return self.keys.camera_names

    def lowdim(self, ep: int) -> LowDim:
        """Low-dimensional arrays of episode ``ep`` (position in ``self.episodes``, sorted by episode_index)."""
        self._check_index(ep)
        return self._lowdim[ep]

    def timestamps(self, ep: int) -> Float[np.ndarray, " T"] | None:
        """The parquet ``timestamp`` column of episode ``ep`` (seconds from the episode start), None if absent."""
        self._check_index(ep)
        return self._timestamps[ep]

    def instruction(self, ep: int) -> str:
        """Language instruction of episode ``ep`` (via its task index; falls back to the episode's 'tasks')."""
        ti = self._lowdim[ep].task_index
        if ti in self.tasks:
            return self.tasks[ti]
        tasks = self.episodes[ep].get("tasks") or []
        if tasks:
            return str(tasks[0])
        where = "tasks.parquet" if self.version == "v3.0" else "tasks.jsonl"
        raise DatasetError(f"{self.root / 'meta' / where}: no task with task_index {ti} (episode {ep})")

    def _png_bytes(self, ep: int, cam: str) -> list[Any]:
        """The PNG items (bytes, or a path relative to the root) of every row of the episode's data file."""
        seg = self._segments[ep]
        col = dict(self.keys.images)[cam]
        key = (seg.path, col)
        hit = self._bytes.get(key)
        if hit is None:
            try:
                struct = pq.read_table(seg.path, columns=[col]).column(col).combine_chunks()
            except (pa.ArrowException, OSError) as e:
                raise DatasetError(f"{seg.path}: failed reading column {col!r} (truncated or corrupt?): {e}") from None
            data = struct.field("bytes").to_pylist()
            paths = struct.field("path").to_pylist() if struct.type.get_field_index("path") >= 0 else [None] * len(data)
            hit = [b if b is not None else p for b, p in zip(data, paths)]
            self._bytes.put(key, hit, sum(len(b) if isinstance(b, bytes) else 64 for b in hit if b is not None) + 64)
        return hit[seg.start:seg.stop]

    def _check_index(self, ep: int, t: int | None = None, cam: str | None = None) -> None:
        """Episode positions, frames and camera names in range (numpy would wrap a negative index silently)."""
        if not 0 <= ep < self.num_episodes:
            raise DatasetError(f"{self.root}: episode {ep} out of range [0, {self.num_episodes})")
        if t is not None and not 0 <= t < int(self.episode_lengths[ep]):
            raise DatasetError(f"{self.root}: frame {t} out of range [0, {int(self.episode_lengths[ep])}) of "
                               f"episode {ep}")
        if cam is not None and cam not in self.image_shapes:
            raise DatasetError(f"{self.root}: no camera {cam!r}; cameras are {list(self.image_shapes)}")

    def image(self, ep: int, cam: str, t: int) -> UInt8[np.ndarray, "h w 3"]:
        """Decoded uint8 ``[H, W, 3]`` frame ``t`` of camera ``cam`` in episode ``ep`` (LRU cached)."""
        self._check_index(ep, t, cam)
        key = (ep, cam, int(t))
        hit = self._frames.get(key)
        if hit is not None:
            return hit
        if cam in self.video_cameras:
            return self._decode_video(ep, cam, int(t))
        item = self._png_bytes(ep, cam)[t]
        col = dict(self.keys.images)[cam]
        where = f"{self.parquet_paths[ep]}: column {col!r} frame {t}"
        if item is None:
            raise DatasetError(f"{where}: image has neither bytes nor path")
        try:
            src = io.BytesIO(item) if isinstance(item, bytes) else self.root / item
            with Image.open(src) as im:
                img = np.asarray(im.convert("RGB"), dtype=np.uint8)
        except Exception as e:  # Pillow raises several types for corrupt data
            raise DatasetError(f"{where}: cannot decode image ({e})") from None
        return self._keep(ep, cam, t, img, where)

    def _keep(self, ep: int, cam: str, t: int, img: np.ndarray, where: str) -> np.ndarray:
        if img.shape != self.image_shapes[cam]:
            raise DatasetError(f"{where}: decoded image shape {list(img.shape)}, info.json says {list(self.image_shapes[cam])}")
        img.setflags(write=False)
        self._frames.put((ep, cam, int(t)), img, img.nbytes)
        return img

    def _video_times(self, ep: int, cam: str) -> np.ndarray:
        """Presentation time in the video file of every frame of episode ``ep`` (from_timestamp + timestamp)."""
        return self._videos[cam][ep].from_ts + self._timestamps[ep]

    def _decode_video(self, ep: int, cam: str, t: int | None) -> np.ndarray | None:
        """Decode frame ``t`` (None: every frame) of the episode's video, caching each frame decoded on the way.

        Frame ``i`` is the decoded frame whose presentation time is within ``video_tolerance_s`` of
        ``_video_times(ep, cam)[i]``; a frame the video does not have is an error naming both times."""
        import av

        seg = self._videos[cam][ep]
        want = self._video_times(ep, cam)
        tol = self.video_tolerance_s
        first = 0 if t is None else t
        last = len(want) - 1 if t is None else t
        target, found, seen = want[first], {}, []
        where = f"{seg.path}: episode {self.episodes[ep]['episode_index']} camera {cam!r}"
        try:
            with av.open(str(seg.path)) as container:
                if not container.streams.video:
                    raise DatasetError(f"{seg.path}: no video stream")
                stream = container.streams.video[0]
                tb = float(stream.time_base)
                if target > tol:  # to the keyframe at or before the first frame wanted
                    container.seek(max(int((target - tol) / tb), 0), stream=stream, backward=True, any_frame=False)
                for frame in container.decode(stream):
                    if frame.pts is None:
                        continue
                    tau = float(frame.pts * stream.time_base)
                    seen.append(tau)
                    i = int(np.clip(np.searchsorted(want, tau), 1, len(want) - 1)) if len(want) > 1 else 0
                    i = i - 1 if abs(want[i - 1] - tau) < abs(want[i] - tau) else i
                    if abs(want[i] - tau) <= tol and i not in found:
                        img = frame.to_ndarray(format="rgb24")
                        found[i] = self._keep(ep, cam, i, img, f"{where} frame {i} (t = {tau:.4f} s)")
                    if tau > want[last] + tol:
                        break
        except (av.error.FFmpegError, OSError) as e:
            raise DatasetError(f"{where}: cannot decode video ({e})") from None
        for i in range(first, last + 1):
            if i not in found:
                near = min(seen, key=lambda s: abs(s - want[i])) if seen else None
                have = f"the nearest decoded frame is at {near:.6f} s" if near is not None else "no frame decoded"
                raise DatasetError(
                    f"{where}: no video frame at {want[i]:.6f} s for frame {i} (parquet {self.keys.timestamp} "
                    f"{self._timestamps[ep][i]:.6f} + from_timestamp {seg.from_ts:.6f}); {have}, tolerance "
                    f"{tol:g} s: the video and the parquet timestamps disagree (re-encode the video or fix the "
                    "timestamps)")
        return None if t is None else found[t]

    def images(self, ep: int, t: int) -> dict[str, UInt8[np.ndarray, "h w 3"]]:
        return {cam: self.image(ep, cam, t) for cam in self.camera_names}

    def episode(self, ep: int) -> Episode:
        """Fully decode episode ``ep`` (all frames of all cameras)."""
        self._check_index(ep)
        n = int(self.episode_lengths[ep])
        images = {}
        for cam in self.camera_names:
            if cam in self.video_cameras and any(self._frames.get((ep, cam, t)) is None for t in range(n)):
                self._decode_video(ep, cam, None)  # one sequential pass, not one seek per frame
            images[cam] = np.stack([self.image(ep, cam, t) for t in range(n)])
        return Episode(index=int(self.episodes[ep]["episode_index"]), instruction=self.instruction(ep), images=images,
                       lowdim=self._lowdim[ep])

    def locate(self, global_index: int) -> tuple[int, int]:
        """Map a global frame index (0..total_frames-1) to ``(episode, frame)``."""
        if not 0 <= global_index < self.total_frames:
            raise DatasetError(f"{self.root}: frame index {global_index} out of range [0, {self.total_frames})")
        ep = int(np.searchsorted(self.episode_starts, global_index, side="right") - 1)
        return ep, int(global_index - self.episode_starts[ep])

    def verify(self) -> int:
        """Read every column of every episode and decode every image and video frame; returns the frames checked.

        Opening a dataset checks its metadata and schema only, so a corrupt page inside a parquet file (or a bad
        PNG, or a video out of step with its timestamps) would otherwise surface when training first samples that
        episode, possibly hours in. Raises ``DatasetError`` naming the file, column and frame."""
        image_cols = {col for _, col in self.keys.images}  # read (once) by image() below
        for ep, path in enumerate(self.parquet_paths):
            other = [c for c in self._schemas[path].names if c not in image_cols]
            self._read_columns(ep, other)
            for cam in self.camera_names:
                if cam in self.video_cameras:
                    self._decode_video(ep, cam, None)
                    continue
                for t in range(int(self.episode_lengths[ep])):
                    self.image(ep, cam, t)
        return int(self.total_frames)

    def verify_key(self) -> str:
        """``fingerprint`` plus every data and video file's modification time: what a cached ``verify`` result is
        keyed by (a file rewritten in place, same size, gets a new key)."""
        h = hashlib.sha256(self.fingerprint().encode())
        files = list(dict.fromkeys(self.parquet_paths))
        files += [seg.path for cam in self.video_cameras for seg in self._videos[cam]]
        for path in dict.fromkeys(files):
            h.update(f"{path.name}:{path.stat().st_mtime_ns};".encode())
        return h.hexdigest()[:16]

    def verify_record(self) -> pathlib.Path:
        """Where a full ``verify`` pass over this dataset is recorded: the project cache
        (``favla.cache.cache_dir()/verified``), one file per dataset path, never inside the user's dataset."""
        from favla.cache import cache_dir

        name = hashlib.sha256(str(self.root.resolve()).encode()).hexdigest()[:16]
        return cache_dir() / VERIFIED_DIR / f"{name}.json"

    def verify_once(self, log=None) -> bool:
        """``verify`` unless :meth:`verify_record` records a full pass over these exact files (``verify_key``);
        records the pass (atomic write; an unwritable cache means verifying every time). Returns whether it
        verified now. Training calls this, so a corrupt PNG or page fails before the first step."""
        from favla.io import write_text_atomic

        record = self.verify_record()
        key = self.verify_key()
        try:
            if json.loads(record.read_text()).get("key") == key:
                return False
        except (OSError, json.JSONDecodeError, AttributeError):
            pass
        t0 = time.perf_counter()
        frames = self.verify()
        if log is not None:
            log(f"data: verified every value and image of {self.root} ({frames} frames, "
                f"{time.perf_counter() - t0:.1f} s; recorded in {record})")
        try:
            record.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomic(record, json.dumps({"root": str(self.root.resolve()), "key": key, "frames": frames,
                                                  "episodes": self.num_episodes}))
        except OSError:
            pass
        return True

    def content_digest(self) -> str:
        """SHA-256 (16 hex digits) of every value of every episode table, images included (and the bytes of every
        video file), in episode and column order. Unlike ``fingerprint`` it reads all the data, and it does not
        depend on how the parquet files were written (pyarrow version, row groups, episodes per file): two
        collections agree on it exactly when their tables are equal, so it tells whether a collection on another
        machine gave the same demonstrations."""
        h = hashlib.sha256()
        for ep in range(self.num_episodes):
            table = self._read_columns(ep, None)
            for name in sorted(table.column_names):
                h.update(f"{ep}:{name}:".encode())
                for value in table[name].to_pylist():
                    h.update(repr(value).encode())  # repr: bytes exactly, floats by their shortest exact form
        for cam in self.video_cameras:
            for path in dict.fromkeys(seg.path for seg in self._videos[cam]):
                h.update(f"video:{cam}:".encode())
                with open(path, "rb") as f:
                    for block in iter(lambda: f.read(1 << 20), b""):
                        h.update(block)
        return h.hexdigest()[:16]

    def fingerprint(self) -> str:
        """Hash of the metadata, column mapping, and data and video file sizes: changes when the data changes.
        It keys the derived files (:func:`derived_dir`)."""
        h = hashlib.sha256()
        h.update(json.dumps(self.info, sort_keys=True, default=str).encode())
        h.update(json.dumps(dataclasses.asdict(self.keys), sort_keys=True).encode())
        for ep, seg in zip(self.episodes, self._segments):
            h.update(f"{ep['episode_index']}:{ep['length']}:{seg.start}:{seg.path.stat().st_size};".encode())
        for cam in self.video_cameras:
            for seg in self._videos[cam]:
                h.update(f"{cam}:{seg.from_ts!r}:{seg.path.stat().st_size};".encode())
        return h.hexdigest()[:16]

    @property
    def derived_dir(self) -> pathlib.Path:
        """Cache folder for this dataset's derived files (:func:`derived_dir` of its fingerprint)."""
        return derived_dir(self.fingerprint())
