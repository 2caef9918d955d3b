"""The seeded world: ground-truth field, start point and roadmap.

A seed fixes all three (docs/DESIGN.md), each from its own random stream so that changing one
part of the world generator never shifts the others.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from belief_service.core.gp import GrowingGP
from belief_service.core.procedural import PlumeField, fractal_terrain
from belief_service.core.raster import RasterField, cached_raster
from belief_service.core.scenario import Scenario
from belief_service.core.sources import Bumps, Plume, Raster, Terrain

# A raster's window (angle, mirror, centre) has its own stream: a new kind of source never
# shifts the draws of another.
_FIELD_STREAM, _START_STREAM, _ROADMAP_STREAM, _WINDOW_STREAM = 0, 1, 2, 3
PLANNER_STREAM = 1000  # planners draw from default_rng([seed, PLANNER_STREAM + agent_id])


def grid_points(n: int) -> np.ndarray:
    """The n x n evaluation grid, linspace(0, 1, n) on each axis, as (n*n, 2) points."""
    axis = np.linspace(0.0, 1.0, n)
    xx, yy = np.meshgrid(axis, axis, indexing="ij")
    return np.column_stack([xx.ravel(), yy.ravel()])


@dataclass(frozen=True)
class GaussianField:
    """Sum of axis-aligned 2-D Gaussian bumps, normalised by its maximum on the grid.

    The per-axis variance is sqrt(v) with v ~ U[5e-5, 2e-4], as in the reference code
    (it divides by sqrt(v) where a variance belongs); amplitude 1/(2 pi sqrt(vx) sqrt(vy)).
    """

    means: np.ndarray  # (n, 2)
    variances: np.ndarray  # (n, 2) the v of each axis
    scale: float  # 1 / max over the grid

    @classmethod
    def sample(cls, rng: np.random.Generator, grid: np.ndarray, peaks=(8, 12),
               width=(5e-5, 2e-4)) -> GaussianField:
        n = int(rng.integers(peaks[0], peaks[1] + 1))
        means = rng.uniform(0.0, 1.0, size=(n, 2))
        variances = rng.uniform(width[0], width[1], size=(n, 2))
        raw = cls(means, variances, 1.0)
        return cls(means, variances, 1.0 / float(raw(grid).max()))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        points = np.atleast_2d(np.asarray(points, dtype=float))
        sd2 = np.sqrt(self.variances)  # effective per-axis variance
        amp = 1.0 / (2.0 * np.pi * np.sqrt(sd2[:, 0] * sd2[:, 1]))
        d = points[:, None, :] - self.means[None, :, :]
        expo = -0.5 * (d[..., 0] ** 2 / sd2[:, 0] + d[..., 1] ** 2 / sd2[:, 1])
        return self.scale * (amp * np.exp(expo)).sum(axis=1)


class Truth(Protocol):
    """A ground truth: values at points of the unit square, normalised on the grid."""

    def __call__(self, points: np.ndarray) -> np.ndarray: ...


def make_truth(scenario: Scenario, seed: int, grid: np.ndarray) -> Truth:
    """The seed's truth from the scenario's field source (None: the paper's bumps)."""
    spec = scenario.field
    rng = np.random.default_rng([seed, _FIELD_STREAM])
    if spec is None:
        return GaussianField.sample(rng, grid)
    if isinstance(spec, Bumps):
        return GaussianField.sample(rng, grid, spec.peaks, spec.width)
    if isinstance(spec, Raster):
        cells = cached_raster(spec.path, spec.sha256, spec.key, spec.band)
        window = np.random.default_rng([seed, _WINDOW_STREAM])
        return RasterField.draw(cells, window, grid, spec.window, spec.rotate, spec.flip,
                                spec.path)
    if isinstance(spec, Terrain):  # the whole generated raster, no window to draw
        cells = fractal_terrain(rng, spec.cells, spec.beta)
        return RasterField.draw(cells, rng, grid, None, rotate=False, flip=False)
    if isinstance(spec, Plume):
        return PlumeField.sample(rng, grid, spec)
    raise ValueError(f"unknown field source {spec!r}")


@dataclass(frozen=True)
class Roadmap:
    """PRM: uniform nodes plus the start point (last), each linked to its k nearest."""

    nodes: np.ndarray  # (N, 2), the start point is nodes[-1]
    neighbors: np.ndarray  # (N, k) indices of the k nearest other nodes

    @classmethod
    def sample(cls, rng: np.random.Generator, start: np.ndarray, n: int, k: int) -> Roadmap:
        nodes = np.vstack([rng.uniform(0.0, 1.0, size=(n, 2)), start[None, :]])
        _, idx = cKDTree(nodes).query(nodes, k=k + 1)
        return cls(nodes, idx[:, 1:].astype(np.int64))

    @property
    def start_index(self) -> int:
        return len(self.nodes) - 1


@dataclass(frozen=True)
class Environment:
    """Everything a seed fixes for one episode."""

    seed: int
    scenario: Scenario
    grid: np.ndarray = field(repr=False)
    truth: Truth = field(repr=False)
    start: np.ndarray = field(repr=False)

    @classmethod
    def make(cls, scenario: Scenario, seed: int) -> Environment:
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        grid = grid_points(scenario.grid)
        return cls(seed, scenario, grid, make_truth(scenario, seed, grid), start_point(seed))

    @cached_property
    def roadmap(self) -> Roadmap:
        # Built on first use: only the diffusion planner needs it.
        return make_roadmap(self.scenario, self.seed)

    def measure(self, points: np.ndarray) -> np.ndarray:
        """Noise-free field values at points (the reference measures without noise)."""
        return self.truth(points)


def new_belief(scenario: Scenario) -> GrowingGP:
    """An empty belief on the scenario's evaluation grid (grown in place: GP's bits)."""
    return GrowingGP(grid_points(scenario.grid), scenario.length_scale, scenario.noise_var)


def start_point(seed: int) -> np.ndarray:
    """The team's common start; agents may know it without seeing the truth."""
    return np.random.default_rng([seed, _START_STREAM]).uniform(0.0, 1.0, size=2)


def make_roadmap(scenario: Scenario, seed: int) -> Roadmap:
    """The episode's PRM, shared by all its agents (computable without the truth)."""
    rng = np.random.default_rng([seed, _ROADMAP_STREAM])
    return Roadmap.sample(rng, start_point(seed), scenario.roadmap_nodes, scenario.roadmap_k)


def planner_rng(seed: int, agent_id: int) -> np.random.Generator:
    """The planner's own stream for (seed, agent id): same in a bench and on the bus."""
    return np.random.default_rng([seed, PLANNER_STREAM + agent_id])
