"""What one process knows of each agent of its team, and whether that agent is still
there: dead (its liveliness token went away, for good) or hung (no odometry for HANG_S, and
no flood on our side meanwhile; it comes back when its odometry does). Peer, and the
Liveness mixin of TeamStream (belief_service/transport/stream.py), whose state it reads.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

HANG_S = 3.0  # a peer with no odometry for this long is hung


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
