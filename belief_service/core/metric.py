"""High-interest area, covariance trace, and the planners' hot path: the predicted trace
after hypothetical (virtual) measurements along each of C candidate paths.

How the scoring is computed, what it reuses and the bounds it prunes with: docs/SCORING.md.
`AID_SCORING=reference` in the environment selects the earlier way (a copy of the belief
conditioned on the peers' plans, the candidates' full point-by-point covariance), kept to
compare against.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from belief_service.core.gp import GP, dense_posterior

VirtualValue = Literal["zero", "mean"]
VIRTUAL_MODES = ("zero", "mean")
_PAD_NOISE = 1e12  # padded candidate points get this noise: they carry no information
SCORING_ENV = "AID_SCORING"  # "reference": the earlier scoring path, for comparisons
PRUNE_MARGIN = 1e-9  # how far below mu_th the zero-mode bound must put a grid point
PRECISIONS = ("double", "single")  # the candidates' cross-covariance work in float64 or float32


def reference_scoring() -> bool:
    return os.environ.get(SCORING_ENV, "") == "reference"


def high_interest(mean: np.ndarray, var: np.ndarray, mu_th: float, beta: float) -> np.ndarray:
    """Grid points with mu + beta * sigma >= mu_th (sigma: the standard deviation)."""
    return mean + beta * np.sqrt(np.maximum(var, 0.0)) >= mu_th


def covariance_trace(gp: GP, mu_th: float, beta: float) -> float:
    """Sum of posterior variances over the current high-interest area."""
    mask = high_interest(gp.grid_mean, gp.grid_var, mu_th, beta)
    return float(gp.grid_var[mask].sum())


def virtual_values(gp: GP, points: np.ndarray, mode: VirtualValue) -> np.ndarray:
    """The values virtual measurements take: 0 (the paper's code) or the posterior mean."""
    if mode == "zero":
        return np.zeros(len(points))
    if mode == "mean":
        return gp.predict(points)[0]
    raise ValueError(f"unknown virtual value mode {mode!r} (use 'zero' or 'mean')")


@dataclass
class VirtualBelief:
    """The belief with virtual measurements at `points` (the peers' plans), not yet
    conditioned: predicted_traces conditions on them in the same solve as the candidates,
    so no decision copies the belief. Read-only; valid while the belief does not change."""

    belief: GP
    points: np.ndarray
    mode: VirtualValue
    size: int  # the belief's measurement count when made
    _peers: dict = field(default_factory=dict, repr=False)  # grid columns -> _PeerBlock

    def gp(self) -> GP:
        """A copy of the belief conditioned on the virtual measurements (the earlier way)."""
        out = self.belief.copy()
        out.add(self.points, virtual_values(self.belief, self.points, self.mode))
        return out


def with_virtual(gp: GP, points: np.ndarray, mode: VirtualValue) -> GP | VirtualBelief:
    """gp with virtual measurements at points (e.g. peers' plans), for predicted_traces."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(points) == 0:
        return gp
    if mode not in VIRTUAL_MODES:
        raise ValueError(f"unknown virtual value mode {mode!r} (use 'zero' or 'mean')")
    if not np.isfinite(points).all():
        raise ValueError("virtual measurement points must be finite")
    vb = VirtualBelief(gp, points, mode, gp.n)
    return vb.gp() if reference_scoring() else vb


def predicted_traces(gp: GP | VirtualBelief, candidates: np.ndarray, mu_th: float,
                     beta: float, mode: VirtualValue,
                     mask: np.ndarray | None = None,
                     precision: str = "double") -> np.ndarray:
    """Predicted covariance trace after measuring along each candidate, vectorised.

    candidates: (C, m, 2) virtual measurement points; mask (C, m) marks real ones (padding
    lets candidates of different lengths share one batch). The high-interest area is
    re-predicted from the virtual values, as the reference does. precision "single" runs
    the candidates' cross-covariance with the grid in float32: faster, an approximation
    (docs/SCORING.md, "Single precision"); the reference path is always double.
    """
    cand = np.asarray(candidates, dtype=float)
    C, m, _ = cand.shape
    if mask is None:
        mask = np.ones((C, m), dtype=bool)
    if mode not in VIRTUAL_MODES:
        raise ValueError(f"unknown virtual value mode {mode!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"unknown scoring precision {precision!r} (use 'double' or 'single')")
    if precision == "single" and mode != "mean":
        # Values 0 move the mean, and the interest test flips on float32's error: traces
        # moved by up to 3.5% on random beliefs, against 7e-6 in `mean` mode.
        raise ValueError("scoring precision 'single' needs virtual values 'mean'")
    if reference_scoring():
        base = gp.gp() if isinstance(gp, VirtualBelief) else gp
        return _reference_traces(base, cand, mask, mu_th, beta, mode)
    from belief_service.core.scoring import fast_traces

    return fast_traces(gp, cand, mask, mu_th, beta, mode, single=precision == "single")


def _reference_traces(gp: GP, cand: np.ndarray, mask: np.ndarray, mu_th: float, beta: float,
                      mode: VirtualValue) -> np.ndarray:
    """The earlier scoring: every unique candidate point against every other one."""
    if mode == "mean" and beta >= 0:
        # The mean stays and the variance only falls, so a grid point of no interest now is
        # of none after: score on the others. Exact, the pruned terms being 0.
        keep = np.flatnonzero(high_interest(gp.grid_mean, gp.grid_var, mu_th, beta))
        if len(keep) < len(gp.grid):
            return _traces_on(gp, cand, mask, mode, mu_th, beta, keep)
    return _traces_on(gp, cand, mask, mode, mu_th, beta, None)


def _traces_on(gp: GP, cand: np.ndarray, mask: np.ndarray, mode: VirtualValue, mu_th: float,
               beta: float, keep: np.ndarray | None) -> np.ndarray:
    """predicted_traces over the grid points `keep` (None: all); the sums run over a full
    grid row, zeros elsewhere, so they add in the same order as over the whole grid."""
    C, m, _ = cand.shape
    grid, Vg = gp.grid, gp.Vg
    grid_var, grid_mean = gp.grid_var, gp.grid_mean
    if keep is not None:
        grid, Vg, grid_var, grid_mean = grid[keep], Vg[:, keep], grid_var[keep], grid_mean[keep]
    # Candidates share tree prefixes: work on the unique points once.
    flat = cand.reshape(-1, 2)
    uniq, inverse = np.unique(flat, axis=0, return_inverse=True)
    inverse = inverse.reshape(C, m)
    Vu = gp.cross(uniq)  # (n, U)
    Kug = gp.kernel(uniq, grid) - Vu.T @ Vg  # posterior cross-covariance (U, G)
    Kuu = gp.kernel(uniq, uniq) - Vu.T @ Vu
    mu_u = Vu.T @ gp.w

    S = Kuu[inverse[:, :, None], inverse[:, None, :]]  # (C, m, m)
    noise = np.where(mask, gp.noise_var, _PAD_NOISE)
    S = S + noise[:, :, None] * np.eye(m)[None]
    Linv = np.linalg.inv(np.linalg.cholesky(S))  # (C, m, m), m is small
    A = Linv @ Kug[inverse]  # (C, m, G)
    var = grid_var[None, :] - np.einsum("cmg,cmg->cg", A, A)
    if mode == "zero":
        resid = np.where(mask, -mu_u[inverse], 0.0)  # value 0 minus current mean
        mean = grid_mean[None, :] + np.einsum("cmg,cm->cg", A,
                                              np.einsum("cij,cj->ci", Linv, resid))
    elif mode == "mean":
        mean = np.broadcast_to(grid_mean, var.shape)
    else:
        raise ValueError(f"unknown virtual value mode {mode!r}")
    terms = np.where(high_interest(mean, var, mu_th, beta), np.maximum(var, 0.0), 0.0)
    if keep is not None:
        full = np.zeros((C, len(gp.grid)))
        full[:, keep] = terms
        terms = full
    return terms.sum(axis=1)


def predicted_trace_naive(X, y, candidate: np.ndarray, grid: np.ndarray, length_scale: float,
                          noise_var: float, mu_th: float, beta: float,
                          mode: VirtualValue) -> float:
    """One candidate scored by a fresh GP fit on everything (the paper code's way)."""
    X = np.asarray(X, dtype=float).reshape(-1, 2)
    y = np.asarray(y, dtype=float).reshape(-1)
    cand = np.asarray(candidate, dtype=float).reshape(-1, 2)
    if mode == "zero":
        yv = np.zeros(len(cand))
    else:
        yv = dense_posterior(X, y, cand, length_scale, noise_var)[0]
    mean, var = dense_posterior(np.vstack([X, cand]), np.concatenate([y, yv]), grid,
                                length_scale, noise_var)
    mask = high_interest(mean, var, mu_th, beta)
    return float(var[mask].sum())
