"""Procedural ground truths the project owns, each a pure function of its rng: fractal
terrain (spectral synthesis) and advection-diffusion plumes. For training on more than
one kind of world, and for tests that need a raster-like field without a file."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import k0e

from belief_service.core.sources import Plume


def fractal_terrain(rng: np.random.Generator, cells: int = 65, beta: float = 3.0) -> np.ndarray:
    """A cells x cells height map whose power spectrum falls as f^-beta (white noise
    shaped in the Fourier domain; 2 is rough, 3 hills, 4 smooth); mean 0, std 1."""
    noise = rng.standard_normal((cells, cells))
    fy = np.fft.fftfreq(cells)[:, None]
    fx = np.fft.rfftfreq(cells)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = np.inf  # no mean
    shaped = np.fft.rfft2(noise) * f ** (-beta / 2.0)
    z = np.fft.irfft2(shaped, s=(cells, cells))
    return (z - z.mean()) / z.std()


@dataclass(frozen=True)
class PlumeField:
    """Concentration of point sources in a uniform wind, the steady solution of the 2-D
    advection-diffusion equation: c = q exp(a x') K0(a r), with x' the downwind distance,
    r the distance to the source and a = wind / (2 diffusivity); r is floored at a small
    radius (the source's size), and the sum is normalised by its grid maximum."""

    sources: np.ndarray  # (k, 2)
    strengths: np.ndarray  # (k,)
    wind: np.ndarray  # (2,) unit vector
    a: float
    scale: float = 1.0
    r0: float = 0.04  # the source's radius: its plume, not its centre, is what is mapped

    def __call__(self, points: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(np.asarray(points, dtype=float))
        d = p[:, None, :] - self.sources[None, :, :]
        r = np.maximum(np.linalg.norm(d, axis=-1), self.r0)
        downwind = d @ self.wind
        # k0e(z) = exp(z) K0(z): exp(a x') K0(a r) = exp(a (x' - r)) k0e(a r), never overflows
        c = np.exp(self.a * (downwind - r)) * k0e(self.a * r)
        return self.scale * (c * self.strengths).sum(axis=1)

    @classmethod
    def sample(cls, rng: np.random.Generator, grid: np.ndarray, spec: Plume) -> PlumeField:
        k = int(rng.integers(spec.sources[0], spec.sources[1] + 1))
        sources = rng.uniform(0.1, 0.9, size=(k, 2))
        strengths = rng.uniform(0.5, 1.0, size=k)
        heading = rng.uniform(0.0, 2.0 * np.pi)
        lo, hi = np.log(spec.advection[0]), np.log(spec.advection[1])
        a = float(np.exp(rng.uniform(lo, hi)))
        raw = cls(sources, strengths, np.array([np.cos(heading), np.sin(heading)]), a)
        return cls(raw.sources, raw.strengths, raw.wind, a, 1.0 / float(raw(grid).max()))
