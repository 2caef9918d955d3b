"""Lazy fusion: peers' measurements wait in a queue until the agent needs its belief.

Why: an agent of a team of N hears N - 1 batches for each of its own decisions. Fused one
by one, each costs a block extension of the GP that copies its whole factor and grid
cross-covariance (O(n^2 + nG) memory traffic, n the measurements held); at 50 agents that
was most of a team's time, paid by every process. Queued, they cost a list append, and
when the agent plans they enter the belief in one block update, in the engine's event order
(decision distance, agent id). The posterior is the same; only the rounding of the
triangular solves differs (1e-16 relative, tests/test_crowd.py).

A queue that passes BOUND_POINTS is fused early, in blocks, but only its safe prefix: the
batches that no batch still to come can precede in the event order (FusionQueue.safe). So
is the queue of an agent that is next (one peer alone blocks it: agent_node/turn.py), which
then fuses while that peer decides, and at its turn only that peer's batch.

The agent of a planner with `exact_belief` (the diffusion planners: agent_node/core/
planner.py) fuses the same batches at the same moments, but one by one (`one_by_one`): the
engine's own arithmetic, so its belief is the engine's to the last bit. A network's
waypoints follow its input's last bits where a choice among discrete candidates does not,
and blocks once moved a 50-agent `aid` trace by 0.5% (docs/SCALE.md); one by one costs
the O(n^2 + nG) traffic of each batch (1.5-1.9 s of CPU for 750 batches at n = 1,500,
against 0.2 s in blocks of 49).
"""

from __future__ import annotations

import numpy as np

from belief_service.core.gp import GP

# Past this many queued points the waiting agent fuses the safe prefix, so that one block
# stays a few hundred points (a block's Cholesky is cubic in its size).
BOUND_POINTS = 512

Key = tuple[float, int]  # (decision distance, agent id): the engine's event order


class FusionQueue:
    """Measurement batches not yet in the belief, each keyed by its event order. Not
    thread-safe: the agent's lock guards it (put on the stream's worker, take on the
    agent's thread)."""

    def __init__(self) -> None:
        self._items: list[tuple[Key, np.ndarray, np.ndarray]] = []
        self.points = 0

    def __len__(self) -> int:
        return len(self._items)

    def put(self, key: Key, points, values) -> None:
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        self._items.append((key, points, np.asarray(values, dtype=float).reshape(-1)))
        self.points += len(points)

    def take(self, before: Key | None = None) -> list[tuple[Key, np.ndarray, np.ndarray]]:
        """The queued batches (those keyed before `before`, or all), in event order; they
        leave the queue."""
        self._items.sort(key=lambda b: b[0])
        n = len(self._items) if before is None else \
            sum(1 for b in self._items if b[0] < before)
        out, self._items = self._items[:n], self._items[n:]
        self.points -= sum(len(b[1]) for b in out)
        return out

    @staticmethod
    def safe(frontier: list[Key]) -> Key | None:
        """The key before which nothing can still arrive: the least next decision key of
        the unfinished agents (`frontier`, each (distance, id) after its latest batch).
        Every batch still to come is keyed at or after its sender's entry."""
        return min(frontier) if frontier else None


def fuse(belief: GP, batches, counters=None, one_by_one: bool = False) -> int:
    """Condition `belief` on `batches` (in the given order) in one block update, or in an
    update each (`one_by_one`, as the engine adds them); returns the points fused. Counts
    `gp.adds` and `gp.points` (the GP work an agent did)."""
    batches = [b for b in batches if len(b[1])]
    if not batches:
        return 0
    if one_by_one and len(batches) > 1:
        return sum(fuse(belief, [b], counters) for b in batches)
    if belief.n == 0 and len(batches[0][1]) == 1 and len(batches) > 1:
        # The engine's first update alone: a GP's layout follows its first update (one
        # point: column-major grid rows), and a product's bits follow the layout.
        fused = fuse(belief, batches[:1], counters)
        return fused + fuse(belief, batches[1:], counters)
    points = np.concatenate([b[1] for b in batches])
    values = np.concatenate([b[2] for b in batches])
    belief.add(points, values)
    if counters is not None:
        counters.count("gp.adds")
        counters.count("gp.points", len(points))
    return len(points)
