"""The door of a team stream: what a process refuses of a peer's message before it is
queued, on zenoh's thread, and the counting of every refusal. A mixin of TeamStream
(belief_service/transport/stream.py), whose state it reads.

What a stream checks, cheapest first, so that junk is refused before it costs validation:
the key (`bad_key`), the size (`oversize`), the sender (`unknown_agent` once the team is
known), the envelope (the codec's reasons; a map or list of more than PEEK_ITEMS entries
is refused at its header), the sender field (`wrong_agent`), the episode
(`ignored.other_episode`), the sequence number (`seq_ahead`: more than SEQ_AHEAD past the
sender's next). An agent's message passes these at the door, on zenoh's thread, before it
is queued, so that junk never takes a real message's place (nothing is dropped unread:
a batch lost while its successor arrives is asked for again, transport/reorder.py); then
a per-sender rate limit (RATE_PER_S, counted as `limited.<kind>`; a message asked for again is
exempt), which holds per credential however many sessions it opens (the key is the
identity the router proved); then on the worker the whole message; after that the
stream's own rules: a repeat is a `duplicates`, a skipped intent a `gaps` (the stream goes
on from the newest; a batch ahead is held for the missing one, and only one that never
comes is a `gaps`), a batch past the budget or behind the sender's distance, or after its
last one, is refused
(`beyond_budget`, `distance_backwards`, `after_done`), and so is one whose values lack the
world's signature when the start message names the world's key (`bad_signature`), one
whose receipt the stream has already fused (`replayed`), and one whose distance its
measured points cannot have walked (`beyond_measured`, `behind_measured`: the world's
count, belief_service/transport/signing.py).
"""

from __future__ import annotations

import math
import time
from typing import Any

import intent_proto as ip
from belief_service.transport.inbox import CONTROL, MAX_QUEUES, QUEUE_LIMIT, payload_size
from belief_service.transport.peers import HANG_S, Peer

SEQ_AHEAD = 64  # a batch or intent further ahead of its sender's next seq is forged
# Past a quarter of its limit a queue is under a flood (noted for the hang test). An agent's
# message is always screened at the door (its envelope's fields, on zenoh's thread), so
# junk at any rate cannot push the sender's real messages out; the control queue, which
# only the launcher feeds, is screened there only under a flood.
PRESSURE = 4
# This many refusals within a second is a flood (a healthy team causes none): while one
# lasts and for HANG_S after, a peer's silence is no evidence that it hung (see gone).
FLOOD_REFUSALS = 100
PEEK_ITEMS = 64  # entries of one map or list in an agent message's envelope (a few)
# An agent's messages a second per kind, past the door's checks: an honest one sends a few
# (one batch and one intent a decision, 4 odometry), so only an insider's flood hits it.
RATE_PER_S = 400.0

KINDS = ("measurements", "intent", "odom")
TYPES: dict[str, type[ip.Message]] = {"control": ip.Control, "measurements": ip.MeasurementBatch,
                                      "intent": ip.Intent, "odom": ip.Odom}


