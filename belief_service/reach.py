"""The world's physics for measurement queries: an agent is answered only for points it
could have reached on foot, so that a compromised agent cannot map the field without
moving.

Measurements fall every `spacing` of path (agent_node.core.episode), so consecutive measured
points are at most `spacing` apart in a straight line, the first at most `spacing` from
the start, and a whole walk holds at most budget / spacing + 1 of them. Each agent's walk
is followed from its last measured point; a request that breaks the chain, or the
budget, is refused and changes nothing. A repeat of the last request (a reply lost on the
way) gets the same answer again. A token bucket limits each agent's requests per second.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

RATE_PER_S = 200.0  # an agent's requests per second (one a decision: far below)
BURST = 200.0
SLACK = 1e-6  # relative tolerance on a step (float rounding along the path)


@dataclass
class Walk:
    """One agent's walk as the world has answered it."""

    last: np.ndarray  # the last measured point (the start before any)
    measured: int = 0
    repeat: tuple[bytes, object] | None = None  # (the last request's points, its answer)
    tokens: float = BURST
    refilled: float = field(default_factory=time.monotonic)

    def allow(self, now: float | None = None) -> bool:
        """Take one token of the rate limit (False: over it)."""
        now = time.monotonic() if now is None else now
        self.tokens = min(BURST, self.tokens + (now - self.refilled) * RATE_PER_S)
        self.refilled = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class Reach:
    """Every agent's walk of one episode."""

    def __init__(self, start: np.ndarray, agents: int, spacing: float, budget: float):
        self.spacing, self.budget = spacing, budget
        self.most = int(np.floor(budget / spacing + 1e-6)) + 1
        self.walks = {j: Walk(np.asarray(start, float).copy()) for j in range(agents)}

    def check(self, agent: int, points: np.ndarray) -> str | None:
        """Why `agent` may not measure `points` now (None: it may); changes nothing."""
        walk = self.walks.get(agent)
        if walk is None:
            return "unknown_agent"
        pts = np.asarray(points, float).reshape(-1, 2)
        if not len(pts):
            return None
        if walk.measured + len(pts) > self.most:
            return "beyond_budget"
        chain = np.vstack([walk.last[None], pts])
        steps = np.linalg.norm(np.diff(chain, axis=0), axis=1)
        if steps.max() > self.spacing * (1 + SLACK) + 1e-9:
            return "unreachable"
        return None

    def take(self, agent: int, points: np.ndarray, answer) -> None:
        """Record an answered request: the walk goes on from its last point."""
        walk = self.walks[agent]
        pts = np.asarray(points, float).reshape(-1, 2)
        if len(pts):
            walk.last = pts[-1].copy()
            walk.measured += len(pts)
        walk.repeat = (pts.tobytes(), answer)

    def repeated(self, agent: int, points: np.ndarray):
        """The answer to `agent`'s last request if this is the same one again, else None."""
        walk = self.walks.get(agent)
        if walk is None or walk.repeat is None:
            return None
        key = np.asarray(points, float).reshape(-1, 2).tobytes()
        return walk.repeat[1] if walk.repeat[0] == key else None
