"""Reader for LeRobot v2.1 datasets (parquet + PNG image structs), with up-front schema validation.

Layout (written by ``python -m sim_tasks.collect``)::

    DIR/meta/info.json            codebase_version "v2.1", fps, features {name: {dtype, shape, names}}, data_path, ...
    DIR/meta/episodes.jsonl       {"episode_index": i, "tasks": [str], "length": n, ...}
    DIR/meta/tasks.jsonl          {"task_index": k, "task": str}
    DIR/data/chunk-000/episode_000000.parquet

Which columns hold what is a :class:`DatasetKeys` (frozen dataclass), so any v2.1 dataset with a per-frame force
column can be read: pass ``keys=DatasetKeys(images=(("head", "observation.images.top"), ...), force=..., ...)``.

Validation happens in the constructor and fails with :class:`DatasetError` naming the file and the field:
``info.json`` version and features (dtype, shape) of every mapped column, every episode's parquet exists and is a
readable parquet file (a truncated file is reported as such), the mapped columns are present with the right nesting,
the row count equals the ``length`` in ``episodes.jsonl`` (each ``episode_index`` once, 0..N-1), ``fps`` and the
F/T ``sensor_rate_hz`` are the rates the pipeline assumes (:data:`FPS`, :data:`SENSOR_RATE_HZ`), and every
low-dimensional column's per-frame shape, dtype, finiteness and range (actions within the limits ``info.json``
states, every value within +-:data:`VALUE_LIMIT`). ``info.json`` is the commit point of an append: one
``episodes.jsonl`` entry past its ``total_episodes`` (a collection killed between the two writes) is left out with a
warning, and a dataset with fewer episodes than its collection requested warns. Images are PNG structs ``{bytes, path}`` decoded with Pillow on demand; their shape is checked
on decode.

Caching: low-dimensional arrays of every episode are read once at construction (small). Compressed image bytes and
decoded frames are kept in byte-budgeted LRU caches (``image_cache_bytes``, default 1 GiB decoded), so small datasets
end up fully in memory and large ones stream from disk. All caches are thread-safe (the loader prefetches in threads).
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import io
import json
import os
import pathlib
import re
import threading
import time
import warnings
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from jaxtyping import Float, Int, UInt8
from PIL import Image

SUPPORTED_VERSIONS = ("v2.0", "v2.1")
FPS = 30  # frame (control) rate the pipeline assumes: the runtime's cycles, label windows, traces' time axis
SENSOR_RATE_HZ = 200  # F/T sample rate force_latest's window is sized for (model configs' force_latest_len)
VALUE_LIMIT = 1e6  # any low-dim value beyond +-VALUE_LIMIT (m, rad, N, N m) is corrupt, whatever the column
VERIFIED_DIR = "verified"  # cache_dir()/verified/<hash of the dataset path>.json: the last full verify()


class DatasetError(ValueError):
    """A dataset does not match the expected schema; the message names the file and the field."""


class DatasetNotFoundError(DatasetError, FileNotFoundError):
    """The dataset directory or its ``meta/info.json`` does not exist."""


@dataclasses.dataclass(frozen=True)
class DatasetKeys:
    """Maps the roles the pipeline needs onto a dataset's column names.

    ``images`` is a tuple of ``(camera_name, column)`` pairs; camera names are the model's ``camera_names``.
    ``force`` is either a per-frame window ``[K, 6]`` of sensor-rate samples (valid rows counted by
    ``force_count``; ``force_count=None`` means all K rows are valid) or a single ``[6]`` reading per frame.
    ``task`` is the integer task-index column resolved through ``meta/tasks.jsonl``.

    ``state``, ``action`` and ``force`` may select a slice of the last axis with ``"column[a:b]"``, e.g. a dataset
    that stores the wrench inside the state vector (ForceVLA's layout) maps
    ``state="observation.state[0:7]", force="observation.state[7:13]", force_count=None``.
    """

    images: tuple[tuple[str, str], ...] = (("head", "observation.images.head"), ("wrist", "observation.images.wrist"))
    state: str = "observation.state"
    force: str = "observation.force"
    force_count: str | None = "observation.force_count"
    action: str = "action"
    task: str = "task_index"
    frame_index: str = "frame_index"

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.images)

    @staticmethod
    def from_dict(d: dict) -> "DatasetKeys":
        """From a JSON-style dict; ``images`` may be ``{camera: column}``."""
        d = dict(d)
        if isinstance(d.get("images"), dict):
            d["images"] = tuple(d["images"].items())
        elif "images" in d:
            d["images"] = tuple(tuple(p) for p in d["images"])
        return DatasetKeys(**d)


def _int_field(value: Any, field: str, where: Any, minimum: int = 0) -> int:
    """``value`` as an integer >= ``minimum`` (JSON ints only: not bools, strings or fractions), else DatasetError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or value < minimum:
        raise DatasetError(f"{where}: {field} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _float_field(value: Any, field: str, where: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise DatasetError(f"{where}: {field} must be a finite number, got {value!r}")
    return float(value)


_SLICE = re.compile(r"^(?P<col>.+?)\[(?P<a>-?\d*):(?P<b>-?\d*)\]$")


def _split_spec(spec: str) -> tuple[str, slice | None]:
    """``"col[a:b]"`` -> ``("col", slice(a, b))``; a plain name -> ``(name, None)``."""
    m = _SLICE.match(spec)
    if m is None:
        return spec, None
    a, b = m.group("a"), m.group("b")
    return m.group("col"), slice(int(a) if a else None, int(b) if b else None)


@dataclasses.dataclass(frozen=True)
class LowDim:
    """The low-dimensional (non-image) columns of one episode, as numpy arrays (raw units)."""

    state: Float[np.ndarray, "T s"]
    actions: Float[np.ndarray, "T a"]
    force: Float[np.ndarray, "T k 6"]  # sensor-rate samples per frame, zero padded at the end
    force_count: Int[np.ndarray, " T"]  # valid rows of ``force`` per frame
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
        raise DatasetError(f"{path}: file not found (required by the LeRobot v2.1 layout)")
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
        arr = arr.flatten()
        if arr.null_count:
            raise DatasetError(f"{where}: {arr.null_count} null value(s) inside lists")
        shape.append(n)
    if not (pa.types.is_integer(arr.type) or pa.types.is_floating(arr.type) or pa.types.is_boolean(arr.type)):
        raise DatasetError(f"{where}: expected numeric values, got arrow type {arr.type}")
    return np.asarray(arr.to_numpy(zero_copy_only=False)).reshape(shape)


class LeRobotDataset:
    """A LeRobot v2.1 dataset on disk (see the module docstring).

    Args:
      root: dataset directory (holds ``meta/`` and ``data/``).
      keys: column mapping (defaults match ``sim_tasks.collect``).
      image_cache_bytes: budget of the decoded-frame LRU cache.
      bytes_cache_bytes: budget of the compressed PNG-bytes LRU cache (per episode and camera).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        keys: DatasetKeys = DatasetKeys(),
        image_cache_bytes: int = 1 << 30,
        bytes_cache_bytes: int = 1 << 30,
    ):
        self.root = pathlib.Path(root)
        self.keys = keys
        self._frames = _LRU(image_cache_bytes)
        self._bytes = _LRU(bytes_cache_bytes)
        try:
            self._validate_meta()
            self._lowdim: list[LowDim] = [self._read_lowdim(i) for i in range(self.num_episodes)]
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
    def _feature(self, name: str, role: str) -> dict:
        feats = self.info["features"]
        if name not in feats:
            raise DatasetError(
                f"{self.info_path}: features has no {name!r} (the {role} column); available: {sorted(feats)}"
            )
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
        fps = self.info["fps"]
        if isinstance(fps, bool) or not isinstance(fps, (int, float)):
            raise DatasetError(f"{self.info_path}: fps {fps!r} is not a number")
        self.fps = float(fps)
        if self.fps != FPS:
            raise DatasetError(f"{self.info_path}: fps {self.info['fps']!r}, but the pipeline runs at {FPS} frames/s "
                               f"(favla.data.lerobot.FPS: control cycles, label windows); recollect or resample the "
                               f"data at {FPS} fps")
        self.chunks_size = _int_field(self.info.get("chunks_size", 1000), "chunks_size", self.info_path, minimum=1)
        extras = self.info.get("favla", {}) or {}
        if not isinstance(extras, dict):
            raise DatasetError(f"{self.info_path}: 'favla' must be an object, got {type(extras).__name__}")
        self.extras: dict = dict(extras)
        self.sensor_rate_hz: float | None = None
        if extras.get("sensor_rate_hz") is not None:
            self.sensor_rate_hz = _float_field(extras["sensor_rate_hz"], "favla.sensor_rate_hz", self.info_path)
        if self.sensor_rate_hz is not None and self.sensor_rate_hz != SENSOR_RATE_HZ:
            raise DatasetError(f"{self.info_path}: favla.sensor_rate_hz {extras['sensor_rate_hz']!r}, but the models' "
                               f"force_latest window is sized for {SENSOR_RATE_HZ} Hz F/T samples "
                               f"(favla.data.lerobot.SENSOR_RATE_HZ); recollect at {SENSOR_RATE_HZ} Hz")
        requested = extras.get("episodes_requested")
        self.episodes_requested: int | None = (None if requested is None else
                                               _int_field(requested, "favla.episodes_requested", self.info_path))
        k = self.keys

        # Images.
        self.image_shapes: dict[str, tuple[int, int, int]] = {}
        for cam, col in k.images:
            feat = self._feature(col, f"{cam!r} camera image")
            if feat["dtype"] == "video":
                raise DatasetError(
                    f"{self.info_path}: features[{col!r}] is stored as video (mp4); only 'image' (PNG in parquet) "
                    "features are supported"
                )
            if feat["dtype"] != "image":
                raise DatasetError(f"{self.info_path}: features[{col!r}].dtype is {feat['dtype']!r}, expected 'image'")
            shape = tuple(int(s) for s in feat["shape"])
            if len(shape) != 3 or 3 not in (shape[0], shape[2]):
                raise DatasetError(f"{self.info_path}: features[{col!r}].shape {list(shape)} is not [H, W, 3]")
            self.image_shapes[cam] = shape if shape[2] == 3 else (shape[1], shape[2], shape[0])

        self._decl_shapes: dict[str, tuple[int, ...]] = {}

        def vec_feature(spec: str, role: str, kinds: str) -> tuple[int, ...]:
            col, sl = _split_spec(spec)
            feat = self._feature(col, role)
            dt = str(feat["dtype"])
            ok = (("float" in dt) and "f" in kinds) or (("int" in dt or dt == "bool") and "i" in kinds)
            if not ok:
                raise DatasetError(
                    f"{self.info_path}: features[{col!r}].dtype is {dt!r}, expected {'a float' if kinds == 'f' else 'an int'} type"
                )
            shape = tuple(int(s) for s in feat["shape"])
            self._decl_shapes[col] = shape
            if sl is not None:
                n = len(range(*sl.indices(shape[-1]))) if shape else 0
                if n == 0:
                    raise DatasetError(f"{self.info_path}: {spec!r} selects nothing of features[{col!r}].shape {list(shape)}")
                shape = shape[:-1] + (n,)
            return shape

        state_shape = vec_feature(k.state, "state", "f")
        action_shape = vec_feature(k.action, "action", "f")
        for col, shape in ((k.state, state_shape), (k.action, action_shape)):
            if len(shape) != 1:
                raise DatasetError(f"{self.info_path}: features[{col!r}].shape {list(shape)} must be 1-D")
        self.state_dim, self.action_dim = state_shape[0], action_shape[0]
        force_shape = vec_feature(k.force, "force", "f")
        if force_shape == (6,):
            self.force_window = 1
        elif len(force_shape) == 2 and force_shape[1] == 6:
            self.force_window = force_shape[0]
        else:
            raise DatasetError(f"{self.info_path}: features[{k.force!r}].shape {list(force_shape)}, expected [K, 6] or [6]")
        self._force_shape = force_shape
        if k.force_count is not None:
            shape = vec_feature(k.force_count, "force count", "i")
            if shape not in ((), (1,)):
                raise DatasetError(f"{self.info_path}: features[{k.force_count!r}].shape {list(shape)}, expected [1]")
        if k.task not in self.info["features"]:
            raise DatasetError(f"{self.info_path}: features has no {k.task!r} (the task column)")

        # Episodes and tasks.
        self.episodes = _read_jsonl(self.root / "meta" / "episodes.jsonl")
        ep_path = self.root / "meta" / "episodes.jsonl"
        for i, ep in enumerate(self.episodes):
            if not isinstance(ep, dict):
                raise DatasetError(f"{ep_path}: line {i + 1} is not an object")
            for field in ("episode_index", "length"):
                if field not in ep:
                    raise DatasetError(f"{ep_path}: line {i + 1} has no {field!r}")
                ep[field] = _int_field(ep[field], field, f"{ep_path}: line {i + 1}")
        seen: dict[int, int] = {}
        for i, ep in enumerate(self.episodes):
            idx = int(ep["episode_index"])
            if idx in seen:
                raise DatasetError(f"{ep_path}: episode_index {idx} appears twice (lines {seen[idx]} and {i + 1}); "
                                   "remove the duplicate line")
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
                          "continues the collection)", stacklevel=3)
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
            if int(ep["length"]) < 1:
                raise DatasetError(f"{ep_path}: episode {ep['episode_index']} has length {ep['length']} (must be >= 1)")
        if self.episodes_requested is not None and total < self.episodes_requested:
            warnings.warn(f"{self.info_path}: {total} of the {self.episodes_requested} episodes its collection "
                          f"asked for (interrupted?); `python -m sim_tasks.collect ... --out {self.root} --resume` "
                          "completes it", stacklevel=3)
        total = sum(int(e["length"]) for e in self.episodes)
        if total != int(self.info["total_frames"]):
            raise DatasetError(f"{ep_path}: lengths sum to {total} but info.json total_frames = {self.info['total_frames']}")
        self.tasks = {int(t["task_index"]): str(t["task"]) for t in _read_jsonl(self.root / "meta" / "tasks.jsonl")}

        # Parquet files: existence, readable footer, columns and row counts (no data read yet).
        self.parquet_paths: list[pathlib.Path] = []
        needed = [col for _, col in k.images] + [_split_spec(c)[0] for c in (k.state, k.action, k.force)] + [k.task]
        needed += [k.force_count] if k.force_count is not None else []
        for ep in self.episodes:
            idx = int(ep["episode_index"])
            rel = self.info["data_path"].format(episode_chunk=idx // self.chunks_size, episode_index=idx)
            path = self.root / rel
            if not path.is_file():
                raise DatasetError(f"{path}: parquet file for episode {idx} not found (data_path {self.info['data_path']!r})")
            try:
                meta = pq.ParquetFile(path).metadata
                schema = meta.schema.to_arrow_schema()
            except (pa.ArrowException, OSError) as e:
                raise DatasetError(f"{path}: not a readable parquet file (truncated or corrupt?): {e}") from None
            for col in needed:
                if schema.get_field_index(col) < 0:
                    raise DatasetError(f"{path}: column {col!r} missing; columns are {schema.names}")
            for cam, col in k.images:
                t = schema.field(col).type
                if not (pa.types.is_struct(t) and t.get_field_index("bytes") >= 0):
                    raise DatasetError(f"{path}: column {col!r} has type {t}, expected struct<bytes, path> (PNG image)")
            if meta.num_rows != int(ep["length"]):
                raise DatasetError(
                    f"{path}: {meta.num_rows} rows but {ep_path} says episode {idx} has length {ep['length']}"
                )
            self.parquet_paths.append(path)

    def _read_columns(self, ep: int, columns: list[str] | None) -> pa.Table:
        path = self.parquet_paths[ep]
        try:
            return pq.read_table(path, columns=columns)
        except (pa.ArrowException, OSError) as e:
            raise DatasetError(f"{path}: failed reading columns {columns} (truncated or corrupt?): {e}") from None

    def _read_lowdim(self, ep: int) -> LowDim:
        k = self.keys
        path = self.parquet_paths[ep]
        cols = [_split_spec(c)[0] for c in (k.state, k.action, k.force)] + [k.task]
        cols += [k.force_count] if k.force_count else []
        if k.frame_index in pq.ParquetFile(path).schema_arrow.names:  # optional: checked when present
            cols.append(k.frame_index)
        table = self._read_columns(ep, list(dict.fromkeys(cols)))
        n = int(self.episodes[ep]["length"])
        ranges, ranges_src = self._value_ranges()

        def get(spec: str, shape: tuple[int, ...], kind: str) -> np.ndarray:
            col, sl = _split_spec(spec)
            where = f"{path}: column {col!r}"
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
        force = get(k.force, self._force_shape, "f")
        if force.ndim == 2:
            force = force[:, None, :]
        if k.force_count is not None:
            count = get(k.force_count, (1,), "i")
            if np.any(count < 0) or np.any(count > self.force_window):
                bad = int(np.argmax((count < 0) | (count > self.force_window)))
                raise DatasetError(
                    f"{path}: column {k.force_count!r} = {count[bad]} at frame {bad}, expected 0..{self.force_window}"
                )
        else:
            count = np.full((n,), self.force_window, np.int64)
        task = get(k.task, (1,), "i")
        if k.frame_index in table.column_names:
            fi = get(k.frame_index, (1,), "i")
            if not np.array_equal(fi, np.arange(n)):
                bad = int(np.argmax(fi != np.arange(n)))
                raise DatasetError(f"{path}: column {k.frame_index!r} is not 0..{n - 1} (frame {bad} has {fi[bad]})")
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

    def instruction(self, ep: int) -> str:
        """Language instruction of episode ``ep`` (via its task index; falls back to episodes.jsonl 'tasks')."""
        ti = self._lowdim[ep].task_index
        if ti in self.tasks:
            return self.tasks[ti]
        tasks = self.episodes[ep].get("tasks") or []
        if tasks:
            return str(tasks[0])
        raise DatasetError(f"{self.root / 'meta' / 'tasks.jsonl'}: no task with task_index {ti} (episode {ep})")

    def _png_bytes(self, ep: int, cam: str) -> list[Any]:
        key = (ep, cam)
        hit = self._bytes.get(key)
        if hit is not None:
            return hit
        col = dict(self.keys.images)[cam]
        struct = self._read_columns(ep, [col]).column(col).combine_chunks()
        data = struct.field("bytes").to_pylist()
        paths = struct.field("path").to_pylist() if struct.type.get_field_index("path") >= 0 else [None] * len(data)
        items = [b if b is not None else p for b, p in zip(data, paths)]
        self._bytes.put(key, items, sum(len(b) if isinstance(b, bytes) else 64 for b in items if b is not None) + 64)
        return items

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
        if img.shape != self.image_shapes[cam]:
            raise DatasetError(f"{where}: decoded image shape {list(img.shape)}, info.json says {list(self.image_shapes[cam])}")
        img.setflags(write=False)
        self._frames.put(key, img, img.nbytes)
        return img

    def images(self, ep: int, t: int) -> dict[str, UInt8[np.ndarray, "h w 3"]]:
        return {cam: self.image(ep, cam, t) for cam in self.camera_names}

    def episode(self, ep: int) -> Episode:
        """Fully decode episode ``ep`` (all frames of all cameras)."""
        n = int(self.episode_lengths[ep])
        images = {cam: np.stack([self.image(ep, cam, t) for t in range(n)]) for cam in self.camera_names}
        return Episode(index=int(self.episodes[ep]["episode_index"]), instruction=self.instruction(ep), images=images,
                       lowdim=self._lowdim[ep])

    def locate(self, global_index: int) -> tuple[int, int]:
        """Map a global frame index (0..total_frames-1) to ``(episode, frame)``."""
        if not 0 <= global_index < self.total_frames:
            raise DatasetError(f"{self.root}: frame index {global_index} out of range [0, {self.total_frames})")
        ep = int(np.searchsorted(self.episode_starts, global_index, side="right") - 1)
        return ep, int(global_index - self.episode_starts[ep])

    def verify(self) -> int:
        """Read every column of every episode and decode every image; returns the frames checked.

        Opening a dataset checks its metadata and schema only, so a corrupt page inside a parquet file (or a bad
        PNG) would otherwise surface when training first samples that episode, possibly hours in. Raises
        ``DatasetError`` naming the file, column and frame."""
        image_cols = {col for _, col in self.keys.images}  # read (once) by image() below
        for ep, path in enumerate(self.parquet_paths):
            other = [c for c in pq.ParquetFile(path).schema_arrow.names if c not in image_cols]
            self._read_columns(ep, other)
            for cam in self.camera_names:
                for t in range(int(self.episode_lengths[ep])):
                    self.image(ep, cam, t)
        return int(self.total_frames)

    def verify_key(self) -> str:
        """``fingerprint`` plus every parquet file's modification time: what a cached ``verify`` result is keyed
        by (a file rewritten in place, same size, gets a new key)."""
        h = hashlib.sha256(self.fingerprint().encode())
        for path in self.parquet_paths:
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
        """SHA-256 (16 hex digits) of every value of every episode table, images included, in episode and column
        order. Unlike ``fingerprint`` it reads all the data, and it does not depend on how the parquet files were
        written (pyarrow version, row groups): two collections agree on it exactly when their tables are equal, so
        it tells whether a collection on another machine gave the same demonstrations."""
        h = hashlib.sha256()
        for ep, path in enumerate(self.parquet_paths):
            table = self._read_columns(ep, None)
            for name in sorted(table.column_names):
                h.update(f"{ep}:{name}:".encode())
                for value in table[name].to_pylist():
                    h.update(repr(value).encode())  # repr: bytes exactly, floats by their shortest exact form
        return h.hexdigest()[:16]

    def fingerprint(self) -> str:
        """Hash of the metadata, column mapping, and parquet file sizes: changes when the data changes."""
        h = hashlib.sha256()
        h.update(json.dumps(self.info, sort_keys=True, default=str).encode())
        h.update(json.dumps(dataclasses.asdict(self.keys), sort_keys=True).encode())
        for ep, path in zip(self.episodes, self.parquet_paths):
            h.update(f"{ep['episode_index']}:{ep['length']}:{path.stat().st_size};".encode())
        return h.hexdigest()[:16]

