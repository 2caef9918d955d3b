"""Where an episode's ground truth comes from: one small spec per kind of source.

A spec is part of the Scenario (its `field`), so it travels in every record and control
message; it names the source and its settings but holds no data. `belief_service.core.field`
turns a spec and a seed into the truth. Absent (`field = None`), the truth is the paper's
synthetic bumps, exactly as before specs existed.

Every source's values are normalised on the evaluation grid, as the synthetic field is
(divided by its grid maximum): the bumps and the plume by their maximum (their floor is
about 0), a raster and the terrain by min-max to [0, 1], so the interest threshold `mu_th`
means about the same fraction of the field's range for every source.
"""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, model_validator

IntRange = Annotated[list[int], Field(min_length=2, max_length=2)]
FloatRange = Annotated[list[float], Field(min_length=2, max_length=2)]


class _Spec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    def describe(self) -> str:
        """One line for tables and plot titles."""
        return self.source

    def digest(self) -> str:
        """The source's hash for records: sha256 of its canonical JSON (a raster's spec
        holds its file's sha256, so this changes when the data does)."""
        text = json.dumps(self.model_dump(mode="json"), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _ordered(lo, hi, what: str) -> None:
    if lo > hi:
        raise ValueError(f"{what} range [{lo}, {hi}] has its low end above its high end")


class Bumps(_Spec):
    """The paper's field: n ~ U{peaks} axis-aligned Gaussian bumps, per-axis v ~ U[width]
    (the bump's variance is sqrt(v)); normalised by its grid maximum."""

    source: Literal["bumps"] = "bumps"
    peaks: IntRange = Field([8, 12], description="inclusive range of the number of bumps")
    width: FloatRange = Field([5e-5, 2e-4], description="range of each axis' v")

    @model_validator(mode="after")
    def _check(self):
        _ordered(*self.peaks, "peaks")
        _ordered(*self.width, "width")
        if self.peaks[0] < 1:
            raise ValueError("peaks: at least one bump")
        if self.width[0] <= 0:
            raise ValueError("width: v must be > 0")
        return self

    def describe(self) -> str:
        return f"bumps {self.peaks[0]}-{self.peaks[1]}"


class Raster(_Spec):
    """A 2-D array from a file (.npy, .npz, or GeoTIFF with rasterio): per seed a square
    window, rotated and mirrored at random, read by bilinear interpolation between cell
    centres and min-max normalised on the grid (belief_service/core/raster.py)."""

    source: Literal["raster"] = "raster"
    path: str = Field(min_length=1, description="the raster file (absolute once resolved)")
    sha256: str = Field("", description="the file's sha256; a file that differs is refused")
    key: str | None = Field(None, description=".npz: the array's name (needed if several)")
    band: int = Field(1, ge=1, description="GeoTIFF: the band to read")
    window: float | None = Field(None, gt=1, description="window side in cells (default: "
                                 "the largest that fits every rotation)")
    cell_size: float | None = Field(None, gt=0, description="a cell's side in the scenario's "
                                    "units; with an extent it sets the window")
    rotate: bool = Field(True, description="rotate the window by a random angle per seed")
    flip: bool = Field(True, description="mirror the window at random per seed")

    def describe(self) -> str:
        name = self.path.replace("\\", "/").rsplit("/", 1)[-1]
        return f"raster {name} ({self.sha256[:8] or 'unhashed'})"


class Terrain(_Spec):
    """Fractal terrain by spectral synthesis: white noise shaped to a power spectrum
    falling as f^-beta on a `cells` x `cells` raster, seeded (belief_service/core/procedural.py)."""

    source: Literal["terrain"] = "terrain"
    cells: int = Field(65, ge=8, le=513, description="raster side in cells")
    beta: float = Field(3.0, ge=1.0, le=5.0, description="spectral exponent: 2 rough, 4 smooth")

    def describe(self) -> str:
        return f"terrain beta={self.beta:g}"


class Plume(_Spec):
    """Steady advection-diffusion plumes of point sources in a uniform wind (the exact 2-D
    solution, exp(a x) K0(a r) with a = wind / (2 diffusivity)), seeded."""

    source: Literal["plume"] = "plume"
    sources: IntRange = Field([1, 3], description="inclusive range of the number of sources")
    advection: FloatRange = Field([4.0, 30.0], description="range of a = wind/(2 D), per "
                                  "unit length (drawn log-uniform): larger, thinner plumes")

    @model_validator(mode="after")
    def _check(self):
        _ordered(*self.sources, "sources")
        _ordered(*self.advection, "advection")
        if self.sources[0] < 1:
            raise ValueError("sources: at least one source")
        if self.advection[0] <= 0:
            raise ValueError("advection must be > 0")
        return self

    def describe(self) -> str:
        return f"plume {self.sources[0]}-{self.sources[1]} sources"


FieldSpec = Annotated[Union[Bumps, Raster, Terrain, Plume], Field(discriminator="source")]
SOURCES = {"bumps": Bumps, "raster": Raster, "terrain": Terrain, "plume": Plume}


def describe(spec: _Spec | None) -> str:
    return "bumps 8-12" if spec is None else spec.describe()
