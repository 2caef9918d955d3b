"""Counters of decoded and rejected payloads, and ``safe_decode`` for subscriber callbacks.

An exception that leaves a zenoh callback is lost (or worse, kills the callback thread), so
callbacks decode with ``safe_decode``: it never raises, and every payload it is fed is
counted exactly once, as "decoded" or as "rejected". The agent's ``stats`` queryable
publishes ``snapshot()``.
"""

from __future__ import annotations

import threading
from collections import Counter
from typing import Any

from .codec import DecodeError, decode
from .messages import Message

# Counters saturate here, so that a Stats reply always encodes (msgpack's ints end at 2**64).
COUNT_MAX = 2**63 - 1


class RejectCounter:
    """Thread-safe named counters; callbacks run on zenoh's threads. Values saturate at
    COUNT_MAX, and a bad ``n`` (negative, not an int) is a bug, not a payload: ValueError."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()

    def count(self, name: str, n: int = 1) -> int:
        """Add ``n`` to counter ``name`` (e.g. "fused") and return its new value."""
        if type(n) is not int or n < 0:
            raise ValueError(f"counter increment must be an int >= 0, got {n!r}")
        with self._lock:
            self._counts[name] = min(self._counts[name] + n, COUNT_MAX)
            return self._counts[name]

    def ok(self, kind: str) -> None:
        """One payload decoded: bumps "decoded" and "decoded.<kind>" (kind: the type name)."""
        self.count("decoded")
        self.count(f"decoded.{kind}")

    def reject(self, reason: str) -> None:
        """One payload refused: bumps "rejected" and "rejected.<reason>"."""
        self.count("rejected")
        self.count(f"rejected.{reason}")

    def get(self, name: str) -> int:
        """The value of counter ``name`` (0 if it was never counted)."""
        with self._lock:
            return self._counts[name]

    def snapshot(self) -> dict[str, int]:
        """A copy of every counter, sorted by name."""
        with self._lock:
            return dict(sorted(self._counts.items()))


def safe_decode(
    payload: Any,
    expect: type[Message] | tuple[type[Message], ...] | None,
    counter: RejectCounter,
) -> Message | None:
    """``decode`` that never raises: the message, or None with the rejection counted."""
    try:
        msg = decode(payload, expect)
    except DecodeError as error:
        counter.reject(error.reason)
        return None
    except Exception:  # anything else at all is still a rejection, not a dead callback
        counter.reject("invalid")
        return None
    counter.ok(type(msg).__name__)
    return msg
