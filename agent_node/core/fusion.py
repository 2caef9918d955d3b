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
"""

from __future__ import annotations

import mmap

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


def fuse(belief: GP, batches, counters=None) -> int:
    """Condition `belief` on `batches` (in the given order) in one block update; returns
    the points fused. Counts `gp.adds` and `gp.points` (the GP work an agent did)."""
    batches = [b for b in batches if len(b[1])]
    if not batches:
        return 0
    points = np.concatenate([b[1] for b in batches])
    values = np.concatenate([b[2] for b in batches])
    belief.add(points, values)
    if counters is not None:
        counters.count("gp.adds")
        counters.count("gp.points", len(points))
    return len(points)


class GrowingGP(GP):
    """The agent's own belief: GP's posterior bit for bit, with its two large arrays (the
    factor L, n x n, and the grid rows Vg, n x G) grown in place. GP.add allocates the grown
    copies while the old ones live, and freed blocks of many sizes stay mapped: at the 1,500
    measurements of a 50-agent team that was 55 MB an agent over its imports. Here both live
    in reserved buffers (anonymous memory: only the pages written become resident), L's rows
    move to their new stride and Vg's rows append, so a block update needs the grown arrays
    and its own temporaries only. L and Vg stay C-contiguous views holding the same numbers
    GP.add makes, so every reader (planners, scoring, the metric) computes the same bits.

    Only this class writes the buffers: a reader must not keep L or Vg across an add (GP.copy
    gives a plain GP of copies; no planner keeps the live arrays)."""

    RESERVE = 2048  # points a buffer holds before it is reallocated at twice the size

    def __init__(self, grid: np.ndarray, length_scale: float, noise_var: float,
                 prior_var: float = 1.0):
        super().__init__(grid, length_scale, noise_var, prior_var)
        self._cap = 0
        self._lbuf = self._vbuf = np.zeros(0)

    def copy(self) -> GP:
        plain = GP.__new__(GP)
        plain.__dict__.update({k: (v.copy() if isinstance(v, np.ndarray) else v)
                               for k, v in self.__dict__.items() if not k.startswith("_")})
        plain.grid = self.grid
        return plain

    def _extend_factor(self, lower: np.ndarray, corner: np.ndarray, rows: np.ndarray) -> None:
        """GP's L and Vg of n + m points, grown in the reserved buffers instead of copied."""
        n, g = self.n, len(self.grid)
        size = n + len(corner)
        if size > self._cap:  # reallocate: once per RESERVE points, doubling
            cap = max(self.RESERVE, 2 * self._cap, size)
            lbuf, vbuf = _reserve(cap * cap), _reserve(cap * g)
            lbuf[:n * n] = self._lbuf[:n * n]
            vbuf[:n * g] = self._vbuf[:n * g]
            self.L = self.Vg = None  # the old views go with the old buffers
            self._lbuf, self._vbuf, self._cap = lbuf, vbuf, cap
        flat = self._lbuf
        # Row i moves from i*n to i*size, the last first: a row's new place starts past the
        # old end of every row before it, so nothing is overwritten before it has moved.
        # Numpy buffers a chunk whose own old and new places overlap.
        step = 64
        for hi in range(n, 0, -step):
            lo = max(hi - step, 0)
            flat[lo * size:hi * size].reshape(hi - lo, size)[:, :n] = \
                flat[lo * n:hi * n].reshape(hi - lo, n)
        grown = flat[:size * size].reshape(size, size)
        grown[:n, n:] = 0.0
        grown[n:, :n] = lower
        grown[n:, n:] = corner
        self.L = grown
        self._vbuf[n * g:size * g] = rows.reshape(-1)
        self.Vg = self._vbuf[:size * g].reshape(size, g)


def _reserve(count: int) -> np.ndarray:
    """count doubles of anonymous memory, resident only where written."""
    return np.frombuffer(mmap.mmap(-1, max(count, 1) * 8), dtype=float, count=max(count, 1))
