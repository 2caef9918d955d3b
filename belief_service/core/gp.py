"""Incremental Gaussian-process belief with fixed hyperparameters.

Zero prior mean, Matern nu=3/2 kernel. Measurements enter by a block extension of the
Cholesky factor, so an update costs O(n^2 m + n m G) and the belief is never refit from
scratch. The grid posterior is kept up to date alongside, because every planner and the
metric read it after every move.
"""

from __future__ import annotations

import mmap

import numpy as np
from scipy.linalg import solve_triangular
from scipy.spatial.distance import cdist

from belief_service.core.lapack import solve_lower_rows

SQRT3 = np.sqrt(3.0)


def matern32(a: np.ndarray, b: np.ndarray, length_scale: float, prior_var: float = 1.0,
             dtype=np.float64):
    """Matern 3/2 covariance between point sets a (n,2) and b (m,2); the distances are
    float64, the kernel's passes run in `dtype`."""
    # scipy's cdist sums (a - b)^2 per coordinate in C, and the in-place steps below repeat
    # prior_var * (1 + r) * exp(-r) operation for operation: bit-identical to the (n, m, 2)
    # broadcast form (tests/test_core.py), with no temporaries: 2.5x faster at 256 x 900,
    # the planners' scoring size. Rows go in blocks of about _BLOCK entries, which stay in
    # cache through the five passes (every entry is computed alone: the same bits).
    a = np.asarray(a, dtype=float)
    if dtype == np.float32:
        return _matern32_single(a, np.asarray(b, dtype=float), length_scale, prior_var)
    out = np.empty((len(a), len(b)), dtype=dtype)
    step = max(1, _BLOCK // max(1, len(b)))
    for i in range(0, len(a), step):
        r = cdist(a[i:i + step], b)
        _matern_from_distance(r if dtype == np.float64 else r.astype(dtype), length_scale,
                              prior_var, out[i:i + step])
    return out


def _matern32_single(a: np.ndarray, b: np.ndarray, length_scale: float,
                     prior_var: float) -> np.ndarray:
    """matern32 in float32 throughout. Each point is one complex64 number, already scaled
    by sqrt(3) / length_scale, so that the scaled distance of every pair is one subtraction
    and one np.abs (a hypot: no cancellation), where float64 distances cast down took half
    the time (cdist). Within 1e-6 of the prior variance of the float64 kernel (3e-7 at
    the default length scale; tests/test_scoring_single.py); 1.7x faster at the
    scoring's size (280 x 530)."""
    scale = SQRT3 / length_scale
    za = ((a[:, 0] + 1j * a[:, 1]) * scale).astype(np.complex64)
    zb = ((b[:, 0] + 1j * b[:, 1]) * scale).astype(np.complex64)
    s = np.abs(za[:, None] - zb[None, :])  # (n, m) float32
    out = np.negative(s)
    np.exp(out, out=out)
    s += 1.0
    if prior_var != 1.0:
        s *= np.float32(prior_var)
    out *= s
    return out


def matern32_blocks(points: np.ndarray, length_scale: float, prior_var: float = 1.0):
    """(C, m, m): the Matern 3/2 covariance within each of C point sets (C, m, 2), the
    same bits as matern32 of a set with itself."""
    d = points[:, :, None, :] - points[:, None, :, :]
    r = np.sqrt(np.einsum("cijk,cijk->cij", d, d))
    out = np.empty_like(r)
    _matern_from_distance(r, length_scale, prior_var, out)
    return out


_BLOCK = 32768  # kernel entries a block (256 KiB)


def _matern_from_distance(r: np.ndarray, length_scale: float, prior_var: float,
                          out: np.ndarray) -> None:
    """out = prior_var * (1 + s) * exp(-s), s = sqrt(3) r / length_scale; r is consumed."""
    r *= SQRT3
    r /= length_scale
    np.negative(r, out=out)
    np.exp(out, out=out)
    r += 1.0
    if prior_var != 1.0:
        r *= prior_var
    out *= r


class GP:
    """GP posterior on a fixed evaluation grid plus arbitrary query points."""

    def __init__(self, grid: np.ndarray, length_scale: float, noise_var: float,
                 prior_var: float = 1.0):
        self.grid = np.asarray(grid, dtype=float)
        self.length_scale = float(length_scale)
        self.noise_var = float(noise_var)
        self.prior_var = float(prior_var)
        g = len(self.grid)
        self.X = np.zeros((0, 2))
        self.y = np.zeros(0)
        self.L = np.zeros((0, 0))  # chol(K(X,X) + noise I)
        self.w = np.zeros(0)  # L^-1 y
        self.Vg = np.zeros((0, g))  # L^-1 K(X, grid)
        self.grid_mean = np.zeros(g)
        self.grid_var = np.full(g, self.prior_var)

    def kernel(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return matern32(a, b, self.length_scale, self.prior_var)

    @property
    def n(self) -> int:
        return len(self.y)

    def copy(self) -> GP:
        new = GP.__new__(GP)
        new.__dict__.update({k: (v.copy() if isinstance(v, np.ndarray) else v)
                             for k, v in self.__dict__.items()})
        new.grid = self.grid  # shared, never written
        return new

    def add(self, points: np.ndarray, values: np.ndarray) -> None:
        """Condition on measurements (m,2) with values (m,), in place."""
        Z = np.asarray(points, dtype=float).reshape(-1, 2)
        yz = np.asarray(values, dtype=float).reshape(-1)
        if len(Z) != len(yz):
            raise ValueError(f"{len(Z)} points but {len(yz)} values")
        if len(Z) == 0:
            return
        if not (np.isfinite(Z).all() and np.isfinite(yz).all()):
            raise ValueError("measurement points and values must be finite")
        Kzz = self.kernel(Z, Z) + self.noise_var * np.eye(len(Z))
        if self.n:
            A = self._solve_factor(self.kernel(self.X, Z))  # (n,m)
            S = Kzz - A.T @ A
            r = yz - A.T @ self.w
            Kzg = self.kernel(Z, self.grid) - A.T @ self.Vg
        else:
            A = np.zeros((0, len(Z)))
            S, r, Kzg = Kzz, yz, self.kernel(Z, self.grid)
        L22 = np.linalg.cholesky(S)
        w2 = solve_triangular(L22, r, lower=True, check_finite=False)
        V2 = solve_triangular(L22, Kzg, lower=True, check_finite=False)
        self._extend_factor(A.T, L22, V2)  # before y grows: it reads n
        self.X = np.vstack([self.X, Z])
        self.y = np.concatenate([self.y, yz])
        self.w = np.concatenate([self.w, w2])
        self.grid_mean = self.grid_mean + V2.T @ w2
        self.grid_var = self.grid_var - np.einsum("ij,ij->j", V2, V2)

    def _extend_factor(self, lower: np.ndarray, corner: np.ndarray, rows: np.ndarray) -> None:
        """L and Vg of n + m points from those of n and the new points' blocks: L's lower
        row block and corner, Vg's rows (a subclass may grow them in place)."""
        n, m = self.n, len(corner)
        L = np.zeros((n + m, n + m))
        L[:n, :n] = self.L
        L[n:, :n] = lower
        L[n:, n:] = corner
        self.L = L
        self.Vg = np.vstack([self.Vg, rows])

    def cross(self, points: np.ndarray) -> np.ndarray:
        """L^-1 K(X, points): the building block of every posterior at points."""
        if self.n == 0:
            return np.zeros((0, len(points)))
        if not np.isfinite(points).all():
            raise ValueError("query points must be finite")
        return self._solve_factor(self.kernel(self.X, points))

    def _solve_factor(self, B: np.ndarray) -> np.ndarray:
        """L^-1 B. L is ours and finite (add checks its inputs): no scan of it by scipy (at
        n = 1600 it was a fifth of an update)."""
        return solve_triangular(self.L, B, lower=True, check_finite=False)

    def predict(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance at points (m,2)."""
        P = np.asarray(points, dtype=float).reshape(-1, 2)
        V = self.cross(P)
        mean = V.T @ self.w
        var = self.prior_var - np.einsum("ij,ij->j", V, V)
        return mean, np.maximum(var, 0.0)

    def grid_std(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.grid_var, 0.0))


class GrowingGP(GP):
    """GP's posterior bit for bit, with its two large arrays (the factor L, n x n, and the
    grid rows Vg, n x G) grown in place: the belief of the engine, the monitor and every
    agent (field.new_belief). GP.add allocates the grown copies while the old ones live: at
    the 1,500 measurements of a 50-agent team that copying was half the engine's GP time,
    and freed blocks of many sizes stayed mapped (55 MB an agent over its imports). Here
    both live in reserved buffers (anonymous memory: only the pages written become
    resident), so an update needs its own temporaries only. L's rows keep the buffer's
    stride (a solve reads them in place, core/lapack.py); Vg is laid out as GP's first update
    leaves it (see _extend_factor: a product's bits depend on its operands' layout), its
    rows appended or, column-major, its columns moved to their new stride. L and Vg are views
    of GP's numbers, so every reader (planners, scoring, the metric) computes the same
    bits.

    Only this class writes the buffers: a reader must not keep L or Vg across an add (GP.copy
    gives a plain GP of copies; no planner keeps the live arrays, and a VirtualBelief refuses
    a belief that grew since it was made)."""

    RESERVE = 2048  # points a buffer holds before it is reallocated at twice the size

    def __init__(self, grid: np.ndarray, length_scale: float, noise_var: float,
                 prior_var: float = 1.0):
        super().__init__(grid, length_scale, noise_var, prior_var)
        self._cap = 0
        self._lbuf = self._vbuf = np.zeros(0)
        self._column_major = False  # Vg's layout, settled by its first rows (_extend_factor)

    def copy(self) -> GP:
        plain = GP.__new__(GP)
        plain.__dict__.update({k: (v.copy() if isinstance(v, np.ndarray) else v)
                               for k, v in self.__dict__.items() if not k.startswith("_")})
        plain.grid = self.grid
        return plain

    def _solve_factor(self, B: np.ndarray) -> np.ndarray:
        """L^-1 B by the LAPACK routine scipy uses, on L's rows where they lie (their
        stride is the buffer's): the same bits as GP's solve, no copy of L."""
        return solve_lower_rows(self.L, B)

    def _extend_factor(self, lower: np.ndarray, corner: np.ndarray, rows: np.ndarray) -> None:
        """GP's L and Vg of n + m points, grown in the reserved buffers instead of copied."""
        n, g = self.n, len(self.grid)
        size = n + len(corner)
        if n <= 1:  # Vg's layout is settled by the update that gives it two rows
            self._column_major = _stacks_column_major(self.Vg, rows)
        if size > self._cap:  # reallocate: once per RESERVE points, doubling
            cap = max(self.RESERVE, 2 * self._cap, size)
            lbuf, vbuf = _reserve(cap * cap), _reserve(cap * g)
            lbuf[:cap * cap].reshape(cap, cap)[:n, :n] = self.L
            vbuf[:n * g] = self._vbuf[:n * g]
            self.L = self.Vg = None  # the old views go with the old buffers
            self._lbuf, self._vbuf, self._cap = lbuf, vbuf, cap
        # L's rows keep the buffer's stride (cap): new rows are written below the old ones,
        # the old ones never move, and the solves read the buffer in place (_solve_factor).
        factor = self._lbuf[:self._cap * self._cap].reshape(self._cap, self._cap)
        factor[n:size, :n] = lower
        factor[n:size, n:size] = corner
        self.L = factor[:size, :size]
        # Vg in the layout GP's np.vstack gives it (a product's bits depend on it):
        # column-major after a first update of one point, else row-major, and np.vstack
        # keeps the order of a top of two rows or more (the strides are tested against
        # GP's). One row reads the same in both orders. Column-major, its transpose (G, n)
        # grows by the same row move as L; row-major, its rows append.
        if self._column_major:
            _restride(self._vbuf, g, n, size)
            self.Vg = self._vbuf[:g * size].reshape(g, size).T
        else:
            self.Vg = self._vbuf[:size * g].reshape(size, g)
        self.Vg[n:] = rows


def _stacks_column_major(top: np.ndarray, rows: np.ndarray) -> bool:
    """Whether np.vstack([top, rows]) comes out column-major: numpy orders its output's
    axes by its inputs' strides, so two-by-two corners (the same strides) decide it."""
    probe = np.vstack([top[:2, :2], rows[:2, :2]])
    return probe.shape[0] > 1 and probe.strides[0] < probe.strides[1]


def _restride(flat: np.ndarray, count: int, old: int, new: int) -> None:
    """Move `count` rows of `old` doubles, stored back to back in `flat`, to a stride of
    `new` >= old. Row i moves from i*old to i*new, the last first: a row's new place starts
    past the old end of every row before it, so nothing is overwritten before it has moved
    (numpy buffers a chunk whose own old and new places overlap)."""
    step = 64
    for hi in range(count, 0, -step):
        lo = max(hi - step, 0)
        flat[lo * new:hi * new].reshape(hi - lo, new)[:, :old] = \
            flat[lo * old:hi * old].reshape(hi - lo, old)


def _reserve(count: int) -> np.ndarray:
    """count doubles of anonymous memory, resident only where written."""
    return np.frombuffer(mmap.mmap(-1, max(count, 1) * 8), dtype=float, count=max(count, 1))


def dense_posterior(X, y, P, length_scale, noise_var, prior_var=1.0):
    """Posterior mean and variance at P from a fresh dense solve (the naive way)."""
    X = np.asarray(X, dtype=float).reshape(-1, 2)
    if len(X) == 0:
        return np.zeros(len(P)), np.full(len(P), prior_var)
    K = matern32(X, X, length_scale, prior_var) + noise_var * np.eye(len(X))
    Ks = matern32(X, P, length_scale, prior_var)
    sol = np.linalg.solve(K, np.column_stack([np.asarray(y, float), Ks]))
    mean = Ks.T @ sol[:, 0]
    var = prior_var - np.einsum("ij,ij->j", Ks, sol[:, 1:])
    return mean, np.maximum(var, 0.0)
