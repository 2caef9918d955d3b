"""Scenario families and validation suites.

A family is a distribution over the settings a user changes (budget, the GP's length
scale, the number and width of the synthetic peaks, the interest threshold, team size, the
field source); a seed draws one scenario from it, from its own stream, so the same seed is
always the same scenario and its field, start and roadmap are that seed's as ever. A suite
is a few named members, each the default scenario with one setting changed (or a family's
corners, one setting at an end of its range at a time), run on the validation seeds
100-199: what a planner is selected on.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from belief_service.core.scenario import VALIDATION_SEEDS, Scenario

FAMILY_STREAM = 4  # default_rng([seed, FAMILY_STREAM]) draws the seed's scenario
EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
BUMP_V = (5e-5, 2e-4)  # the paper's range of v (a bump's variance is sqrt(v))
SOURCE_CHOICES = ("bumps", "terrain", "plume", "scenario")  # scenario: keep the base's field


@dataclass(frozen=True)
class Family:
    """Ranges drawn uniformly (length scale and peak width log-uniformly) per seed."""

    name: str
    budget: tuple[float, float] = (1.5, 6.0)
    length_scale: tuple[float, float] = (0.1, 0.5)
    peaks: tuple[int, int] = (3, 16)  # bumps of a bumps field, inclusive
    width: tuple[float, float] = (0.5, 2.0)  # a bump's standard deviation, times the paper's
    mu_th: tuple[float, float] = (0.3, 0.5)
    agents: tuple[int, int] = (2, 20)
    sources: tuple[str, ...] = ("bumps", "terrain", "plume")
    weights: tuple[float, ...] = (0.5, 0.25, 0.25)

    @classmethod
    def from_file(cls, path: str | Path, extent: float = 1.0) -> Family:
        """A family of your own: a TOML file of ranges (the table above's keys, each
        [low, high]; budget and length_scale in the scenario's units, divided by its
        extent here), `sources` among bumps, terrain, plume and `scenario` (keep the
        scenario's own field, e.g. your raster) with their `weights`."""
        import tomllib

        path = Path(path)
        try:
            raw = tomllib.loads(path.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise ValueError(f"{path}: cannot read it as a family ({e})") from None
        ranges = ("budget", "length_scale", "peaks", "width", "mu_th", "agents")
        kw: dict = {"name": str(raw.pop("name", path.stem))}
        for key, value in raw.items():
            if key in ranges:
                if not (isinstance(value, list) and len(value) == 2 and all(
                        isinstance(v, (int, float)) for v in value) and value[0] <= value[1]):
                    raise ValueError(f"{path}: {key} must be [low, high], got {value!r}")
                scale = extent if key in ("budget", "length_scale") else 1.0
                kw[key] = tuple(v / scale for v in value)
            elif key in ("sources", "weights"):
                kw[key] = tuple(value)
            else:
                raise ValueError(f"{path}: unknown key {key!r} (known: name, "
                                 f"{', '.join(ranges)}, sources, weights)")
        fam = cls(**kw)
        bad = [x for x in fam.sources if x not in SOURCE_CHOICES]
        if bad or len(fam.weights) != len(fam.sources) or min(fam.weights) < 0:
            raise ValueError(f"{path}: sources must be among {', '.join(SOURCE_CHOICES)}, "
                             "with one weight >= 0 each")
        total = float(sum(fam.weights))
        if total <= 0:
            raise ValueError(f"{path}: the weights sum to 0")
        for key in ("agents", "peaks"):
            if getattr(fam, key)[0] < 1:
                raise ValueError(f"{path}: {key} must be at least 1")
        return cls(**{**kw, "weights": tuple(w / total for w in fam.weights)})

    def draw(self, seed: int) -> dict:
        """The seed's settings (Scenario keyword arguments). Every value is drawn on every
        seed, in a fixed order, so no setting's draw shifts another's."""
        rng = np.random.default_rng([seed, FAMILY_STREAM])
        budget = rng.uniform(*self.budget)
        length_scale = np.exp(rng.uniform(*np.log(self.length_scale)))
        mu_th = rng.uniform(*self.mu_th)
        agents = int(rng.integers(self.agents[0], self.agents[1] + 1))
        source = self.sources[int(rng.choice(len(self.sources), p=self.weights))]
        peaks = int(rng.integers(self.peaks[0], self.peaks[1] + 1))
        sd = np.exp(rng.uniform(*np.log(self.width)))  # v scales as sd^4
        beta = rng.uniform(2.5, 3.5)
        fields = {"bumps": {"source": "bumps", "peaks": [peaks, peaks],
                            "width": [float(f"{v * sd ** 4:.4g}") for v in BUMP_V]},
                  "terrain": {"source": "terrain", "beta": round(float(beta), 2)},
                  "plume": {"source": "plume"}}
        drawn = {"budget": round(float(budget), 3), "length_scale": round(float(length_scale), 4),
                 "mu_th": round(float(mu_th), 3), "agents": agents}
        return drawn if source == "scenario" else {**drawn, "field": fields[source]}

    def corners(self) -> dict[str, dict]:
        """One member a setting at each end of its range, the rest at the default."""
        out = {"base": {}}
        for key in ("budget", "length_scale", "mu_th", "agents"):
            for end in getattr(self, key):
                out[f"{key}={end:g}"] = {key: end}
        for end in self.peaks:
            out[f"peaks={end}"] = {"field": {"source": "bumps", "peaks": [end, end]}}
        for end in self.width:
            out[f"width={end:g}"] = {"field": {"source": "bumps", "width": [
                float(f"{v * end ** 4:.4g}") for v in BUMP_V]}}
        for source in self.sources:
            if source != "bumps":
                out[source] = {"field": {"source": source}}
        return out


@dataclass(frozen=True)
class Member:
    """One group of a bench: a name, the settings it changes, and optionally a family
    whose draw of each seed comes on top (the team size too, unless the bench fixes it)."""

    name: str
    overrides: dict = field(default_factory=dict)
    family: Family | None = None

    def scenario(self, base: dict, seed: int, agents: int | None) -> dict:
        """The episode's scenario (a dump, team size included); `agents` is the bench's
        team size, None to take the family's draw (or the member's own)."""
        sc = {**base, **self.overrides}
        if self.family is not None:
            sc.update(self.family.draw(seed))
        if agents is not None and "agents" not in self.overrides:
            sc["agents"] = agents
        sc.setdefault("agents", 3)
        return Scenario(**sc).model_dump()


def hills_member() -> dict:
    """The bundled raster, as examples/hills.toml has it (2 km windows of it)."""
    from belief_service.core.scenario_file import load

    kw, _ = load(EXAMPLES / "hills.toml")
    return {k: kw[k] for k in ("field", "extent", "units")}


FAMILIES = {
    "wide": Family("wide"),  # everything a user changes, three sources
    "bumps": Family("bumps", sources=("bumps",), weights=(1.0,)),  # the paper's field only
}

SHIFT = {  # the default scenario with one setting changed, where planners were seen to rank
    "base": {},  # differently than at the default
    "budget=2": {"budget": 2.0},
    "budget=5": {"budget": 5.0},
    "length_scale=0.15": {"length_scale": 0.15},
    "length_scale=0.4": {"length_scale": 0.4},
    "agents=20": {"agents": 20},
    "terrain": {"field": {"source": "terrain"}},
    "hills": hills_member,  # read when the suite is used: a file
}
SUITES = {"shift": SHIFT, "wide-corners": None, "bumps-corners": None}
SUITE_SEEDS = VALIDATION_SEEDS


def family(name: str, extent: float = 1.0) -> Family:
    """A named family, or one of your own from a .toml file (Family.from_file)."""
    if name.endswith(".toml"):
        return Family.from_file(name, extent)
    if name not in FAMILIES:
        raise ValueError(f"unknown family {name!r} (known: {', '.join(FAMILIES)}, or a "
                         ".toml file of ranges)")
    return FAMILIES[name]


def suite(name: str) -> list[Member]:
    """A suite's members, in order; a family's corners are `<family>-corners`. `NAME:A,B`
    keeps members A and B only (a slow planner run on the members that matter)."""
    name, _, only = name.partition(":")
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r} (known: {', '.join(SUITES)})")
    members = SUITES[name] or family(name.removesuffix("-corners")).corners()
    keep = [m.strip() for m in only.split(",") if m.strip()] or list(members)
    unknown = [m for m in keep if m not in members]
    if unknown:
        raise ValueError(f"suite {name!r} has no member {unknown[0]!r} (its members: "
                         f"{', '.join(members)})")
    return [Member(k, v() if callable(v) else v) for k, v in members.items() if k in keep]
