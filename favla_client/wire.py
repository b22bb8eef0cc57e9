"""Messages on the wire: msgpack with numpy arrays as plain maps, never pickle.

The array encoding is openpi-client's (``openpi_client.msgpack_numpy``), so either side can talk to the other:

- an array is ``{b"__ndarray__": True, b"data": <raw bytes, C order>, b"dtype": dtype.str, b"shape": [..]}``;
- a numpy scalar is ``{b"__npgeneric__": True, b"data": <python value>, b"dtype": dtype.str}``.

Object, void (structured) and complex dtypes are refused on both sides: nothing on the wire can name Python code.
Decoding checks the dtype string, the shape and the byte count, so a malformed map raises :class:`WireError` naming
what was wrong instead of reading past a buffer.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

_REFUSED_KINDS = ("O", "V", "c")


class WireError(ValueError):
    """A message that is not valid msgpack, or an array map that does not describe a plain numeric array."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise WireError(f"array dtype {obj.dtype} cannot be sent: expected a bool, integer or float dtype")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__} for the wire: expected dict, list, str, bytes, numbers, "
                    f"None or numpy arrays")


def _dtype(code: Any) -> np.dtype:
    if isinstance(code, bytes):
        code = code.decode("ascii", "replace")
    try:
        dt = np.dtype(code) if isinstance(code, str) else None
    except TypeError:
        dt = None
    if dt is None or dt.kind in _REFUSED_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise WireError(f"array dtype {code!r}: expected a numpy dtype string of a bool, integer or float type "
                        f"(e.g. '<f4', '|u1')")
    return dt


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dt = _dtype(obj.get(b"dtype"))
        shape = obj.get(b"shape")
        if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and s >= 0 for s in shape):
            raise WireError(f"array shape {shape!r}: expected a list of non-negative integers")
        data = obj.get(b"data")
        if not isinstance(data, bytes):
            raise WireError(f"array data: expected bytes, got {type(data).__name__}")
        n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        if len(data) != n:
            raise WireError(f"array data: {len(data)} bytes do not match dtype {dt.str} and shape {list(shape)} "
                            f"({n} bytes expected)")
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if b"__npgeneric__" in obj:
        dt = _dtype(obj.get(b"dtype"))
        try:
            return dt.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError):
            raise WireError(f"numpy scalar of dtype {dt.str}: bad value {obj.get(b'data')!r}") from None
    return obj


def packb(obj: Any) -> bytes:
    """Encode ``obj`` (nested dicts / lists of numbers, strings, bytes and numpy arrays) as one msgpack message."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """Decode one message written by :func:`packb` (or by openpi-client's ``msgpack_numpy.packb``).

    Arrays come back read-only (they view the message's bytes). Raises :class:`WireError` on malformed input."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False)
    except WireError:
        raise
    except (msgpack.exceptions.ExtraData, msgpack.exceptions.FormatError, msgpack.exceptions.StackError,
            ValueError, TypeError) as e:
        raise WireError(f"message: not a valid msgpack message ({type(e).__name__}: {e})") from None
