"""An agent's history queryable: what it sent, the same payload again for a peer that
lost it; and a peer that asks for the next one before it is sent waits for it.

An insider flooding its own link shares the router's per-key limit with its real batches,
so its peers, while they see that flood, ask for its next batch as they start to wait for
it (bus.ask_ahead). The query waits here (replies are not rate limited) and is answered as
the batch goes out: a batch lost to the limit costs nothing instead of a stall.
"""

from __future__ import annotations

import threading

import zenoh

from belief_service.transport.bus import parse_history_request, payload_bytes

PARKED_MAX = 64  # queries waiting for the next message, in all (a peer's asks repeat)


class History:
    """`sent`: (kind, seq) -> payload; `answer` is the queryable's callback (zenoh's
    threads), `put` the sender's (after it stores, it answers who waited)."""

    def __init__(self, counters):
        self.counters = counters
        self.sent: dict[tuple[str, int], bytes] = {}
        self._next: dict[str, int] = {}  # kind -> the seq after the last sent
        self._parked: dict[tuple[str, int], list[zenoh.Query]] = {}
        self._lock = threading.Lock()

    def put(self, kind: str, seq: int, data: bytes) -> None:
        with self._lock:
            self.sent[(kind, seq)] = data
            self._next[kind] = max(self._next.get(kind, 0), seq + 1)
            waiting = self._parked.pop((kind, seq), [])
        for query in waiting:
            self._reply(query, kind, data)

    def answer(self, query: zenoh.Query) -> None:
        want = parse_history_request(payload_bytes(query))
        with self._lock:
            data = self.sent.get(want) if want is not None else None
            if (data is None and want is not None and want[1] == self._next.get(want[0], 0)
                    and sum(map(len, self._parked.values())) < PARKED_MAX):
                self._parked.setdefault(want, []).append(query)  # answered by put
                self.counters.count(f"parked.{want[0]}")
                return
        if data is None:
            query.reply_err(b"not sent")
            return
        self._reply(query, want[0], data)

    def _reply(self, query: zenoh.Query, kind: str, data: bytes) -> None:
        self.counters.count(f"resent.{kind}")
        try:
            query.reply(query.key_expr, data)  # the asker knows which kind it asked for
        except zenoh.ZError:  # the asker gave up (its timeout) or the session closed
            pass
        query.drop()  # finished: the asker's get ends now, not at its timeout

    def close(self) -> None:
        with self._lock:
            parked, self._parked = self._parked, {}
        for queries in parked.values():
            for query in queries:
                query.drop()
