"""Numpy array field types for the messages, and the dtype whitelist that the codec shares.

Every array a message holds is a private, read-only copy, so a frozen message stays frozen.
Validators raise ValueError, which pydantic turns into a ValidationError (the codec's "invalid").
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from pydantic import PlainSerializer, PlainValidator

# The only dtypes that cross the wire: numpy name -> little-endian wire dtype.
WIRE_DTYPES = {
    "float32": "<f4",
    "float64": "<f8",
    "int32": "<i4",
    "int64": "<i8",
    "uint8": "|u1",
    "bool": "|b1",
}

UNIT_TOLERANCE = 1e-6  # how far outside [0,1]^2 a point may lie (float noise at the border)
SYMMETRY_RTOL = 1e-9  # covariance asymmetry allowed, relative to its largest entry
MAX_DEPTH = 16  # nesting allowed in free-form maps (scenario, rollout payload, config)
_INT_RANGE = (-(2**63), 2**64 - 1)  # what msgpack can carry


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _asarray(value: Any) -> np.ndarray:
    try:
        return np.asarray(value)
    except (TypeError, ValueError) as error:  # ragged lists, odd objects
        raise ValueError(f"not an array: {error}") from None


def any_array(value: Any) -> np.ndarray:
    """Any shape, a whitelisted dtype, finite if floating."""
    a = _asarray(value)
    if a.dtype.name not in WIRE_DTYPES:
        raise ValueError(f"dtype {a.dtype.str!r} is not allowed (allowed: {sorted(WIRE_DTYPES)})")
    a = np.array(a, dtype=a.dtype.name)  # a private copy in native byte order
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError("array holds NaN or inf")
    return _frozen(a)


def float_array(value: Any, shape: tuple[int | None, ...], unit_square: bool = False) -> np.ndarray:
    """A finite float64 array of ``shape`` (None: any length), optionally inside [0,1]^2."""
    a = _asarray(value)
    if a.dtype.kind not in "iuf":
        raise ValueError(f"expected a numeric array, got dtype {a.dtype.str!r}")
    a = np.array(a, dtype=np.float64)
    if a.shape == (0,) and len(shape) == 2:  # [] is an empty list of points
        a = a.reshape(0, shape[1])
    if a.ndim != len(shape) or any(n not in (None, m) for n, m in zip(shape, a.shape, strict=True)):
        wanted = "(" + ", ".join("k" if n is None else str(n) for n in shape) + ")"
        raise ValueError(f"expected shape {wanted}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("array holds NaN or inf")
    if unit_square and a.size and (a.min() < -UNIT_TOLERANCE or a.max() > 1 + UNIT_TOLERANCE):
        raise ValueError("point outside the unit square [0,1]^2")
    return _frozen(a)


def covariance(value: Any) -> np.ndarray:
    """A 2x2 symmetric positive-definite matrix."""
    c = float_array(value, (2, 2))
    # The one off-diagonal pair, as scalars (np.allclose took most of an intent's decoding).
    if not abs(c[0, 1] - c[1, 0]) <= SYMMETRY_RTOL * np.abs(c).max():
        raise ValueError("covariance is not symmetric")
    # A symmetric 2x2 matrix is positive definite iff its leading minors are positive.
    if not (c[0, 0] > 0.0 and c[0, 0] * c[1, 1] - c[0, 1] * c[1, 0] > 0.0):
        raise ValueError("covariance is not positive definite")
    return c


def tree(value: Any) -> dict[str, Any]:
    """A free-form map: string keys; None, bool, int, finite float, str, arrays, lists, maps."""
    if not isinstance(value, dict):
        raise ValueError(f"expected a map, got {type(value).__name__}")
    return _node(value, 0)


def _node(v: Any, depth: int) -> Any:
    if depth > MAX_DEPTH:
        raise ValueError(f"nested deeper than {MAX_DEPTH}")
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        if not _INT_RANGE[0] <= int(v) <= _INT_RANGE[1]:
            raise ValueError(f"integer {v} does not fit in 64 bits")
        return int(v)
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            raise ValueError("value is NaN or inf")
        return float(v)
    if isinstance(v, np.ndarray):
        return any_array(v)
    if isinstance(v, dict):
        if not all(isinstance(k, str) for k in v):
            raise ValueError("map keys must be strings")
        return {k: _node(x, depth + 1) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_node(x, depth + 1) for x in v]
    raise ValueError(f"unsupported value of type {type(v).__name__}")


def jsonable(v: Any) -> Any:
    """Arrays as nested lists, so that ``model_dump_json`` works (logs, records, ``aid spy``)."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, list):
        return [jsonable(x) for x in v]
    return v


def same(a: Any, b: Any) -> bool:
    """Deep equality that understands arrays (same dtype, shape and values)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and np.array_equal(a, b)
        )
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b) and a == b


def _array_type(validator):
    return Annotated[
        np.ndarray, PlainValidator(validator), PlainSerializer(jsonable, when_used="json")
    ]


def _point(v: Any) -> np.ndarray:
    return float_array(v, (2,), unit_square=True)


def _points(v: Any) -> np.ndarray:
    return float_array(v, (None, 2), unit_square=True)


def _vector(v: Any) -> np.ndarray:
    return float_array(v, (None,))


Point = _array_type(_point)  # (2,) float64 in [0,1]^2
Points = _array_type(_points)  # (k, 2) float64 in [0,1]^2, k >= 0
Vector = _array_type(_vector)  # (k,) finite float64
Covariance = _array_type(covariance)  # (2, 2) symmetric positive definite
AnyArray = _array_type(any_array)  # whitelisted dtype, any shape
Tree = Annotated[dict[str, Any], PlainValidator(tree), PlainSerializer(jsonable, when_used="json")]
