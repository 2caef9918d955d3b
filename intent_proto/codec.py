"""The wire format of every bus message.

Envelope
--------
A payload is one msgpack map with exactly three keys::

    {"v": 1, "type": "<message class name>", "body": {<field>: <value>, ...}}

``type`` is the class name in ``MESSAGE_TYPES`` (``"Odom"``, ``"Intent"``, ...); ``body``
holds the model's fields (a message inside another, a batch's intent, as the map of its
fields). A numpy array anywhere in the body, free-form maps included, is
the map ``{"dtype": <name>, "shape": [<int>, ...], "bytes": <raw little-endian C-order>}``,
with ``dtype`` one of float32, float64, int32, int64, uint8, bool. Map keys are strings,
except ``Control.planners`` whose keys are agent ids. Nothing is ever pickled or evaluated;
msgpack extension types are refused.

Size caps
---------
``Message.max_bytes`` of the type: 64 KiB for agent, control, score and world messages,
64 MiB for ``Rollout`` and ``PolicyWeights``. A payload larger than the largest cap that
``expect`` allows is refused before it is unpacked, and msgpack's own length limits are set
to that cap; after the type is read its own cap applies.

Rejection reasons
-----------------
Whatever the payload, ``decode`` raises ``DecodeError(reason, detail)`` and nothing else
(a bad ``expect`` argument is a TypeError: a bug, not a payload); ``reason`` is one of:

==================  =============================================================
``oversize``        the payload exceeds the size cap
``not_msgpack``     not bytes, or not exactly one well-formed msgpack object
``bad_envelope``    not a map of exactly ``v``, ``type`` and ``body`` (a map)
``bad_version``     ``v`` is not 1
``unknown_type``    ``type`` names no message
``unexpected_type`` a known type, but not one that the receiver ``expect``-s
``bad_array``       an array map with a dtype outside the whitelist, a bad shape, or
                    a byte count that does not match
``invalid``         the body fails the model's validation: missing or extra fields,
                    NaN/inf, a point off the map, a non-SPD covariance, a wrong shape
==================  =============================================================

``detail`` is a short human-readable explanation, for logs only.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
from pydantic import ValidationError

from .arrays import MAX_DEPTH, WIRE_DTYPES
from .messages import MESSAGE_TYPES, Message

PROTOCOL_VERSION = 1

REASONS = (
    "oversize",
    "not_msgpack",
    "bad_envelope",
    "bad_version",
    "unknown_type",
    "unexpected_type",
    "bad_array",
    "invalid",
)

_ARRAY_KEYS = frozenset(("dtype", "shape", "bytes"))
_MAX_DETAIL = 300


class DecodeError(ValueError):
    """A payload was refused; ``reason`` is one of REASONS, ``detail`` says why."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


# --- encode ----------------------------------------------------------------------------------


def _pack_default(obj: Any) -> Any:
    # msgpack calls this for what it cannot pack itself: arrays and numpy scalars.
    if isinstance(obj, np.ndarray):
        name = obj.dtype.name
        if name not in WIRE_DTYPES:
            raise TypeError(f"dtype {obj.dtype.str!r} cannot be sent")
        raw = np.ascontiguousarray(obj, dtype=WIRE_DTYPES[name]).tobytes()
        return {"dtype": name, "shape": list(obj.shape), "bytes": raw}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Message):  # a message inside another (a batch's intent): its fields
        return {name: getattr(obj, name) for name in type(obj).model_fields}
    raise TypeError(f"cannot encode a {type(obj).__name__}")


def encode(msg: Message) -> bytes:
    """The payload of ``msg``; ValueError if it exceeds its type's size cap."""
    cls = type(msg)
    if MESSAGE_TYPES.get(cls.__name__) is not cls:
        raise TypeError(f"not a bus message: {cls.__name__}")
    body = {name: getattr(msg, name) for name in cls.model_fields}
    envelope = {"v": PROTOCOL_VERSION, "type": cls.__name__, "body": body}
    payload = msgpack.packb(envelope, default=_pack_default, use_bin_type=True)
    if len(payload) > cls.max_bytes:
        raise ValueError(f"{cls.__name__} is {len(payload)} bytes, over its cap {cls.max_bytes}")
    return payload


# --- decode ----------------------------------------------------------------------------------


def _expected(expect: type | tuple[type, ...] | None) -> tuple[type[Message], ...]:
    if expect is None:
        return tuple(MESSAGE_TYPES.values())
    types = expect if isinstance(expect, tuple) else (expect,)
    for t in types:
        if not (isinstance(t, type) and issubclass(t, Message)):
            raise TypeError(f"expect must be message classes, got {t!r}")
    return types


def _as_bytes(payload: Any) -> bytes:
    # bytes-likes, and anything with __bytes__ (a zenoh ZBytes), but never an int: bytes(5)
    # would make five zero bytes.
    if isinstance(payload, (bytes, bytearray, memoryview)) or hasattr(type(payload), "__bytes__"):
        return bytes(payload)
    raise DecodeError("not_msgpack", f"payload is a {type(payload).__name__}, not bytes")


def _unpack(data: bytes, cap: int, items: int | None = None) -> Any:
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=False,  # Control.planners has int keys; the models check keys
            max_str_len=cap,
            max_bin_len=cap,
            max_array_len=items or cap,
            max_map_len=items or cap,
            max_ext_len=0,  # no extension types (timestamps included)
        )
    except Exception as error:  # ExtraData, FormatError, StackError, bad utf-8, ...
        raise DecodeError("not_msgpack", _short(error)) from None


