"""One team's traffic as one process hears it: the control gate, every peer's stream and the
bounded inbox that keeps both off zenoh's threads. The agent node, the monitor and the
world all use it; it imports no zenoh (feed it key strings and payload bytes: the tests do,
without a router).

Why an inbox: see belief_service/inbox.py.

What a stream checks, cheapest first, so that junk is refused before it costs validation:
the key (`bad_key`), the size (`oversize`), the sender (`unknown_agent` once the team is
known), the envelope (the codec's reasons; a map or list of more than PEEK_ITEMS entries
is refused at its header), the sender field (`wrong_agent`), the episode
(`ignored.other_episode`), the sequence number (`seq_ahead`: more than SEQ_AHEAD past the
sender's next). An agent's message passes these at the door, on zenoh's thread, before it
is queued, so that junk never takes a real message's place; then a per-sender rate limit
(RATE_PER_S, counted as `limited.<kind>`; a message asked for again is exempt); then on the
worker the whole message; after that the stream's own rules: a repeat is a
`duplicates`, a skipped seq a `gaps` (the stream goes on from the newest), a batch past the
budget or behind the sender's distance, or after its last one, is refused
(`beyond_budget`, `distance_backwards`, `after_done`), and so is one whose values lack the
world's signature when the start message names the world's key (`bad_signature`).

Control: belief_service/control.py (`ControlGate`).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import intent_proto as ip
from belief_service.control import ControlGate
from belief_service.inbox import (
    CONTROL,
    MAX_QUEUES,
    QUEUE_LIMIT,
    Inbox,
    RateLimit,
    payload_size,
)
from belief_service.scenario import EPS, Scenario, is_done
from belief_service.signing import Verifier

log = logging.getLogger("stream")

HANG_S = 3.0  # a peer with no odometry for this long is hung
SEQ_AHEAD = 64  # a batch or intent further ahead of its sender's next seq is forged
# Messages decoded before the start message are kept for it (a peer may start first); a
# team's worth is a few hundred, so the cap only stops a flood (the rest: dropped.early).
EARLY_LIMIT = 10_000
# Past a quarter of its limit a queue is under a flood: each new arrival is screened at the
# door (its envelope's fields, on zenoh's thread) and only a plausible one joins the queue,
# so junk at any rate cannot push the sender's real messages out.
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

@dataclass
class Peer:
    """What one process knows about one agent of the team, from that agent's stream."""

    batches: int = 0  # contiguous measurement batches held (the next expected seq)
    distance: float = 0.0  # distance after the latest held batch
    done: bool = False  # from the latest held batch, by the engine's own test
    intent: Any = None  # the latest intent (whatever the owner's on_intent keeps)
    intent_seq: int = -1
    intent_stamp: float = 0.0  # the sender's wall clock: for latency on one host only
    intent_arrived: float = 0.0  # our monotonic clock when it arrived: for its age
    odom_distance: float = 0.0
    odom_done: bool = False
    last_odom: float = field(default_factory=time.monotonic)  # arrival of the latest odom
    last_progress: float = 0.0  # monotonic time its latest batch or intent was taken
    dead: bool = False  # sticky mark, set by TeamStream.mark_gone
    hung: bool = False  # set by mark_gone; cleared when its odometry comes back
    hung_since: float = 0.0  # monotonic arrival of its last odometry before the silence

    @property
    def finished(self) -> bool:
        return self.done or self.dead or self.hung


def _ignore(*_args) -> None:
    return None


def _keep_intent(_sender: int, peer: Peer, msg: ip.Intent) -> None:
    peer.intent = msg


