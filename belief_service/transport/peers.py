"""What one process knows of each agent of its team, and whether that agent is still
there: dead (its liveliness token went away, for good) or hung (no odometry for HANG_S, and
no flood on our side meanwhile; it comes back when its odometry does). Peer, and the
Liveness mixin of TeamStream (belief_service/transport/stream.py), whose state it reads.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

HANG_S = 3.0  # a peer with no odometry for this long is hung (12 heartbeats)
# Odometry heartbeat period (4 Hz) of a team of up to TEAM_HEARTBEATS_PER_S / 4 agents.
# The monitor and the launcher hear every agent's, each a wake-up of their process: at 50
# agents on 2 cores the heartbeats were 18% of the team's time (docs/SCALE.md), so a larger
# team beats more slowly, and its hang verdict waits as many heartbeats.
HEARTBEAT_S = 0.25
TEAM_HEARTBEATS_PER_S = 50.0


def heartbeat_s(agents: int) -> float:
    """An agent's heartbeat period in a team of `agents`: 0.25 s up to 12 agents, then
    slower, so that the team sends at most TEAM_HEARTBEATS_PER_S a second."""
    return max(HEARTBEAT_S, agents / TEAM_HEARTBEATS_PER_S)


def hang_s(agents: int) -> float:
    """The silence after which an agent of a team of `agents` is hung: 12 heartbeats
    (HANG_S up to 12 agents, 12 s at 50)."""
    return HANG_S * heartbeat_s(agents) / HEARTBEAT_S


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
    # Batches that came before the one they follow (seq -> batch; transport/reorder.py),
    # since when, and which seq we last asked again for, when.
    held: dict = field(default_factory=dict)
    held_since: float = 0.0
    asked_seq: int = -1
    asked_at: float = 0.0

    @property
    def finished(self) -> bool:
        return self.done or self.dead or self.hung


class Liveness:
    """Dead and hung, judged on arrival times (queued messages included)."""

    def heard(self, j: int) -> float:
        """When agent j's latest odometry arrived, counting what still waits in the inbox:
        liveness is judged on arrivals, not on how far the worker has got."""
        queued = self.inbox.newest(("odom", j))
        last = self.peers[j].last_odom
        return last if queued is None else max(last, queued)

    def gone(self, j: int, now: float | None = None) -> str | None:
        """"dead" (token gone), "hung" (no odometry for hang_s, and no flood on our side
        in that time: a flood may delay this, never fake it) or None."""
        if self._died(j):
            return "dead"
        now = time.monotonic() if now is None else now
        quiet = now - max(self.heard(j), self.flooded)
        return "hung" if quiet > self.hang_s else None

    @property
    def hang_s(self) -> float:
        """This team's hang verdict: no odometry for this long (hang_s of its size)."""
        return HANG_S if self.control is None else hang_s(self.control.agents)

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
