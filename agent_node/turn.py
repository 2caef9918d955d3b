"""Whose turn it is: the wait set of an agent on the bus, and the peers' intents it plans
with (docs/DESIGN.md "Event order"; docs/guide/run.md "Decision order").

A mixin of AgentNode (agent_node/node.py), which holds the state it reads: `peers` (the
team stream's), `control`, `cv`, `counters`, `queue` and `belief`.
"""

from __future__ import annotations

import logging
import time

from agent_node.core.fusion import BOUND_POINTS, fuse
from agent_node.core.intent import Intent
from belief_service.core.scenario import EPS
from belief_service.transport import bus

log = logging.getLogger("agent")

INTENT_TTL_S = 10.0  # free-running: a peer's intent older than this is no longer used
ASK_AGAIN_MAX_S = 8.0  # a stalled wait asks again after 1, 2, 4, 8, 8, ... seconds
HANG_POLL_S = 0.1  # the async order judges hung peers by their odometry's silence
WAIT_POLL_S = 1.0  # the longest a wait sleeps without a notification (a stop by signal)


class DecisionOrder:
    """The waiting half of an agent: _wait_turn blocks until it may decide."""

    def _gone(self, j: int, peer, now: float) -> bool:
        """Dead (token gone, which a stopped process's lease expiry also brings) or, where
        odometry is followed (async order), hung (none for the team's hang_s): no longer
        waited for."""
        if self.odom_sub is None:  # an ordered run: only a death counts (no odometry)
            return self.alive.died("agent", j)
        return self.stream.gone(j, now) in ("dead", "hung")

    def _blocking(self, distance: float) -> list[int]:
        """The live peers this agent waits for before it decides at `distance`.

        lockstep and sequential (the free-running default) wait for the same thing: every
        peer's latest intent (it follows its batch at once), and every unfinished peer that
        comes before us in (distance, id) order, until its plan and measurements for that
        point have arrived: the engine's sequential assignment. Sequential gives up on
        them after the control's order_deadline (see _wait_turn); lockstep never does.
        async (the old free-running order) waits only while we are ahead of a peer.
        """
        now = time.monotonic()
        me = (distance, self.id)
        ordered = not self._async()
        out = []
        for j, p in self.peers.items():
            if self._gone(j, p, now):
                continue
            if ordered:  # odometry is not followed here: p.odom_* stay at their start
                if p.intent_seq < p.batches - 1 or (not p.done and (p.distance, j) < me):
                    out.append(j)
            elif not (p.done or p.odom_done) and distance > max(p.distance,
                                                               p.odom_distance) + EPS:
                out.append(j)
        return out

    def _wait_turn(self, distance: float) -> tuple[float, list[int]]:
        """Block (holding the lock) until it is our turn to decide at `distance`; returns
        (seconds waited, the peers given up on).

        In the sequential order we give up on the head of the queue, the blocking peer
        that comes first in (distance, id) order and so waits for nobody, once it has
        made no progress (no batch or intent) for order_deadline seconds since it became
        the head. A chain of peers deciding one after another keeps us waiting; a stopped
        or lost one costs each of its followers about one deadline, not one per follower.
        """
        ctl = self.control
        t0 = time.monotonic()
        sequential = not ctl.lockstep and ctl.order == "sequential"
        missed: list[int] = []
        head, head_since = None, t0
        asked, ask_after = t0, bus.ask_after(self.stream)
        while not self.stop.is_set():
            blocking = [j for j in self._blocking(distance) if j not in missed]
            if not blocking:
                break
            # A flooded peer's next batch, before the flood costs it a stall (once a batch;
            # the stream wakes us when a flood on a peer's key begins).
            bus.ask_ahead(self.session, self.team, self.stream, self.counters, blocking,
                          self.asked_ahead)
            # The stream wakes us only for the last two blockers in the order: the wait
            # cannot end while any peer blocks, a peer's state moves only with its own
            # messages (its death with its token, which wakes us too), and the peers before
            # them decide first. The second to last makes us next (we fuse ahead, below),
            # the last ends the wait: behind 49 peers that is 2 wake-ups a round, not 49.
            # What comes with time (the head's deadline, asking again) has its timeout.
            last = sorted(blocking, key=lambda j: (self.peers[j].distance, j))[-2:]
            if self.waiting != (wanted := set(last)):
                self.waiting = wanted
                self.stream.inbox.hurry(wanted)  # one may be queued, not urgent
            # Fuse ahead what no batch still to come can precede: past BOUND_POINTS (a long
            # wait), or once one peer alone blocks (we are next: its decision runs on one
            # core and our block update on another, so our turn fuses only its batch, not
            # a round of them: 100 points at n = 1,500 is tens of ms on the critical path).
            if ((self.queue.points > BOUND_POINTS or len(blocking) == 1 and self.queue.points)
                    and self._fuse_safe_prefix(distance)):
                continue  # the state may have moved meanwhile
            now = time.monotonic()
            # The team's progress, not only our blockers': behind 49 peers our head last
            # spoke a round ago, and nothing is lost while anyone decides (a lost message
            # stalls the whole order soon: the peers after us wait for us).
            progress = max(p.last_progress for p in self.peers.values())
            if progress > asked or asked == t0:  # (a flood may have begun meanwhile)
                ask_after = bus.ask_after(self.stream)
            if now - max(progress, asked) >= ask_after:  # stalled: a message may be lost
                # Only the peers we wait for, and less often while the stall lasts: on a
                # loaded machine every waiting agent asking every peer each second was
                # thousands of queries a second at 50 agents, which made it worse.
                asked, ask_after = now, min(2 * ask_after, ASK_AGAIN_MAX_S)
                bus.ask_again(self.session, self.team, self.stream, self.counters,
                              only=set(blocking))
            # Every message of a peer we wait for, and every change of a token, notifies:
            # the timeout is only for what comes with time (asking again, the deadline,
            # the async order's hang test), so a long wait is not a wake-up every 0.1 s.
            timeout = HANG_POLL_S if self._async() else \
                ask_after - (now - max(progress, asked))
            if sequential:
                first = min(blocking, key=lambda j: (self.peers[j].distance, j))
                if first != head:  # a peer waiting behind others was not stalled
                    head, head_since = first, time.monotonic()
                quiet = time.monotonic() - max(head_since, self.peers[head].last_progress)
                if quiet >= ctl.order_deadline:
                    missed.append(head)
                    self.counters.count("order.deadline_missed")
                    log.warning("order deadline: no progress from agent %d for %.1f s at "
                                "distance %.3f; deciding without it", head, quiet, distance)
                    continue
                timeout = min(timeout, ctl.order_deadline - quiet)
            self.cv.wait(min(max(timeout, 0.01), WAIT_POLL_S))
            self.counters.count("order.wakeups")
        self.waiting = None
        waited = time.monotonic() - t0
        if waited > 1e-3:
            self.counters.count("order.waits")
        self.counters.count("order.wait_ms", int(round(waited * 1e3)))
        return waited, missed

    def _async(self) -> bool:
        return not self.control.lockstep and self.control.order == "async"

    def _peer_intents(self) -> dict[int, Intent]:
        """Peers' latest intents in id order (the engine's dict order: first decisions
        happen in id order at distance 0). In the async order stale ones expire, but a done
        peer's last intent (empty waypoints) is kept, as the engine keeps it; in the ordered
        ones an intent stands until the peer's next, as in the engine. Its age is on our
        clock, from its arrival: the sender's may be another machine's, set otherwise."""
        now = time.monotonic()
        out = {}
        for j in sorted(self.peers):
            p = self.peers[j]
            if p.intent is None:
                continue
            if (self._async() and not (p.done or p.odom_done)
                    and now - p.intent_arrived > INTENT_TTL_S):
                continue
            out[j] = p.intent
        return out

    def _wakes(self, _kind: str, sender: int) -> bool:
        """Whether a message from `sender` may end our wait: one from the peer we wait on
        (or any, while we do not wait). The rest are applied without waking us; the turn
        is judged on the whole state when we wake, so this costs latency at worst, never
        a wrong decision."""
        waiting = self.waiting
        return waiting is None or sender in waiting

    def _frontier(self, distance: float) -> tuple[float, int]:
        """The least (distance, id) at which a batch may still come: ours at `distance`,
        or an unfinished live peer's next. No batch keyed before it can arrive any more
        (a sender's batches come in order, each keyed by the distance after the last)."""
        keys = [(p.distance, j) for j, p in self.peers.items()
                if not p.done and self.stream.gone(j) != "dead"]
        return min([(distance, self.id), *keys])

    def _one_by_one(self) -> bool:
        """Whether our planner needs the engine's belief to the last bit (agent_node/core/
        planner.py: `exact_belief`): then each batch is fused alone, as the engine adds it."""
        return bool(getattr(self.planner, "exact_belief", False))

    def _fuse_safe_prefix(self, distance: float) -> bool:
        """Fuse the queued batches that come before the frontier (the lock is released
        meanwhile: the worker goes on queueing); whether there were any. Only this thread
        touches the belief."""
        batches = self.queue.take(before=self._frontier(distance))
        if not batches:
            return False
        self.cv.release()
        try:
            fuse(self.belief, batches, self.counters, one_by_one=self._one_by_one())
        finally:
            self.cv.acquire()
        return True
