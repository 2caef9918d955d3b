"""GP hyperparameters from data: the Matern 3/2 length scale, signal variance and noise that
maximise the marginal likelihood of a subsample of a field (or of recorded measurements).

The values are centred first (a constant mean, estimated): the belief's prior mean is zero,
but a zero-mean fit to values in [0, 1] would read the field's offset as a longer length
scale. Lengths are in unit-square terms; a scenario file writes them in its own units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import minimize

from belief_service.core.gp import matern32

# Search box (unit-square lengths): a length scale below a grid cell or above the square
# cannot be told from white noise or a constant.
LENGTH_BOUNDS = (0.01, 3.0)
NOISE_BOUNDS = (1e-8, 1.0)  # relative to the signal variance


@dataclass(frozen=True)
class Fit:
    length_scale: float
    signal_var: float
    noise_var: float
    mean: float
    log_likelihood: float  # per point, at the optimum
    points: int

    def as_table(self, extent: float = 1.0) -> dict:
        """For a scenario file's [fit] table: lengths in the file's units."""
        return {"length_scale": self.length_scale * extent, "signal_var": self.signal_var,
                "noise_var": self.noise_var, "mean": self.mean,
                "log_likelihood_per_point": self.log_likelihood, "points": self.points,
                "method": "maximum marginal likelihood, Matern 3/2 (aid fit)"}


def neg_log_likelihood(theta: np.ndarray, groups: list[tuple[np.ndarray, np.ndarray]]) -> float:
    """-log p(y | X) summed over independent groups (windows or episodes), for theta =
    log(length scale, signal variance, relative noise)."""
    return sum(_group_nll(theta, X, y) for X, y in groups)


def _group_nll(theta: np.ndarray, X: np.ndarray, y: np.ndarray) -> float:
    ls, var, rel = np.exp(theta)
    K = matern32(X, X, ls, var)
    K[np.diag_indices_from(K)] += var * rel
    try:
        c = cho_factor(K, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        return 1e25
    alpha = cho_solve(c, y, check_finite=False)
    logdet = 2.0 * np.log(np.diag(c[0])).sum()
    return float(0.5 * (y @ alpha + logdet + len(y) * np.log(2.0 * np.pi)))


def fit_matern(groups: list[tuple[np.ndarray, np.ndarray]], starts=(0.05, 0.3)) -> Fit:
    """Maximum marginal likelihood over independent groups of (points, values), sharing
    the hyperparameters, each group centred on its own mean; from a few starting length
    scales (the likelihood can have more than one mode), the best optimum wins."""
    centred, means = [], []
    for X, y in groups:
        X = np.asarray(X, dtype=float).reshape(-1, 2)
        y = np.asarray(y, dtype=float).ravel()
        if len(X) != len(y) or not (np.isfinite(X).all() and np.isfinite(y).all()):
            raise ValueError("the points and values to fit must be finite and as many")
        means.append(float(y.mean()) if len(y) else 0.0)
        centred.append((X, y - means[-1]))
    n = sum(len(y) for _, y in centred)
    if n < 10:
        raise ValueError(f"{n} points are too few to fit a length scale (at least 10)")
    var0 = max(float(np.mean(np.concatenate([y for _, y in centred]) ** 2)), 1e-12)
    bounds = [np.log(LENGTH_BOUNDS), np.log([var0 * 1e-3, var0 * 1e3]), np.log(NOISE_BOUNDS)]
    best = None
    for ls in starts:
        theta0 = np.log([ls, var0, 1e-4])
        res = minimize(neg_log_likelihood, theta0, args=(centred,), method="L-BFGS-B",
                       bounds=bounds)
        if best is None or res.fun < best.fun:
            best = res
    ls, var, rel = np.exp(best.x)
    return Fit(float(ls), float(var), float(var * rel), float(np.mean(means)),
               float(-best.fun / n), n)


def subsample(truth, rng: np.random.Generator, points: int) -> tuple[np.ndarray, np.ndarray]:
    """`points` uniform points of the unit square and the truth there."""
    X = rng.uniform(0.0, 1.0, size=(points, 2))
    return X, np.asarray(truth(X), dtype=float)
