"""Agent intent: a 2-D Gaussian fitted to planned waypoints, and its fusion on nodes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

INTENT_FLOOR = (1.0 / 28.0) ** 2  # keeps a one-waypoint intent a proper Gaussian


@dataclass(frozen=True)
class Intent:
    """Where an agent means to go: a Gaussian plus the planned waypoints behind it.

    waypoints are the not-yet-executed planned waypoints (what peers condition on);
    distance is the travelled distance at which the intent was made.
    """

    mean: np.ndarray  # (2,)
    cov: np.ndarray  # (2, 2)
    waypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    distance: float = 0.0


def fit_intent(points: np.ndarray, waypoints: np.ndarray | None = None,
               distance: float = 0.0) -> Intent:
    """Sample mean and ddof=0 covariance of points, plus (1/28)^2 I."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(pts) == 0:
        raise ValueError("an intent needs at least one point")
    mean = pts.mean(axis=0)
    d = pts - mean
    cov = d.T @ d / len(pts) + INTENT_FLOOR * np.eye(2)
    wp = pts if waypoints is None else np.asarray(waypoints, dtype=float).reshape(-1, 2)
    return Intent(mean, cov, wp, float(distance))


def gaussian_density(points: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    d = np.asarray(points, dtype=float) - mean
    inv = np.linalg.inv(cov)
    expo = -0.5 * np.einsum("ni,ij,nj->n", d, inv, d)
    return np.exp(expo) / (2.0 * np.pi * np.sqrt(np.linalg.det(cov)))


def fuse_intents(nodes: np.ndarray, intents) -> np.ndarray:
    """Sum of the peers' densities at each node, divided by its maximum (zeros if none)."""
    total = np.zeros(len(nodes))
    for it in intents:
        total += gaussian_density(nodes, it.mean, it.cov)
    peak = total.max() if len(total) else 0.0
    return total / peak if peak > 0 else total
