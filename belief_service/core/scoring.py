"""The fast path of `metric.predicted_traces`: the peers' plans and the candidates in one
solve against the belief, no copy of it, and only the covariances a score reads.

For C candidates of m points against G grid points and a belief of n measurements (p of
the peers' planned points on top), the earlier path formed every unique candidate point's
covariance with every other one ((Cm)^2 entries, (Cm)^2 n work) and a copy of the belief
conditioned on the peers (n^2 p + n p G, twice the n^2 p solve in `mean` mode). Here a
candidate's own covariance is its m x m block, and the peers enter as one more block of
the same triangular factor. docs/SCORING.md has the algebra, the bounds and the figures.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular

from belief_service.core.gp import GP, matern32, matern32_blocks
from belief_service.core.metric import _PAD_NOISE, PRUNE_MARGIN, VirtualBelief, high_interest


@dataclass
class PeerBlock:
    """The peers' virtual measurements as a block below the belief's Cholesky factor,
    on the grid columns `cols`: L_aug = [[L, 0], [ap^T, l22]]."""

    points: np.ndarray  # (p, 2)
    ap: np.ndarray  # (n, p)  L^-1 K(X, P)
    l22: np.ndarray  # (p, p) chol of the peers' covariance given the belief, plus noise
    w2: np.ndarray  # (p,)  the peers' whitened residual (0 in `mean` mode)
    v2: np.ndarray  # (p, len(cols)) the peers' rows of L_aug^-1 K(., grid)
    mean: np.ndarray  # (len(cols),) grid mean given belief and peers
    var: np.ndarray  # (len(cols),) grid variance given belief and peers


class PeerRows:
    """What the peers' planned points need from a belief, kept between decisions: for each
    point its column of L^-1 K(X, .) and its posterior covariance with the whole grid. The
    belief only grows (new measurements append rows to its factor), so a kept point is
    brought up to date with the new rows alone (m n work for m new measurements), and only
    a point not seen before pays the full n^2 solve. Points unused for EVICT_CALLS calls
    are dropped first: a peer's points live until it replans, and every decision but its
    own uses them, so a few calls suffice (a larger store costs more to bring up to date
    than the solves it saves)."""

    EVICT_CALLS = 4

    def __init__(self, grid_size: int):
        self._clear(grid_size)

    def _clear(self, grid_size: int) -> None:
        self.n, self.calls = 0, 0
        self.index: dict[bytes, int] = {}
        self.points = np.zeros((0, 2))
        self.ap = np.zeros((0, 0))  # (n, K)
        self.kpg = np.zeros((0, grid_size))  # (K, G)
        self.used = np.zeros(0, dtype=np.int64)
        self.last = None  # the belief's last measurement point when brought up to date

    def rows(self, gp: GP, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(L^-1 K(X, P), K(P, grid) - that^T L^-1 K(X, grid)) for the belief as it is."""
        self.calls += 1
        if gp.n < self.n or (self.n and not np.array_equal(gp.X[self.n - 1], self.last)):
            self._clear(len(gp.grid))  # not the belief these rows were made for
        self._evict()
        if gp.n > self.n:
            self._extend(gp)
        keys = [row.tobytes() for row in P]
        first = {k: i for i, k in reversed(list(enumerate(keys)))}  # a point's first row
        fresh_rows = [i for k, i in first.items() if k not in self.index]
        if fresh_rows:
            fresh = P[sorted(fresh_rows)]
            ap = gp.cross(fresh)
            kpg = gp.kernel(fresh, gp.grid) - ap.T @ gp.Vg
            for k in (row.tobytes() for row in fresh):
                self.index[k] = len(self.index)
            self.points = np.vstack([self.points, fresh])
            self.ap = np.hstack([self.ap, ap])
            self.kpg = np.vstack([self.kpg, kpg])
            self.used = np.concatenate([self.used, np.zeros(len(fresh), dtype=np.int64)])
        cols = np.array([self.index[k] for k in keys], dtype=np.int64)
        self.used[cols] = self.calls
        return self.ap[:, cols], self.kpg[cols]

    def _extend(self, gp: GP) -> None:
        """Continue the forward substitution over the belief's new rows."""
        n, m = self.n, gp.n
        if len(self.index):
            rhs = gp.kernel(gp.X[n:m], self.points) - gp.L[n:m, :n] @ self.ap
            new = solve_triangular(gp.L[n:m, n:m], rhs, lower=True, check_finite=False)
            self.ap = np.vstack([self.ap, new])
            self.kpg -= new.T @ gp.Vg[n:m]
        else:
            self.ap = np.zeros((m, 0))
        self.n, self.last = m, gp.X[m - 1].copy()

    def _evict(self) -> None:
        stale = self.used < self.calls - self.EVICT_CALLS
        if not stale.any():
            return
        keep = np.flatnonzero(~stale)
        self.points, self.ap, self.kpg = self.points[keep], self.ap[:, keep], self.kpg[keep]
        self.used = self.used[keep]
        self.index = {row.tobytes(): i for i, row in enumerate(self.points)}