class TeamStream:
    """Control and every peer's stream of one team, as agent `me` (None: the monitor or
    the world, which hear every agent) hears them.

    Zenoh callbacks call `offer` / `offer_control`; the worker (`start_worker`, or `pump`
    in tests) decodes and applies, holding `cv` while it changes state, and notifies it.
    Hooks, called with `cv` held: on_start(control, scenario), on_stop(control),
    on_batch(sender, peer, msg, decided_at), on_intent(sender, peer, msg) (keeps
    `peer.intent`), on_odom(sender, peer, msg); `wakes(kind, sender)`, where given, says
    whether a message is worth notifying `cv` for (control always is).
    """

    def __init__(self, counters: ip.RejectCounter, cv: threading.Condition | None = None,
                 me: int | None = None, episode: str | None = None,
                 died: Callable[[int], bool] = lambda j: False,
                 on_start=_ignore, on_stop=_ignore, on_batch=_ignore, on_intent=_keep_intent,
                 on_odom=_ignore, peer_type: type[Peer] = Peer,
                 wakes: Callable[[str, int], bool] | None = None):
        self.counters = counters
        self.cv = cv or threading.Condition()
        self.me = me
        self.gate = ControlGate(counters, episode)
        self.inbox = Inbox(counters)
        self.control: ip.Control | None = None
        self.scenario: Scenario | None = None
        self.stopped = False
        self.peers: dict[int, Peer] = {}  # filled in place at the start (callers alias it)
        self.verifier: Verifier | None = None  # the world's key, from the start message
        self.early: list = []  # (kind, sender, arrived, msg) decoded before the start
        self._died = died
        self._hooks = (on_start, on_stop, on_batch, on_intent, on_odom)
        self._wakes = wakes
        self._peer_type = peer_type
        self._keys: dict[str, tuple[int, str]] = {}
        self._closed = threading.Event()
        self._worker: threading.Thread | None = None
        # When we last saw a flood (screened at the door, or FLOOD_REFUSALS refusals in a
        # second): zenoh delivers in order, so meanwhile a peer's odometry waits behind the
        # flood, or the router drops it for us. Silence then says nothing about the peer.
        self.flooded = -math.inf
        # [agent, distance, seconds]: peers that went silent past HANG_S and came back (a
        # partition between machines); receiver time, so no clock is assumed shared.
        self.silences: list[list] = []
        self._window, self._in_window = -math.inf, 0
        self._limit = RateLimit(RATE_PER_S, MAX_QUEUES)

    # --- zenoh's threads: queue only ---------------------------------------------------------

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
        self.counters.count(f"recv_bytes.{queue[0]}", size)
        if size > ip.SMALL_CAP:  # before any copy: never queued, never unpacked
            self._refused("oversize")
            return
        kind, sender = queue
        pressed = self.inbox.length(queue) >= QUEUE_LIMIT[kind] // PRESSURE
        if pressed:
            self.flooded = time.monotonic()
        if kind != "control" or pressed:  # control comes from the launcher alone
            reason = self._refusal(kind, sender, payload)
            if reason is not None:
                self._refused(reason)
                return
            if not asked and kind != "control" and not self._limit.allow(queue):
                self.counters.count(f"limited.{kind}")
                self.flooded = time.monotonic()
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

    # --- the worker --------------------------------------------------------------------------

    def start_worker(self) -> None:
        self._worker = threading.Thread(target=self._work, daemon=True, name="inbox")
        self._worker.start()

    def _work(self) -> None:
        while not self._closed.is_set():
            items = self.inbox.take(timeout=0.1)
            if items:
                try:
                    self.handle(items)
                except Exception:  # a bug here must not silence the team's stream
                    log.exception("stream worker")

    def close(self) -> None:
        self._closed.set()
        if self._worker is not None:
            self._worker.join(timeout=2.0)

    def pump(self) -> int:
        """Decode and apply everything queued, on this thread (router-free tests)."""
        n = 0
        while items := self.inbox.take():
            self.handle(items)
            n += len(items)
        return n

    def handle(self, items) -> None:
        t0 = time.thread_time_ns()
        decoded = []
        for (kind, sender), arrived, payload in items:  # decoding outside the lock
            msg = self._screen(kind, sender, payload)
            if msg is not None:
                decoded.append((kind, sender, arrived, msg))
        t1 = time.thread_time_ns()
        if decoded:
            with self.cv:
                for item in decoded:
                    self._apply(*item)
                if self._wakes is None or any(kind == "control" or self._wakes(kind, sender)
                                              for kind, sender, _, _ in decoded):
                    self.cv.notify_all()
                    self.counters.count("stream.notifies")
        # Always-on cost counters (CPU of this worker thread, microseconds): what a team's
        # size costs each process (docs/SCALE.md).
        self.counters.count("cpu_us.decode", (t1 - t0) // 1000)
        self.counters.count("cpu_us.apply", (time.thread_time_ns() - t1) // 1000)

    def _screen(self, kind: str, sender: int, payload: Any) -> ip.Message | None:
        try:
            cls, body = ip.codec.open_envelope(payload, TYPES[kind])
            if kind == "control":
                reason = self.gate.screen(body)
            else:
                reason = self._screen_body(kind, sender, body)
            if reason is not None:
                self._refused(reason)
                return None
            msg = ip.codec.validate(cls, body)
        except ip.DecodeError as error:
            self._refused(error.reason)
            return None
        except Exception:  # anything else at all is still a rejection, not a dead worker
            self._refused("invalid")
            return None
        self.counters.ok(cls.__name__)
        if kind != "control" and msg.agent != sender:
            self._refused("wrong_agent")
            return None
        return msg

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

    # --- state (the worker, holding cv) ------------------------------------------------------

    def _apply(self, kind: str, sender: int, arrived: float, msg) -> None:
        if kind == "control":
            self._take_control(msg)
        elif self.control is None:
            if len(self.early) >= EARLY_LIMIT:  # a flood before the start
                self.counters.count("dropped.early")
            else:
                self.early.append((kind, sender, arrived, msg))
        else:
            self._take(kind, sender, arrived, msg)

    def _take_control(self, msg: ip.Control) -> None:
        on_start, on_stop = self._hooks[0], self._hooks[1]
        action = self.gate.take(msg)
        if action == "stop":
            self.stopped = True
            on_stop(msg)
        elif action == "start":
            try:
                scenario = Scenario(**msg.scenario)
            except ValueError as e:
                self._refused("bad_scenario")
                log.error("cannot start episode %s: %s", msg.episode, e)
                return
            self.gate.latch(msg)
            self.control, self.scenario = msg, scenario
            self.verifier = Verifier(msg.world_key) if msg.world_key is not None else None
            now = time.monotonic()
            self.peers.clear()
            self.peers.update({j: self._peer_type(last_odom=now)
                               for j in range(msg.agents) if j != self.me})
            on_start(msg, scenario)
            early, self.early = self.early, []
            for item in early:
                self._take(*item)

    def _take(self, kind: str, sender: int, arrived: float, msg) -> None:
        if msg.episode != self.control.episode:
            self._refused("ignored.other_episode")
            return
        peer = self.peers.get(sender)
        if peer is None:
            self._refused("unknown_agent")
            return
        if kind == "odom":
            peer.odom_distance, peer.odom_done = msg.distance, msg.done
            peer.last_odom = max(peer.last_odom, arrived)
            self._hooks[4](sender, peer, msg)
        elif kind == "measurements":
            self._take_batch(sender, peer, msg)
        else:
            self._take_intent(sender, peer, msg, arrived)

    def _take_batch(self, sender: int, peer: Peer, msg: ip.MeasurementBatch) -> None:
        if msg.seq < peer.batches:
            self.counters.count("duplicates")
            return
        budget = self.scenario.budget
        reason = ("seq_ahead" if msg.seq > peer.batches + SEQ_AHEAD else
                  "after_done" if peer.done else
                  "beyond_budget" if msg.distance > budget + EPS else
                  "distance_backwards" if msg.distance < peer.distance - EPS else None)
        if reason is None and self.verifier is not None and len(msg.points):
            t0 = time.thread_time_ns()
            if not self.verifier.valid(msg.episode, sender, msg.points, msg.values,
                                       msg.signature):
                reason = "bad_signature"  # values the world did not give: never fused
            self.counters.count("cpu_us.verify", (time.thread_time_ns() - t0) // 1000)
        if reason is not None:
            self._refused(reason)
            return
        if msg.seq > peer.batches:  # lost batches: counted, never silent
            self.counters.count("gaps", msg.seq - peer.batches)
            log.warning("gap: agent %d batch %d, expected %d", sender, msg.seq, peer.batches)
        peer.last_progress = time.monotonic()
        decided_at = peer.distance  # the distance after its previous move
        walked = msg.distance - decided_at
        peer.done = is_done(budget, msg.distance, walked)
        peer.distance, peer.batches = msg.distance, msg.seq + 1
        self._hooks[2](sender, peer, msg, decided_at)

    def _take_intent(self, sender: int, peer: Peer, msg: ip.Intent,
                     arrived: float | None = None) -> None:
        if msg.seq <= peer.intent_seq:
            self.counters.count("duplicates")
            return
        if msg.seq > self._seq_limit(peer, "intent"):
            self._refused("seq_ahead")
            return
        if msg.distance > self.scenario.budget + EPS:
            self._refused("beyond_budget")
            return
        if msg.seq > peer.intent_seq + 1:
            self.counters.count("gaps", msg.seq - peer.intent_seq - 1)
        peer.last_progress = time.monotonic()
        peer.intent_seq, peer.intent_stamp = msg.seq, msg.stamp
        peer.intent_arrived = time.monotonic() if arrived is None else arrived
        self._hooks[3](sender, peer, msg)

    def missing(self) -> list[tuple[int, str, int]]:
        """(agent, kind, seq) of what this process waits for from each unfinished peer: its
        intent of the latest batch, or else its next batch. Asked again when a wait stalls,
        so a message lost to a flood costs a round trip, not the run."""
        out = []
        for j, p in self.peers.items():
            if p.dead:
                continue
            if p.intent_seq < p.batches - 1:
                out.append((j, "intent", p.batches - 1))
            elif not p.done:
                out.append((j, "measurements", p.batches))
        return out

    # --- liveness ----------------------------------------------------------------------------

    def heard(self, j: int) -> float:
        """When agent j's latest odometry arrived, counting what still waits in the inbox:
        liveness is judged on arrivals, not on how far the worker has got."""
        queued = self.inbox.newest(("odom", j))
        last = self.peers[j].last_odom
        return last if queued is None else max(last, queued)

    def gone(self, j: int, now: float | None = None) -> str | None:
        """"dead" (token gone), "hung" (no odometry for HANG_S, and no flood on our side
        in that time: a flood may delay this, never fake it) or None."""
        if self._died(j):
            return "dead"
        now = time.monotonic() if now is None else now
        quiet = now - max(self.heard(j), self.flooded)
        return "hung" if quiet > HANG_S else None

    def mark_gone(self, now: float | None = None) -> list[tuple[int, str]]:
        """Mark unfinished peers dead (for good) or hung (until their odometry comes back,
        as after a partition between machines: the silence goes into `silences`); returns
        the newly marked (id, "dead" | "hung" | "back")."""
        marked = []
        for j, p in self.peers.items():
            if p.done or p.dead:
                continue
            why = self.gone(j, now)
            if why == "dead" or (why == "hung" and not p.hung):
                setattr(p, why, True)
                p.hung_since = self.heard(j)
                marked.append((j, why))
            elif why is None and p.hung:
                p.hung = False
                self.silences.append([j, round(p.distance, 6),
                                      round(self.heard(j) - p.hung_since, 3)])
                marked.append((j, "back"))
        return marked
