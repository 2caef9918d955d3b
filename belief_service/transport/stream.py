"""One team's traffic as one process hears it: the control gate, every peer's stream and the
bounded inbox that keeps both off zenoh's threads. The agent node, the monitor and the
world all use it; it imports no zenoh (feed it key strings and payload bytes: the tests do,
without a router).

Why an inbox: see belief_service/transport/inbox.py.

What a stream refuses at its door, and why: belief_service/transport/door.py. Dead and hung peers:
belief_service/transport/peers.py. Control: belief_service/transport/control.py (`ControlGate`).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import intent_proto as ip
from belief_service.core.scenario import EPS, Scenario, is_done
from belief_service.transport.control import ControlGate
from belief_service.transport.door import (  # noqa: F401  (the stream's public names, as before)
    FLOOD_REFUSALS,
    KINDS,
    PEEK_ITEMS,
    PRESSURE,
    RATE_PER_S,
    SEQ_AHEAD,
    TYPES,
    Door,
)
from belief_service.transport.inbox import (  # noqa: F401
    MAX_QUEUES,
    QUEUE_LIMIT,
    ROUND_S,
    Inbox,
    RateLimit,
)
from belief_service.transport.peers import HANG_S, Liveness, Peer  # noqa: F401
from belief_service.transport.reorder import HOLD_MAX, HOLD_S, Reorder  # noqa: F401
from belief_service.transport.signing import Verifier

log = logging.getLogger("stream")

# Messages decoded before the start message are kept for it (a peer may start first); a
# team's worth is a few hundred, so the cap only stops a flood (the rest: dropped.early).
EARLY_LIMIT = 10_000
# Float rounding of a walk's length against the world's count of its points.
WALK_SLACK = 1e-6


def _ignore(*_args) -> None:
    return None


def _keep_intent(_sender: int, peer: Peer, msg: ip.Intent) -> None:
    peer.intent = msg


class TeamStream(Door, Liveness, Reorder):
    """Control and every peer's stream of one team, as agent `me` (None: the monitor or
    the world, which hear every agent) hears them.

    Zenoh callbacks call `offer` / `offer_control`; the worker (`start_worker`, or `pump`
    in tests) decodes and applies, holding `cv` while it changes state, and notifies it.
    Hooks, called with `cv` held: on_start(control, scenario), on_stop(control),
    on_batch(sender, peer, msg, decided_at), on_intent(sender, peer, msg) (keeps
    `peer.intent`), on_odom(sender, peer, msg); `wakes(kind, sender)`, where given, says
    whether a message is worth notifying `cv` for (control always is). A batch ahead of
    the next one is held until the missing one is asked again and comes (`ask`, set by
    the owner of a session; transport/reorder.py).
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
        # Only a message that may end the owner's wait wakes the worker at once.
        self.inbox = Inbox(counters, urgent=None if wakes is None else
                           lambda queue: queue[0] == "control" or wakes(*queue))
        self.control: ip.Control | None = None
        self.scenario: Scenario | None = None
        self.stopped = False
        self.peers: dict[int, Peer] = {}  # filled in place at the start (callers alias it)
        self.verifier: Verifier | None = None  # the world's key, from the start message
        self.measured: dict[int, int] = {}  # each peer's points fused, by the world's count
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
        self.refused_from: dict[int, float] = {}  # sender -> when its key's last was refused
        # [agent, distance, seconds]: peers that went silent past HANG_S and came back (a
        # partition between machines); receiver time, so no clock is assumed shared.
        self.silences: list[list] = []
        self._window, self._in_window = -math.inf, 0
        self._limit = RateLimit(RATE_PER_S, MAX_QUEUES)
        self.ask: Callable[[int, str, int], None] | None = None  # bus.ask_for, bound
        self._asks: list[tuple[int, str, int]] = []  # to send once the lock is released
        self._holding: set[int] = set()  # peers with held batches
        self.round_s = ROUND_S  # the worker's round (inbox.py); an ordered agent's is longer

    # --- the worker --------------------------------------------------------------------------

    def start_worker(self) -> None:
        self._worker = threading.Thread(target=self._work, daemon=True, name="inbox")
        self._worker.start()

    def _work(self) -> None:
        while not self._closed.is_set():
            items = self.inbox.take(timeout=self.round_s)
            try:
                if items:
                    self.handle(items)
                self.tick()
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
            self._send_asks()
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
            self.measured.clear()
            self._holding.clear()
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

    def _take_batch(self, sender: int, peer: Peer, msg: ip.MeasurementBatch,
                    release: bool = True) -> None:
        if msg.seq < peer.batches:
            self.counters.count("duplicates")
            return
        budget = self.scenario.budget
        reason = ("seq_ahead" if msg.seq > peer.batches + SEQ_AHEAD else
                  "after_done" if peer.done else
                  "beyond_budget" if msg.distance > budget + EPS else
                  "distance_backwards" if msg.distance < peer.distance - EPS else None)
        measured = self.measured.get(sender, 0)
        ahead = msg.seq > peer.batches
        # Ahead of the next one, a batch without points is checked against the world's
        # count once it is in order (the count before it is not known yet); one with
        # points carries its own count, so junk never takes a held batch's place.
        if reason is None and self.verifier is not None and (not ahead or len(msg.points)):
            reason, measured = self._check_walk(sender, msg, measured)
        if reason is not None:
            self._refused(reason)
            return
        if ahead:  # its predecessor is missing: held, and asked for again at once
            self._hold(sender, peer, msg)
            return
        self.measured[sender] = measured
        peer.last_progress = time.monotonic()
        decided_at = peer.distance  # the distance after its previous move
        walked = msg.distance - decided_at
        peer.done = is_done(budget, msg.distance, walked)
        peer.distance, peer.batches = msg.distance, msg.seq + 1
        self._hooks[2](sender, peer, msg, decided_at)
        if msg.intent is not None:  # the decision's intent, sent inside its batch
            self._take_intent(sender, peer, msg.intent)
        if release and peer.held:
            self._release(sender, peer)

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
        intent of the latest batch, or else its next batch (and that batch too while later
        ones are held for it). Asked again when a wait stalls, so a message lost to a flood
        costs a round trip, not the run."""
        out = []
        for j, p in self.peers.items():
            if p.dead:
                continue
            if p.intent_seq < p.batches - 1:
                out.append((j, "intent", p.batches - 1))
            if p.held or (not p.done and p.intent_seq >= p.batches - 1):
                out.append((j, "measurements", p.batches))
        return out

    def _check_walk(self, sender: int, msg: ip.MeasurementBatch,
                    measured: int) -> tuple[str | None, int]:
        """(why the world's receipt refuses this batch, or None; the sender's points the
        world has answered after it). The values must be the world's (`bad_signature`),
        never fused before (`replayed`: a receipt behind what we hold), and the claimed
        distance must fit the world's count: n points fall every spacing of a walk at
        least n * spacing and under (n + 1) * spacing long (`beyond_measured`,
        `behind_measured`), so no one walks further, or finishes, on its word alone."""
        if len(msg.points):
            t0 = time.thread_time_ns()
            before = self.verifier.before(msg.episode, sender, msg.points, msg.values,
                                          msg.signature)
            self.counters.count("cpu_us.verify", (time.thread_time_ns() - t0) // 1000)
            if before is None:
                return "bad_signature", measured  # values the world did not give
            if before < measured:
                return "replayed", measured
            measured = before + len(msg.points)
        spacing = self.scenario.spacing
        if msg.distance > (measured + 1) * spacing + WALK_SLACK:
            return "beyond_measured", measured
        if msg.distance < measured * spacing - WALK_SLACK:
            return "behind_measured", measured
        return None, measured