_ROWS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # belief -> PeerRows


def peer_rows(gp: GP) -> PeerRows:
    if gp not in _ROWS:
        _ROWS[gp] = PeerRows(len(gp.grid))
    return _ROWS[gp]


def peer_block(vb: VirtualBelief, cols: np.ndarray) -> PeerBlock:
    """Condition on the peers' points on the grid columns `cols` (cached on vb)."""
    key = cols.tobytes()
    if key in vb._peers:
        return vb._peers[key]
    gp, P = vb.belief, vb.points
    ap, kpg = peer_rows(gp).rows(gp, P)
    S = gp.kernel(P, P) + gp.noise_var * np.eye(len(P)) - ap.T @ ap
    l22 = np.linalg.cholesky(S)
    if vb.mode == "zero":  # values 0: the residual is minus the current mean
        w2 = solve_triangular(l22, -(ap.T @ gp.w), lower=True, check_finite=False)
    else:  # the posterior mean: no residual, the mean stays
        w2 = np.zeros(len(P))
    v2 = solve_triangular(l22, kpg[:, cols], lower=True, check_finite=False)
    mean = gp.grid_mean[cols] + v2.T @ w2 if vb.mode == "zero" else gp.grid_mean[cols]
    var = gp.grid_var[cols] - np.einsum("ij,ij->j", v2, v2)
    block = PeerBlock(P, ap, l22, w2, v2, mean, var)
    vb._peers[key] = block
    return block