def _check_envelope(envelope: Any) -> type[Message]:
    if not isinstance(envelope, dict) or envelope.keys() != {"v", "type", "body"}:
        raise DecodeError("bad_envelope", "expected a map of exactly v, type and body")
    version = envelope["v"]
    if type(version) is not int or version != PROTOCOL_VERSION:
        raise DecodeError("bad_version", f"v={_short(version)}, expected {PROTOCOL_VERSION}")
    if not isinstance(envelope["body"], dict):
        raise DecodeError("bad_envelope", "body is not a map")
    name = envelope["type"]
    cls = MESSAGE_TYPES.get(name) if isinstance(name, str) else None
    if cls is None:
        raise DecodeError("unknown_type", f"type={_short(name)}")
    return cls


def _array(spec: dict) -> np.ndarray:
    dtype, shape, raw = spec["dtype"], spec["shape"], spec["bytes"]
    if not isinstance(dtype, str) or dtype not in WIRE_DTYPES:
        raise DecodeError("bad_array", f"dtype {_short(dtype)} is not allowed")
    if (
        not isinstance(shape, list)
        or len(shape) > 32
        or not all(type(n) is int and n >= 0 for n in shape)
    ):
        raise DecodeError("bad_array", f"bad shape {_short(shape)}")
    if not isinstance(raw, bytes):
        raise DecodeError("bad_array", "bytes is not a binary string")
    wire = np.dtype(WIRE_DTYPES[dtype])
    if math.prod(shape) * wire.itemsize != len(raw):
        raise DecodeError("bad_array", f"{len(raw)} bytes do not make a {dtype} array of {shape}")
    if dtype == "bool" and raw and np.frombuffer(raw, dtype=np.uint8).max() > 1:
        raise DecodeError("bad_array", "bool array with bytes other than 0 and 1")
    try:
        return np.frombuffer(raw, dtype=wire).reshape(shape)
    except (ValueError, OverflowError) as error:  # e.g. a zero-size shape too big for numpy
        raise DecodeError("bad_array", _short(error)) from None


def _arrays(value: Any, depth: int = 0) -> Any:
    # Turn every array map in the body back into a numpy array.
    if depth > MAX_DEPTH + 2:  # the free-form maps' own limit, plus the body and a field
        raise DecodeError("bad_envelope", "body nested too deep")
    if isinstance(value, dict):
        if value.keys() == _ARRAY_KEYS:
            return _array(value)
        return {k: _arrays(v, depth + 1) for k, v in value.items()}
    if isinstance(value, list):
        return [_arrays(v, depth + 1) for v in value]
    return value


def peek(
    payload: bytes, expect: type[Message] | tuple[type[Message], ...] | None = None,
    max_items: int | None = None,
) -> tuple[type[Message], dict]:
    """The message class and the raw unpacked body, arrays still as maps: the cheapest look
    at a payload's fields (a receiver refuses on the episode, the sender or the sequence
    number from this). ``max_items``: the most entries a map or list may hold (a payload
    of agent messages has a few: their arrays are binary), so that a crafted payload of
    thousands of tiny objects fails at its first header. DecodeError as decode."""
    allowed = _expected(expect)
    data = _as_bytes(payload)
    cap = max(t.max_bytes for t in allowed)
    if len(data) > cap:
        raise DecodeError("oversize", f"{len(data)} bytes, over the cap {cap}")
    envelope = _unpack(data, cap, max_items)
    cls = _check_envelope(envelope)
    if not issubclass(cls, allowed):
        names = ", ".join(t.__name__ for t in allowed)
        raise DecodeError("unexpected_type", f"got {cls.__name__}, expected {names}")
    if len(data) > cls.max_bytes:
        raise DecodeError("oversize", f"{cls.__name__} of {len(data)} bytes, cap {cls.max_bytes}")
    return cls, envelope["body"]


def open_envelope(
    payload: bytes, expect: type[Message] | tuple[type[Message], ...] | None = None
) -> tuple[type[Message], dict]:
    """The first half of ``decode``: ``peek`` with the body's arrays rebuilt, nothing
    validated yet, so that a receiver can refuse on a cheap field before it pays for
    validation. DecodeError as decode."""
    cls, body = peek(payload, expect)
    return cls, _arrays(body)


def validate(cls: type[Message], body: dict) -> Message:
    """The second half of ``decode``: the model, or DecodeError("invalid")."""
    try:
        return cls.model_validate(body)
    except ValidationError as error:
        raise DecodeError("invalid", _summary(error)) from None
    except Exception as error:  # a validator tripped over something odd: still just invalid
        raise DecodeError("invalid", _short(error)) from None


def decode(
    payload: bytes, expect: type[Message] | tuple[type[Message], ...] | None = None
) -> Message:
    """The message in ``payload``; DecodeError (see the module docstring) if it is refused.

    ``expect``: the message class(es) this receiver accepts; anything else is
    "unexpected_type", and the size cap before unpacking is theirs.
    """
    return validate(*open_envelope(payload, expect))


def _summary(error: ValidationError) -> str:
    parts = [
        f"{'.'.join(map(str, e['loc'])) or '<body>'}: {e['msg']}"
        for e in error.errors(include_url=False, include_input=False, include_context=False)
    ]
    return _short("; ".join(parts))


def _short(value: Any) -> str:
    text = value if isinstance(value, str) else repr(value)
    return text if len(text) <= _MAX_DETAIL else text[: _MAX_DETAIL - 3] + "..."
