"""The one Scenario model shared by every command, and the seed grammar.

Every record and run directory stores the scenario it was made with, so a number can
always be traced back to the setting that produced it.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_serializer

from belief_service.core.sources import FieldSpec

# Seed ranges (docs/DESIGN.md): report on test, select on validation, never touch reserved.
TEST_SEEDS = range(0, 100)
VALIDATION_SEEDS = range(100, 200)
BC_SEEDS = range(1000, 5000)
DPPO_SEEDS = range(5000, 10000)
RESERVED_FROM = 10000
# Distance tolerance of the motion rules: a budget within EPS is spent, a move shorter
# than EPS did not happen.
EPS = 1e-9


def is_done(budget: float, distance: float, walked: float) -> bool:
    """An agent is finished when its budget is spent or its last move had zero length (a
    planner that cannot move would loop forever): the engine's rule, and every bus
    process's reading of a peer's batches."""
    return budget - distance <= EPS or walked <= EPS


class Scenario(BaseModel):
    """The MAIPP setting of the paper (docs/DESIGN.md), overridable field by field."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    agents: int = Field(3, ge=1, le=64, description="team size")
    budget: float = Field(3.0, gt=0, le=100, description="path length per agent")
    mu_th: float = Field(0.4, description="high-interest threshold on mu + beta*sigma")
    beta: float = Field(1.0, ge=0, description="confidence multiplier of the interest test")
    spacing: float = Field(0.1, gt=0, le=1, description="measurement spacing along the path")
    grid: int = Field(30, ge=2, le=200, description="evaluation grid points per axis")
    length_scale: float = Field(0.25, gt=0, description="Matern 3/2 length scale")
    noise_var: float = Field(1e-6, gt=0, description="GP measurement noise variance")
    roadmap_nodes: int = Field(200, ge=2, description="PRM nodes (plus the start point)")
    roadmap_k: int = Field(20, ge=1, description="PRM neighbours per node")
    # The world beyond the paper's: a field source (None: the synthetic bumps) and the map's
    # units. The core plans on the unit square; `extent` is its side in `units`, and the
    # budget, spacing and length scale above are already divided by it (a scenario file
    # converts them once, belief_service/core/scenario_file.py). Records and plots multiply back.
    field: FieldSpec | None = Field(None, description="ground-truth source")
    extent: float = Field(1.0, gt=0, description="side of the square in --units")
    units: str = Field("", max_length=16, description="map units, e.g. m (empty: the unit "
                       "square)")

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # A setting at its default is left out, so the paper's scenario dumps as it did
        # before these existed: old records still resume, and their digests stay.
        data = handler(self)
        for key, default in (("field", None), ("extent", 1.0), ("units", "")):
            if data.get(key, default) == default:
                data.pop(key, None)
        return data

    @field_validator("roadmap_k")
    @classmethod
    def _k_below_nodes(cls, k: int, info):
        nodes = info.data.get("roadmap_nodes", 200)
        if k > nodes:
            raise ValueError(f"roadmap_k ({k}) must not exceed roadmap_nodes ({nodes})")
        return k


def parse_seeds(text: str) -> list[int]:
    """Parse the seed grammar: inclusive ranges and lists, e.g. '0-99' or '0-9,42'.

    Raises ValueError with a message that says what is wrong.
    """
    if not isinstance(text, str) or not text.strip():
        raise ValueError("empty seed list")
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            raise ValueError(f"empty item in seed list {text!r}")
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise ValueError(f"bad seed item {part!r} (use N, A-B or lists like 0-9,42)") from None
        if a < 0 or b < a:
            raise ValueError(f"bad seed range {part!r} (need 0 <= A <= B)")
        seeds.extend(range(a, b + 1))
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seed list {text!r} repeats a seed")
    return seeds
