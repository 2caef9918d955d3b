"""Every bus message, its codec, and the key layout (docs/DESIGN.md, "Bus"). Nothing else.

Imports only numpy, msgpack, pydantic and the standard library, never zenoh: the bus
processes decode with this package and stay thin.
"""

from . import keys
from .codec import PROTOCOL_VERSION, REASONS, DecodeError, decode, encode, open_envelope, validate
from .counters import RejectCounter, safe_decode
from .messages import (
    LARGE_CAP,
    MESSAGE_TYPES,
    SMALL_CAP,
    Ack,
    Control,
    Intent,
    MeasurementBatch,
    MeasureReply,
    MeasureRequest,
    Message,
    Odom,
    PolicyWeights,
    Rollout,
    Score,
    Stats,
    SwapReply,
    SwapRequest,
)

__all__ = [
    "LARGE_CAP",
    "MESSAGE_TYPES",
    "PROTOCOL_VERSION",
    "REASONS",
    "SMALL_CAP",
    "Ack",
    "Control",
    "DecodeError",
    "Intent",
    "MeasureReply",
    "MeasureRequest",
    "MeasurementBatch",
    "Message",
    "Odom",
    "PolicyWeights",
    "RejectCounter",
    "Rollout",
    "Score",
    "Stats",
    "SwapReply",
    "SwapRequest",
    "decode",
    "encode",
    "keys",
    "open_envelope",
    "safe_decode",
    "validate",
]
