"""The ``huggingface`` parquet schema metadata that LeRobot's loader relies on.

LeRobot writes its parquet files through Hugging Face ``datasets``, which stores the column types as JSON under the
schema metadata key ``huggingface``: ``{"info": {"features": {column: feature}}}`` with one ``datasets`` feature per
info.json feature (``Image`` for ``image`` features, ``Value`` for shape ``[1]``, ``Sequence`` for 1-D, ``Array2D``
.. ``Array5D`` for more; ``video`` features live in mp4 files and have no column). lerobot 0.3.x reads the parquet
with ``datasets.load_dataset("parquet", ...)`` and no explicit features, so without that key an image column loads as
a plain ``{bytes, path}`` struct and ``dataset[i]`` fails in ``hf_transform_to_torch``. ``with_hf_metadata`` adds the
key to a table before it is written; ``check_hf_metadata`` verifies a written file (used by the tests, which must
not need LeRobot or ``datasets`` installed).
"""

from __future__ import annotations

import json
import os
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

HF_METADATA_KEY = b"huggingface"


def hf_feature(feature: dict[str, Any]) -> dict[str, Any] | None:
    """The ``datasets`` feature dict (``Features.to_dict()`` form) of one info.json feature; None for video."""
    dtype, shape = str(feature["dtype"]), [int(s) for s in feature["shape"]]
    if dtype == "video":
        return None
    if dtype == "image":
        return {"_type": "Image"}
    if shape == [1]:
        return {"dtype": dtype, "_type": "Value"}
    if len(shape) == 1:
        return {"feature": {"dtype": dtype, "_type": "Value"}, "length": shape[0], "_type": "Sequence"}
    if 2 <= len(shape) <= 5:
        return {"shape": shape, "dtype": dtype, "_type": f"Array{len(shape)}D"}
    raise ValueError(f"feature shape {shape}: LeRobot stores 1-5 dimensional features only")


def hf_features(features: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """``{column: datasets feature}`` for every non-video feature of an info.json ``features`` dict (its order)."""
    out = {}
    for name, feat in features.items():
        hf = hf_feature(feat)
        if hf is not None:
            out[name] = hf
    return out


def with_hf_metadata(table: pa.Table, features: dict[str, dict[str, Any]]) -> pa.Table:
    """``table`` with the ``huggingface`` schema metadata for ``features`` (columns not in the table are left out).

    Raises ``ValueError`` if a table column has no feature: ``datasets`` would refuse the file."""
    feats = {k: v for k, v in hf_features(features).items() if k in table.column_names}
    missing = [c for c in table.column_names if c not in feats]
    if missing:
        raise ValueError(f"columns {missing} have no (non-video) feature in info.json features")
    ordered = {c: feats[c] for c in table.column_names}
    meta = dict(table.schema.metadata or {})
    meta[HF_METADATA_KEY] = json.dumps({"info": {"features": ordered}}).encode()
    return table.replace_schema_metadata(meta)


def check_hf_metadata(path: str | os.PathLike, features: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Check a parquet file's ``huggingface`` metadata against info.json ``features``; returns the parsed features.

    Every column must be described, each description must be what LeRobot's writer gives for its feature, and the
    column's arrow type must be castable to it (images: ``struct<bytes: binary, path: string>``; vectors: lists of
    the declared length). Raises ``ValueError`` naming the file and the column."""
    schema = pq.read_schema(path)
    raw = (schema.metadata or {}).get(HF_METADATA_KEY)
    if raw is None:
        raise ValueError(f"{path}: parquet schema has no 'huggingface' metadata (LeRobot loads image columns as "
                         "plain structs without it)")
    got = json.loads(raw)["info"]["features"]
    want = hf_features(features)
    for col in schema.names:
        if col not in got:
            raise ValueError(f"{path}: column {col!r} missing from the 'huggingface' features")
        if got[col] != want.get(col):
            raise ValueError(f"{path}: column {col!r} described as {got[col]}, LeRobot writes {want.get(col)}")
        t = schema.field(col).type
        kind = got[col]["_type"]
        if kind == "Image":
            ok = pa.types.is_struct(t) and {t.field(i).name for i in range(t.num_fields)} == {"bytes", "path"}
        elif kind == "Value":
            ok = not (pa.types.is_list(t) or pa.types.is_fixed_size_list(t) or pa.types.is_struct(t))
        else:
            depth = 1 if kind == "Sequence" else int(kind[len("Array")])
            ok = True
            for _ in range(depth):
                ok = ok and (pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t))
                t = t.value_type if ok else t
        if not ok:
            raise ValueError(f"{path}: column {col!r} has arrow type {schema.field(col).type}, which datasets "
                             f"cannot read as {kind}")
    extra = sorted(set(got) - set(schema.names))
    if extra:
        raise ValueError(f"{path}: 'huggingface' features name columns the file lacks: {extra}")
    return got
