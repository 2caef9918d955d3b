"""A peer's batch that arrives before the one it follows: held, the missing one asked for
again at once, and the held ones applied in order once it comes. A mixin of TeamStream
(belief_service/transport/stream.py), whose state it reads.

Why: a real batch can be lost while its successor arrives (an insider flooding its own
link shares the router's per-key limit with its real batches; a receiver's rate limit may
drop it). Skipped, its measurements would never be fused and a lockstep team would no
longer equal the engine. Held, it costs a round trip to the sender's history queryable.

Bounds: at most HOLD_MAX batches a peer (each under the codec's 64 KiB cap), and only
batches whose every check that does not depend on their order passes (the sequence
window, the budget, the distance, the world's signature and receipt: an outsider cannot
fill the buffer, and an insider fills only its own). If the missing batch never comes (the
sender dead, its history lacking it, the answer lost HOLD_S long) or the buffer is full,
the stream gives up on it: the held batches are applied in order and the lost ones are
counted as `gaps` (`gave_up.<why>`), as before the buffer. It never waits for longer.
"""

from __future__ import annotations

import logging
import time

import intent_proto as ip
from belief_service.transport.peers import Peer

log = logging.getLogger("stream")

HOLD_MAX = 8  # batches held per peer: 512 KiB at most; an honest peer is 1-2 ahead
HOLD_S = 5.0  # how long a missing batch is waited for, asked again every REASK_S
REASK_S = 1.0


class Reorder:
    """_hold / _release on the worker, holding cv; `tick` (the worker, each round) asks
    again and gives up. `ask(agent, kind, seq)`, set by the owner of a zenoh session,
    sends the query (bus.ask_for); it is called outside the lock."""

    def _hold(self, sender: int, peer: Peer, msg: ip.MeasurementBatch) -> None:
        if msg.seq in peer.held:
            self.counters.count("duplicates")
            return
        if len(peer.held) >= HOLD_MAX:
            self._give_up(sender, peer, "full")
            self._take_batch(sender, peer, msg)  # in order now, or held after the rest
            return
        if not peer.held:
            peer.held_since = time.monotonic()
        peer.held[msg.seq] = msg
        self._holding.add(sender)
        self.counters.count("held")
        self._ask_once(sender, peer, time.monotonic())

    def _ask_once(self, sender: int, peer: Peer, now: float) -> None:
        if peer.asked_seq != peer.batches or now - peer.asked_at >= REASK_S:
            peer.asked_seq, peer.asked_at = peer.batches, now
            self._asks.append((sender, "measurements", peer.batches))

    def _release(self, sender: int, peer: Peer) -> None:
        """Apply the held batches that follow the ones now held in order."""
        while peer.held and (msg := peer.held.pop(peer.batches, None)) is not None:
            self.counters.count("held.applied")
            self._take_batch(sender, peer, msg, release=False)  # every check, in order
        if not peer.held:
            self._holding.discard(sender)
        elif peer.batches not in peer.held:  # the next one is missing too
            peer.held_since = time.monotonic()
            self._ask_once(sender, peer, peer.held_since)

    def _give_up(self, sender: int, peer: Peer, why: str) -> None:
        """The batches before the first held one are lost: count them and go on from it."""
        first = min(peer.held)
        self.counters.count(f"gave_up.{why}")
        self.counters.count("gaps", first - peer.batches)
        self.counters.count("lost.measurements", first - peer.batches)  # for the outcome
        log.warning("gap: agent %d batches %d-%d never came (%s); going on from %d", sender,
                    peer.batches, first - 1, why, first)
        # Then taken as a gap was before the buffer: decided where the last batch taken ended.
        peer.batches = first
        self._release(sender, peer)

    def tick(self, now: float | None = None) -> None:
        """Ask again for what a peer's held batches wait for, and give up on it once the
        peer is dead or HOLD_S has passed. Cheap while nothing is held."""
        if not self._holding:
            return
        now = time.monotonic() if now is None else now
        with self.cv:
            moved = False
            for j in list(self._holding):
                peer = self.peers.get(j)
                if peer is None or not peer.held:
                    self._holding.discard(j)
                    continue
                if peer.dead or self._died(j):
                    self._give_up(j, peer, "dead")
                elif now - peer.held_since > HOLD_S:
                    self._give_up(j, peer, "timeout")
                else:
                    self._ask_once(j, peer, now)
                    continue
                moved = True
            if moved:
                self.cv.notify_all()
        self._send_asks()

    def _send_asks(self) -> None:
        asks, self._asks = self._asks, []
        if self.ask is None:
            return
        for agent, kind, seq in asks:
            try:
                self.ask(agent, kind, seq)
            except Exception:  # a closed session: the timeout gives up on it
                log.exception("asking agent %d again for %s %d", agent, kind, seq)
