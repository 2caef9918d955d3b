"""A compromised robot lying about the world or its own walk, for the robustness tests
and table (launcher/benches/hostile.py `attacked_run(..., forge=...)`): after each of agent
0's real batches, the next one first, lying in one of the ways of FORGERIES.
"""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np

import intent_proto as ip
from belief_service.transport import bus

# What a Forger's batch k+1 lies about, in turn, and the reason every hearer refuses it for.
FORGERIES = {"value": "bad_signature",  # a made-up value, the real receipt of other values
             "distance": "beyond_measured",  # no points, the budget claimed spent (done)
             "replay": "replayed"}  # batch k's points, values and receipt again


class Forger:
    """Agent 0's credential (its own session, in agent 0's process): after each of agent
    0's real batches it sends the next one first, lying in turn as `kinds` say
    (FORGERIES): a compromised robot lying about the world or its own walk."""

    def __init__(self, endpoint: str, team: str, episode: str, credentials=None,
                 kinds=tuple(FORGERIES), budget: float = 3.0, session=None):
        # `session`: agent 0's own (launcher/benches/insider.py), else one of our own
        self.own = session is not None
        self.session = session if self.own else bus.open_client(endpoint, credentials)
        self.team, self.episode, self.kinds, self.budget = team, episode, kinds, budget
        self.sent, self.sent_by = 0, Counter()
        self.lock, self.closed = threading.Lock(), False
        self._seen: set[bytes] = set()  # receipts used: our forgeries come back with them
        self.pub = self.session.declare_publisher(ip.keys.measurements(team, 0),
                                                  congestion_control=bus.BLOCK)
        self._sub = self.session.declare_subscriber(ip.keys.measurements(team, 0), self._on)

    def _forgery(self, kind: str, msg: ip.MeasurementBatch) -> ip.MeasurementBatch:
        lie = {"value": dict(points=np.full((1, 2), 0.5), values=np.full(1, 10.0),
                             distance=min(msg.distance + 0.1, self.budget)),
               "distance": dict(points=np.zeros((0, 2)), values=np.zeros(0),
                                distance=self.budget, signature=b""),
               "replay": dict(points=msg.points, values=msg.values,
                              distance=min(msg.distance + 0.1, self.budget))}[kind]
        return ip.MeasurementBatch(**{"agent": 0, "seq": msg.seq + 1, "episode": self.episode,
                                      "signature": msg.signature, **lie})

    def _on(self, sample) -> None:
        msg = ip.safe_decode(bus.payload_bytes(sample), ip.MeasurementBatch, ip.RejectCounter())
        if msg is None or msg.episode != self.episode or not msg.signature:
            return  # only real, signed batches are lied after
        with self.lock:
            if msg.signature in self._seen:
                return  # one of ours, back
            self._seen.add(msg.signature)
            kind = self.kinds[self.sent % len(self.kinds)]
            if self.own:  # the router passes one message a key a millisecond on a link:
                time.sleep(0.01)  # right behind the real batch on its link, it may drop
            if not self.closed:
                self.pub.put(ip.encode(self._forgery(kind, msg)))
                self.sent += 1
                self.sent_by[kind] += 1

    def close(self) -> None:
        with self.lock:
            self.closed = True
        self._sub.undeclare()
        self.pub.undeclare()
        if not self.own:
            self.session.close()