def fast_traces(base: GP | VirtualBelief, cand: np.ndarray, mask: np.ndarray, mu_th: float,
                beta: float, mode: str, single: bool = False) -> np.ndarray:
    """predicted_traces (same arguments, same function), computed as the module says.
    single: the cross-covariance with the grid and each candidate's finish in float32
    (the solves against the belief, the m x m factors and the sums stay float64)."""
    if isinstance(base, VirtualBelief):
        gp, vb = base.belief, base
        if gp.n != vb.size:
            raise ValueError("the belief changed since with_virtual: make the virtual belief "
                             "again for this decision")
    else:
        gp, vb = base, None
    C, m, _ = cand.shape
    G = len(gp.grid)
    prune_mean = mode == "mean" and beta >= 0
    # Grid points that can be of interest after: in `mean` mode the mean stays and the
    # variance only falls, so those of interest now (exact, the pruned terms being 0). The
    # peers, if valued at the mean, only lower the variance too: prune before them.
    if prune_mean and (vb is None or vb.mode == "mean"):
        cols = np.flatnonzero(high_interest(gp.grid_mean, gp.grid_var, mu_th, beta))
    else:
        cols = np.arange(G)
    if vb is not None:
        pb = peer_block(vb, cols)
        mean_g, var_g = pb.mean, pb.var
    else:
        pb, mean_g, var_g = None, gp.grid_mean[cols], gp.grid_var[cols]
    if prune_mean:
        sel = np.flatnonzero(high_interest(mean_g, var_g, mu_th, beta))
        cols, mean_g, var_g = cols[sel], mean_g[sel], var_g[sel]
    else:
        sel = None

    # The candidates' rows of L_aug^-1 K(., U): the belief's block, then the peers'.
    uniq, inverse = unique_rows(cand.reshape(-1, 2))
    inverse = inverse.reshape(C, m)
    blocks = [(gp.cross(uniq), gp.w, gp.Vg, cols)]  # (rows of U, of w, of the grid, columns)
    if pb is not None:
        vu2 = solve_triangular(pb.l22, gp.kernel(pb.points, uniq) - pb.ap.T @ blocks[0][0],
                               lower=True, check_finite=False)
        blocks.append((vu2, pb.w2, pb.v2, np.arange(len(pb.mean)) if sel is None else sel))

    # Each candidate's own m x m posterior covariance, plus noise (padding: no information).
    S = matern32_blocks(cand, gp.length_scale, gp.prior_var)
    for vu, *_ in blocks:
        wc = np.ascontiguousarray(vu[:, inverse].transpose(1, 2, 0))  # (C, m, rows)
        S -= wc @ wc.transpose(0, 2, 1)
    noise = np.where(mask, gp.noise_var, _PAD_NOISE)
    S += noise[:, :, None] * np.eye(m)[None]
    linv = np.linalg.inv(np.linalg.cholesky(S))  # (C, m, m), m is small
    if mode == "zero":
        mu_u = sum(vu.T @ w for vu, w, *_ in blocks)  # the candidate points' current mean
        resid = np.where(mask, -mu_u[inverse], 0.0)  # value 0 minus current mean
        z = np.einsum("cij,cj->ci", linv, resid)  # whitened: the mean moves by A^T z
        keep = zero_mode_keep(mean_g, var_g, z, mu_th, beta)
        cols, mean_g, var_g = cols[keep], mean_g[keep], var_g[keep]
        blocks = [(vu, w, vg, c[keep]) for vu, w, vg, c in blocks]
    dtype = np.float32 if single else np.float64
    kug = matern32(uniq, gp.grid[cols], gp.length_scale, gp.prior_var, dtype)  # (U, G')
    for vu, _, vg, c in blocks:  # minus what the belief and the peers explain already
        kug -= vu.T.astype(dtype, copy=False) @ vg[:, c].astype(dtype, copy=False)
    if single:
        linv, z = linv.astype(dtype), None if mode != "zero" else z.astype(dtype)
        var_g, mean_g = var_g.astype(dtype), mean_g.astype(dtype)
    # Candidates in steps of about _CHUNK pairs, which bounds the (c, m, G') products
    # (each candidate's score is computed alone: the same numbers as all at once).
    full = np.zeros((C, G))  # summed over a full grid row, zeros elsewhere: the earlier order
    step = max(1, _CHUNK // max(1, m * len(cols)))
    for s in range(0, C, step):
        A = linv[s:s + step] @ kug[inverse[s:s + step]]  # (c, m, G')
        var = var_g[None, :] - np.einsum("cmg,cmg->cg", A, A)
        if mode == "zero":
            mean = mean_g[None, :] + np.einsum("cmg,cm->cg", A, z[s:s + step])
        else:
            mean = np.broadcast_to(mean_g, var.shape)
        np.maximum(var, 0.0, out=var)
        var[~high_interest(mean, var, mu_th, beta)] = 0.0
        full[s:s + step, cols] = var
    return full.sum(axis=1)


# (candidate point, grid point) pairs a step. Fewer, larger steps won on this machine at
# every size measured (37 x 8 x 500 in float32 to 256 x 8 x 900 in float64: 1.4-1.7x
# faster than 32,768 pairs a step, the numpy calls a step being the cost); past it,
# 256 candidates in float64 slowed again (2 MB a step).
_CHUNK = 262144


def unique_rows(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """np.unique(points, axis=0, return_inverse=True) for (k, 2) points, the same rows in
    the same order (x, then y), by a lexsort: 4x faster than numpy's sort of row records,
    which was 4% of a decision's scoring."""
    order = np.lexsort((points[:, 1], points[:, 0]))
    ranked = points[order]
    first = np.empty(len(ranked), dtype=bool)
    first[:1] = True
    np.not_equal(ranked[1:, 0], ranked[:-1, 0], out=first[1:])
    first[1:] |= ranked[1:, 1] != ranked[:-1, 1]
    inverse = np.empty(len(ranked), dtype=np.intp)
    inverse[order] = np.cumsum(first) - 1
    return ranked[first], inverse


def zero_mode_keep(mean: np.ndarray, var: np.ndarray, z: np.ndarray, mu_th: float,
                   beta: float) -> np.ndarray:
    """Grid points (of `mean`, `var`) some candidate may bring into the interest area, with
    values 0. A candidate moves a point's mean by a^T z and its variance to var - |a|^2,
    where |a|^2 <= var: so mean + sqrt(var) (|z| + max(beta, 0)) bounds the interest test
    after it. A point whose bound stays PRUNE_MARGIN below mu_th for every candidate scores
    0 for each; it is left out (docs/SCORING.md; tests/test_scoring.py)."""
    zmax = float(np.sqrt(np.einsum("ci,ci->c", z, z).max())) if len(z) else 0.0
    bound = mean + np.sqrt(np.maximum(var, 0.0)) * (zmax + max(beta, 0.0))
    return bound >= mu_th - PRUNE_MARGIN