class Door:
    """offer / offer_control (zenoh's threads) and the envelope checks they share with
    the worker."""

    def offer(self, key: Any, payload: Any, arrived: float | None = None,
              asked: bool = False) -> None:
        """A payload heard on `aid/<team>/agent/<id>/<kind>` (`asked`: the answer of the
        sender asked again, which the rate limit lets through)."""
        key = str(key)
        parsed = self._keys.get(key)
        if parsed is None:
            try:
                _, sender, kind = ip.keys.parse_agent_key(key)
            except ValueError:
                self._refused("bad_key")
                return
            if kind not in KINDS:
                self._refused("bad_key")
                return
            parsed = (sender, kind)
            if len(self._keys) < MAX_QUEUES:
                self._keys[key] = parsed
        sender, kind = parsed
        if sender == self.me:
            return  # our own publication echoed back by the wildcard
        control = self.control
        if control is not None and sender >= control.agents:
            self._refused("unknown_agent")
            return
        self._queue((kind, sender), payload, arrived, asked)

    def offer_control(self, payload: Any, arrived: float | None = None) -> None:
        """A payload heard on `aid/<team>/control`."""
        self._queue(CONTROL, payload, arrived)

    def _queue(self, queue, payload, arrived, asked: bool = False) -> None:
        size = payload_size(payload)
        kind, sender = queue
        self.counters.count(f"recv_bytes.{kind}", size)
        if size > ip.SMALL_CAP:  # before any copy: never queued, never unpacked
            self._refused("oversize")
            return
        pressed = self.inbox.length(queue) >= QUEUE_LIMIT[kind] // PRESSURE
        if pressed:
            self.flooded = time.monotonic()
        if kind != "control" or pressed:  # control comes from the launcher alone
            reason = self._refusal(kind, sender, payload)
            if reason is not None:
                self._refused(reason)
                if kind != "control":
                    self._refused_from(sender)
                return
            if not asked and kind != "control" and not self._limit.allow(queue):
                self.counters.count(f"limited.{kind}")
                self.flooded = time.monotonic()
                self._refused_from(sender)
                return
        self.inbox.put(queue, payload, size, time.monotonic() if arrived is None else arrived)

    def _refusal(self, kind: str, sender: int, payload: Any) -> str | None:
        """Why the envelope alone refuses `payload` (None: it may be real; validate it)."""
        try:
            _, body = ip.codec.peek(payload, TYPES[kind],
                                    max_items=None if kind == "control" else PEEK_ITEMS)
        except ip.DecodeError as error:
            return error.reason
        except Exception:
            return "invalid"
        return self.gate.screen(body) if kind == "control" else \
            self._screen_body(kind, sender, body)

    def flooding(self, sender: int) -> bool:
        """Whether `sender`'s key is flooded now (we refused one of its messages lately; a
        healthy team causes no refusal): its link shares the router's per-key limit with
        the flood, so its real messages may be lost there (bus.ask_ahead)."""
        return time.monotonic() - self.refused_from.get(sender, -math.inf) < HANG_S

    def _refused_from(self, sender: int) -> None:
        now = time.monotonic()
        began = not self.flooding(sender)
        if began and sender not in self.refused_from and len(self.refused_from) >= MAX_QUEUES:
            return
        self.refused_from[sender] = now
        if began:  # a waiter asks at once for what it misses from it (bus.ask_ahead)
            with self.cv:
                self.cv.notify_all()

    def _refused(self, reason: str) -> None:
        """Count one refusal (rejected.<reason>, or an ignored.* as itself) and note a
        flood. Called on zenoh's threads and the worker: the window is approximate."""
        if reason.startswith("ignored."):
            self.counters.count(reason)
        else:
            self.counters.reject(reason)
        now = time.monotonic()
        if now - self._window > 1.0:
            self._window, self._in_window = now, 0
        self._in_window += 1
        if self._in_window >= FLOOD_REFUSALS:
            self.flooded = now

    def _screen_body(self, kind: str, sender: int, body: dict) -> str | None:
        agent = body.get("agent")
        if type(agent) is int and agent != sender:
            return "wrong_agent"
        episode = self.control.episode if self.control is not None else self.gate.expected
        claimed = body.get("episode")
        if episode is not None and isinstance(claimed, str) and claimed != episode:
            return "ignored.other_episode"
        peer = self.peers.get(sender)
        seq = body.get("seq")
        if peer is not None and type(seq) is int and seq > self._seq_limit(peer, kind):
            return "seq_ahead"
        return None

    @staticmethod
    def _seq_limit(peer: Peer, kind: str) -> int:
        # Intent k follows batch k, but the two travel in different queues.
        if kind == "intent":
            return max(peer.intent_seq, peer.batches - 1) + SEQ_AHEAD
        return peer.batches + SEQ_AHEAD
