"""Which dataset columns hold what: :class:`DatasetKeys`, the column mapping of ``--keys``.

Kept free of heavy imports so that ``favla.training.config.TrainConfig`` (and ``python -m favla.train --list``) can
hold one without loading pyarrow or PIL. ``favla.data.lerobot`` re-exports it.
"""

from __future__ import annotations

import dataclasses
import json
import re
from typing import Any

KEYS_FLAG = "--keys"


class KeysError(ValueError):
    """A ``--keys`` mapping is malformed; the message names the field and the fix."""


_SLICE = re.compile(r"^(?P<col>.+?)\[(?P<a>-?\d*):(?P<b>-?\d*)\]$")


def split_spec(spec: str) -> tuple[str, slice | None]:
    """``"col[a:b]"`` -> ``("col", slice(a, b))``; a plain name -> ``(name, None)``."""
    m = _SLICE.match(spec)
    if m is None:
        return spec, None
    a, b = m.group("a"), m.group("b")
    return m.group("col"), slice(int(a) if a else None, int(b) if b else None)


@dataclasses.dataclass(frozen=True)
class DatasetKeys:
    """Maps the roles the pipeline needs onto a dataset's column names.

    ``images`` is a tuple of ``(camera_name, column)`` pairs; camera names are the model's ``camera_names``.
    ``force`` is either a per-frame window ``[K, 6]`` of sensor-rate samples (valid rows counted by
    ``force_count``; ``force_count=None`` means all K rows are valid) or a single ``[6]`` reading per frame (a
    one-sample window at the frame rate); ``force=None``: the dataset has no F/T data (only the ``pi0`` variant
    trains on it). ``task`` is the integer task-index column resolved through the dataset's task table;
    ``timestamp`` addresses video frames.

    ``state``, ``action`` and ``force`` may select a slice of the last axis with ``"column[a:b]"``, e.g. a dataset
    that stores the wrench inside the state vector (ForceVLA's layout) maps
    ``state="observation.state[0:7]", force="observation.state[7:13]", force_count=None``.

    On the command line (``favla.train``, ``favla.data.stats``): ``--keys '{"images": {"head":
    "observation.images.cam_high"}, "state": "observation.state[0:7]", "force": null}'``; fields not given keep
    their defaults.
    """

    images: tuple[tuple[str, str], ...] = (("head", "observation.images.head"), ("wrist", "observation.images.wrist"))
    state: str = "observation.state"
    force: str | None = "observation.force"
    force_count: str | None = "observation.force_count"
    action: str = "action"
    task: str = "task_index"
    frame_index: str = "frame_index"
    timestamp: str = "timestamp"

    def __post_init__(self) -> None:
        pairs = self.images
        if not isinstance(pairs, tuple) or not pairs or not all(
                isinstance(p, tuple) and len(p) == 2 and all(isinstance(s, str) and s for s in p) for p in pairs):
            raise KeysError(f"{KEYS_FLAG}: images must map camera names to columns, e.g. "
                            f'{{"images": {{"head": "observation.images.top"}}}}; got {pairs!r}')
        cams = [c for c, _ in pairs]
        if len(set(cams)) != len(cams):
            raise KeysError(f"{KEYS_FLAG}: images names camera(s) twice: {cams}")
        for name in ("state", "action", "task", "frame_index", "timestamp"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise KeysError(f"{KEYS_FLAG}: {name} must be a column name, got {getattr(self, name)!r}")
        for name in ("force", "force_count"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, str) or not v):
                raise KeysError(f"{KEYS_FLAG}: {name} must be a column name or null, got {v!r}")

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.images)

    def flag(self, field: str, example: str = "COLUMN") -> str:
        """The ``--keys`` flag that maps ``field``, for error messages."""
        value = "null" if example is None else json.dumps(example)
        return f"{KEYS_FLAG} '{{\"{field}\": {value}}}'"

    def to_dict(self) -> dict[str, Any]:
        """JSON-style dict; ``images`` as ``{camera: column}`` (the form ``--keys`` takes)."""
        d = dataclasses.asdict(self)
        d["images"] = dict(self.images)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @staticmethod
    def from_dict(d: dict) -> "DatasetKeys":
        """From a JSON-style dict; ``images`` may be ``{camera: column}`` or ``[[camera, column], ...]``; fields not
        given keep their defaults, an unknown field is an error naming the known ones."""
        if isinstance(d, DatasetKeys):
            return d
        if not isinstance(d, dict):
            raise KeysError(f"{KEYS_FLAG}: expected a JSON object of DatasetKeys fields, got {d!r}")
        d = dict(d)
        names = [f.name for f in dataclasses.fields(DatasetKeys)]
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise KeysError(f"{KEYS_FLAG}: unknown field(s) {unknown}; known fields are {names}")
        if isinstance(d.get("images"), dict):
            d["images"] = tuple((str(k), v) for k, v in d["images"].items())
        elif "images" in d:
            try:
                d["images"] = tuple(tuple(p) for p in d["images"])
            except TypeError:
                raise KeysError(f"{KEYS_FLAG}: images must be an object {{camera: column}}, got {d['images']!r}") from None
        return DatasetKeys(**d)

    @staticmethod
    def parse(text: str) -> "DatasetKeys":
        """From the JSON text of ``--keys``."""
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise KeysError(f"{KEYS_FLAG}: not valid JSON ({e}); e.g. {KEYS_FLAG} '{{\"force\": null}}'") from None
        return DatasetKeys.from_dict(d)
