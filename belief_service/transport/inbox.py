"""The bounded inbox between zenoh's threads and a bus process's one worker thread.

Why an inbox: zenoh runs subscriber callbacks on its own threads, in order, one link at a
time, so a callback that decodes (validation costs 0.1-1 ms a message) holds up everything
behind it on that link, odometry and world replies included: 5,000 junk intents once
starved a whole team. Here a callback only reads the key, checks the size and queues the
payload (microseconds). One worker thread decodes and applies, taking the queues in turn,
so a flood on one key delays the others by its share of the worker and never starves them.

Why the worker is not woken for every message: an agent of a team of N hears N - 1 batches
for each of its own decisions, and most of them cannot end its wait (docs/SCALE.md). A
message that may (`urgent`, from the owner's wait) wakes the worker at once; the rest wait
for it to wake, or for its next round (ROUND_S), and are then decoded together: one wake-up
for several messages instead of one each.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import intent_proto as ip

# Bounds: messages and bytes per queue (one per sender and kind), bytes in all.
QUEUE_LIMIT = {"control": 4096, "measurements": 4096, "intent": 4096, "odom": 64}
DROP_OLDEST = frozenset({"odom"})  # a heartbeat is replaced by the next one
QUEUE_BYTES = 4 << 20
TOTAL_BYTES = 64 << 20
MAX_QUEUES = 256  # before the team size is known, senders are not bounded otherwise
TAKE = 16  # per queue per round of the worker
ROUND_S = 0.1  # the longest a message that is not urgent waits for the worker
# The same in an ordered run's agent (sequential, lockstep): there the messages that may
# end its wait are urgent, so what waits is only what it fuses ahead or at its turn, and
# fewer rounds are fewer cold wake-ups of a process among 50. 0.4 s against 0.1 s: 8-13%
# shorter `greedy` episodes at 20 and 50 agents, every one exact (docs/SCALE.md). The
# monitor and the async order, which act on what arrives, keep ROUND_S.
ORDERED_ROUND_S = 0.4
CONTROL = ("control", -1)  # the control key's queue


def payload_size(payload: Any) -> int:
    try:
        return len(payload)  # bytes, or a zenoh ZBytes: no copy
    except TypeError:
        return 0  # not bytes at all: the codec refuses it


class Inbox:
    """Bounded FIFO queues keyed (kind, sender), filled on zenoh's threads and emptied in
    turns by one worker. Overflow is dropped and counted as `dropped.<kind>`: the newest
    message, or for heartbeats the oldest."""

    def __init__(self, counters: ip.RejectCounter,
                 urgent: Callable[[tuple[str, int]], bool] | None = None):
        self.counters = counters
        # Whether a message on this queue must be decoded at once (None: every one).
        # Called on zenoh's threads without the owner's lock: a stale answer costs at
        # most ROUND_S, and hurry() closes the gap when the owner's wait changes.
        self.urgent = urgent
        self._cond = threading.Condition()
        self._queues: dict[tuple[str, int], deque] = {CONTROL: deque()}
        self._bytes: dict[tuple[str, int], int] = {CONTROL: 0}
        self._total = 0
        self._waiting = 0
        self._hot = False  # an urgent message is queued: the worker takes at once

    def put(self, queue: tuple[str, int], payload: Any, size: int, arrived: float) -> bool:
        kind = queue[0]
        with self._cond:
            q = self._queues.get(queue)
            if q is None:
                if len(self._queues) >= MAX_QUEUES:
                    self.counters.count(f"dropped.{kind}")
                    return False
                q = self._queues[queue] = deque()
                self._bytes[queue] = 0
            while (len(q) >= QUEUE_LIMIT[kind] or self._bytes[queue] + size > QUEUE_BYTES
                   or self._total + size > TOTAL_BYTES):
                if kind not in DROP_OLDEST or not q:
                    self.counters.count(f"dropped.{kind}")
                    return False
                self._pop(queue, q)
                self.counters.count(f"dropped.{kind}")
            q.append((arrived, payload, size))
            self._bytes[queue] += size
            self._total += size
            self._waiting += 1
            if self.urgent is None or self.urgent(queue):
                self._hot = True
                self._cond.notify()
        return True

    def hurry(self, senders) -> None:
        """Wake the worker if a message of one of `senders` is queued (the owner now waits
        for them: one may have been queued as not urgent just before)."""
        with self._cond:
            if any(q and key[1] in senders for key, q in self._queues.items()):
                self._hot = True
                self._cond.notify()

    def _pop(self, queue, q):
        arrived, payload, size = q.popleft()
        self._bytes[queue] -= size
        self._total -= size
        self._waiting -= 1
        return arrived, payload

    def take(self, timeout: float = 0.0) -> list[tuple[tuple[str, int], float, Any]]:
        """Up to TAKE messages from every non-empty queue, control first; waits up to
        `timeout` for an urgent one (messages that are not urgent wait that long)."""
        with self._cond:
            if not self._hot and timeout > 0:
                self._cond.wait(timeout)
            self._hot = False
            out = []
            for queue, q in self._queues.items():  # CONTROL was inserted first
                for _ in range(min(TAKE, len(q))):
                    out.append((queue, *self._pop(queue, q)))
            return out

    def length(self, queue: tuple[str, int]) -> int:
        with self._cond:
            q = self._queues.get(queue)
            return len(q) if q is not None else 0

    def newest(self, queue: tuple[str, int]) -> float | None:
        """Arrival time of the newest message still queued there."""
        with self._cond:
            q = self._queues.get(queue)
            return q[-1][0] if q else None

    def waiting(self) -> int:
        with self._cond:
            return self._waiting


class RateLimit:
    """A token bucket per queue (sender and kind): `rate` a second, a second's worth at
    once; at most `most` buckets (more senders than that are refused)."""

    def __init__(self, rate: float, most: int):
        self.rate, self.most = rate, most
        self._buckets: dict[tuple[str, int], list[float]] = {}  # queue -> [tokens, when]

    def allow(self, queue: tuple[str, int], now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        bucket = self._buckets.get(queue)
        if bucket is None:
            if len(self._buckets) >= self.most:
                return False
            bucket = self._buckets[queue] = [self.rate, now]
        bucket[0] = min(self.rate, bucket[0] + (now - bucket[1]) * self.rate)
        bucket[1] = now
        if bucket[0] < 1.0:
            return False
        bucket[0] -= 1.0
        return True
