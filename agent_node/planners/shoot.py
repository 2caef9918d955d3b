"""`shoot`: sample-and-score model predictive control with no network at all.

The learning-free twin of `aid`: each decision draws `candidates` paths of `horizon`
waypoints from a simple random generator instead of the diffusion policy, scores them exactly
as `aid` does (the predicted covariance trace after posterior-mean virtual measurements at
the waypoints, on top of the peers' unwalked plans, waypoints beyond the remaining budget
left out), walks the best one's first `execute_waypoints` waypoints and publishes the
Gaussian of all sampled waypoints as its intent. A learned planner is worth its network only
where it beats this one at equal candidates and at equal time.

The generator is a heading random walk: one step of `step` (the measurement spacing unless
set) a waypoint, the heading turned by N(0, turn^2) each step, reflected at the map's edges
so that every step keeps its length. `warm_candidates` of them start from the previous
decision's chosen path: its unwalked rest, of which a random prefix is kept and the walk
continues from there, so a good plan is refined rather than found again (at an episode's
first decision, or when the agent is not where that plan left it, all start cold).
With method "cem" the draw is repeated `iterations` times, each time around the best
`elite` paths so far (the cross-entropy method over the per-step headings).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from agent_node.core.intent import fit_intent
from agent_node.core.planner import (
    BEYOND_BUDGET,
    BasePlanner,
    Observation,
    Plan,
    cut_to_budget,
    handed_back,
    peer_virtual_points,
)
from belief_service.core.field import planner_rng
from belief_service.core.metric import PRECISIONS, predicted_traces, with_virtual
from belief_service.core.scenario import Scenario

METHODS = ("random", "cem")
INTENTS = ("samples", "path")
MIN_SPREAD = 0.05  # cem: the headings never collapse to one path


class ShootError(ValueError):
    """Invalid shoot settings; str(error) names the option and why."""


@dataclass(frozen=True)
class ShootConfig:
    candidates: int = 64  # paths scored a decision (a draw, for cem)
    warm_candidates: int = -1  # started from the previous plan; -1: half the candidates
    horizon: int = 8  # waypoints a path
    execute_waypoints: int = 2  # walked before the next decision
    step: float = 0.0  # waypoint spacing; 0: the scenario's measurement spacing
    turn: float = 0.6  # standard deviation of the heading change a step (radians)
    method: str = "random"  # "random": one draw; "cem": `iterations` draws around the elite
    iterations: int = 3  # cem draws a decision
    elite: int = 8  # cem: paths the next draw is centred on
    intent: str = "samples"  # the Gaussian published: of every sampled waypoint, or the path's
    precision: str = "double"  # scoring's cross-covariances in float64, or "single" (float32)
    beyond_budget: str = "kept"  # the plan's waypoints past the budget kept, or "cut" from the
    # plan handed back (peers score on none an agent cannot reach; docs/PLANNERS.md)

    def __post_init__(self) -> None:
        for name in ("candidates", "horizon", "execute_waypoints", "iterations", "elite"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ShootError(f"shoot {name} must be an integer >= 1, got {v!r}")
        if self.warm_candidates != -1 and not 0 <= self.warm_candidates <= self.candidates:
            raise ShootError(f"shoot warm_candidates must be in 0-{self.candidates} (or -1 for "
                             f"half), got {self.warm_candidates!r}")
        if self.execute_waypoints > self.horizon:
            raise ShootError(f"shoot execute_waypoints={self.execute_waypoints} exceeds "
                             f"horizon={self.horizon}")
        if self.elite > self.candidates:
            raise ShootError(f"shoot elite={self.elite} exceeds candidates={self.candidates}")
        if not self.step >= 0 or not self.turn >= 0:
            raise ShootError("shoot step and turn must be numbers >= 0")
        for name, allowed in (("method", METHODS), ("intent", INTENTS),
                              ("precision", PRECISIONS), ("beyond_budget", BEYOND_BUDGET)):
            if getattr(self, name) not in allowed:
                raise ShootError(f"shoot {name} must be one of {', '.join(allowed)}, "
                                 f"got {getattr(self, name)!r}")

    @property
    def warm(self) -> int:
        return self.candidates // 2 if self.warm_candidates == -1 else self.warm_candidates

    @classmethod
    def from_options(cls, options: dict[str, str], base: ShootConfig | None = None
                     ) -> ShootConfig:
        """The settings (`base`'s, or the defaults) with a spec's options (strings, as
        typed) applied."""
        kinds = {f.name: type(f.default) for f in fields(cls)}
        changes: dict[str, Any] = {}
        for key, text in options.items():
            if key not in kinds:
                raise ShootError(f"unknown shoot option {key!r} (choose from "
                                 f"{', '.join(kinds)})")
            try:
                changes[key] = kinds[key](text)
            except ValueError:
                raise ShootError(f"shoot option {key}={text!r} is not "
                                 f"{'an integer' if kinds[key] is int else 'a number'}") from None
        return replace(base or cls(), **changes)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# `cem`: the strongest search without a network measured beside `aid` (docs/BENCHMARKS.md
# section 5): three cross-entropy draws of 32 walks, planning as often as `aid` (one
# waypoint a decision) and handing back what its budget reaches, as `aid` does.
CEM = ShootConfig(candidates=32, method="cem", iterations=3, precision="single",
                  execute_waypoints=1, beyond_budget="cut")


def reflect(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points beyond the unit square mirrored back in, and which coordinates were."""
    low, high = points < 0.0, points > 1.0
    points = np.where(low, -points, np.where(high, 2.0 - points, points))
    return np.clip(points, 0.0, 1.0), low | high


def heading_walk(start: np.ndarray, headings: np.ndarray, step: float) -> np.ndarray:
    """(C, T) absolute headings -> (C, T, 2) waypoints, one `step` each, from `start` (2,)
    or one start a path (C, 2), reflected at the edges; a mirrored step mirrors the rest of
    its path with it."""
    C, T = headings.shape
    way = np.empty((C, T, 2))
    pos = np.broadcast_to(np.asarray(start, float), (C, 2)).copy()
    flip = np.ones((C, 2))  # the mirrorings so far, applied to every later step
    for t in range(T):
        d = flip * np.column_stack([np.cos(headings[:, t]), np.sin(headings[:, t])])
        pos, mirrored = reflect(pos + step * d)
        flip = np.where(mirrored, -flip, flip)
        way[:, t] = pos
    return way


def cold_walks(rng: np.random.Generator, start: np.ndarray, n: int, horizon: int,
               step: float, turn: float = ShootConfig.turn) -> np.ndarray:
    """n heading random walks of `horizon` waypoints from start: a uniform first heading,
    turned by N(0, turn^2) each step."""
    first = rng.uniform(0.0, 2.0 * np.pi, size=(n, 1))
    turns = np.concatenate([np.zeros((n, 1)), rng.normal(0.0, turn, size=(n, horizon - 1))],
                           axis=1)
    return heading_walk(start, first + np.cumsum(turns, axis=1), step)


def warm_walks(rng: np.random.Generator, position: np.ndarray, rest: np.ndarray, n: int,
               horizon: int, step: float, turn: float = ShootConfig.turn) -> np.ndarray:
    """n paths of `horizon` waypoints from position that keep a random prefix of `rest`
    (the previous plan's unwalked waypoints; the first path keeps all of it) and walk on
    from its end, heading on from its last step."""
    keep = rng.integers(1, len(rest) + 1, size=n)
    keep[0] = len(rest)  # one keeps all of it
    pts = np.vstack([position[None], rest])
    seg = np.diff(pts, axis=0)
    heading0 = np.arctan2(seg[:, 1], seg[:, 0])
    turns = rng.normal(0.0, turn, size=(n, horizon))
    # Every path walks on in one batch, as far as the shortest prefix needs; a path's first
    # steps do not depend on its later ones, so each keeps the same bits as walked alone.
    walked = horizon - int(keep.min())
    t = np.arange(horizon)[None, :]
    way = np.broadcast_to(rest[np.minimum(t, len(rest) - 1)], (n, horizon, 2)).copy()
    if walked > 0:
        tail = heading_walk(rest[keep - 1],
                            heading0[keep - 1][:, None] + np.cumsum(turns[:, :walked], axis=1),
                            step)
        on = t >= keep[:, None]
        rows, cols = np.nonzero(on)
        way[rows, cols] = tail[rows, cols - keep[rows]]
    return way


def plan_rest(path: np.ndarray, executed: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(where the agent stands after `executed` waypoints of `path`, the path's rest), or
    None when nothing is left: what `walks_on` warm-starts from at the next decision."""
    if executed >= len(path):
        return None
    return path[executed - 1].copy(), path[executed:].copy()


def walks_on(rng: np.random.Generator, position: np.ndarray,
             rest: tuple[np.ndarray, np.ndarray] | None, n: int, horizon: int, step: float,
             turn: float = ShootConfig.turn) -> np.ndarray | None:
    """`warm_walks` from a `plan_rest`, or None: none asked for, no plan, or the agent is
    not where that plan left it."""
    if not n or rest is None or not np.allclose(position, rest[0], atol=1e-9):
        return None
    return warm_walks(rng, position, rest[1], n, horizon, step, turn)


def circular_mean_std(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column of angles h (n, T): the circular mean and standard deviation."""
    s, c = np.sin(h).mean(axis=0), np.cos(h).mean(axis=0)
    r = np.clip(np.hypot(s, c), 1e-12, 1.0)
    return np.arctan2(s, c), np.sqrt(-2.0 * np.log(r))


def best_by_source(sources: list[tuple[str, int]], traces: np.ndarray) -> dict[str, float]:
    """Each source's best trace: sources are (name, paths) in the order their paths were
    stacked, covering all of traces; a source of no paths is left out. Where a planner's
    chosen path came from, for `python -m launcher.benches.sources`."""
    if sum(n for _, n in sources) != len(traces):
        raise ValueError(f"sources {sources} do not cover the {len(traces)} paths scored")
    out, start = {}, 0
    for name, n in sources:
        if n:
            out[name] = float(traces[start:start + n].min())
        start += n
    return out


def refine_sources(candidates: int, rounds: int) -> list[tuple[str, int]]:
    """The sources cem_refine appends: a round of `candidates` walks each."""
    return [(f"refine {r + 1}", candidates) for r in range(rounds)]


def cem_refine(rng: np.random.Generator, start: np.ndarray, way: np.ndarray,
               traces: np.ndarray, score, candidates: int, rounds: int, elite: int,
               step: float) -> tuple[np.ndarray, np.ndarray]:
    """The cross-entropy method over per-step headings: `rounds` draws of `candidates`
    heading walks from start, each centred on the `elite` best paths so far (their circular
    mean heading a step, their spread, at least MIN_SPREAD), scored by `score` ((n, T, 2) ->
    (n,)); every path drawn is kept, so the best so far is never lost."""
    horizon = way.shape[1]
    for _ in range(rounds):
        best = way[np.argsort(traces, kind="stable")[:elite]]
        seg = np.diff(np.concatenate([np.broadcast_to(start, (len(best), 1, 2)), best], axis=1),
                      axis=1)
        mean, spread = circular_mean_std(np.arctan2(seg[..., 1], seg[..., 0]))
        spread = np.maximum(spread, MIN_SPREAD)
        heads = mean + spread * rng.normal(size=(candidates, horizon))
        new = heading_walk(start, heads, step)
        way = np.concatenate([way, new])
        traces = np.concatenate([traces, score(new)])
    return way, traces


class ShootPlanner(BasePlanner):
    def __init__(self, name: str = "shoot", config: ShootConfig | None = None):
        self.name, self.config = name, config or ShootConfig()
        self.scenario = Scenario()
        self.rng = planner_rng(0, 0)  # the episode's, from reset
        self.carry: tuple[np.ndarray, np.ndarray] | None = None  # (where, rest of the plan)

    def reset(self, scenario: Scenario, seed: int, agent_id: int) -> None:
        self.scenario = scenario
        self.rng = planner_rng(seed, agent_id)
        self.carry = None

    @property
    def step(self) -> float:
        return self.config.step or self.scenario.spacing

    def _warm_paths(self, position: np.ndarray, n: int) -> np.ndarray | None:
        """n paths that keep a random prefix of the previous plan's rest and walk on from
        its end, heading on from its last step; None if there is nothing to warm from."""
        return walks_on(self.rng, position, self.carry, n, self.config.horizon, self.step,
                        self.config.turn)

    def _draw(self, position: np.ndarray) -> tuple[np.ndarray, list[tuple[str, int]]]:
        """The first draw and its sources (warm walks first, then cold ones)."""
        cfg = self.config
        warm = self._warm_paths(position, cfg.warm)  # at most the candidates (checked)
        warm_n = 0 if warm is None else len(warm)
        cold = cold_walks(self.rng, position, cfg.candidates - warm_n, cfg.horizon, self.step,
                          cfg.turn)
        sources = [("warm walks", warm_n), ("walks", cfg.candidates - warm_n)]
        return (cold if warm is None else np.concatenate([warm, cold], axis=0)), sources

    def _score(self, obs: Observation, base, way: np.ndarray) -> np.ndarray:
        sc = self.scenario
        mask = cut_to_budget(obs.position, way, obs.remaining)
        return predicted_traces(base, way, sc.mu_th, sc.beta, "mean", mask,
                                self.config.precision)

    def _refine(self, obs: Observation, base, way: np.ndarray, traces: np.ndarray):
        cfg = self.config
        return cem_refine(self.rng, obs.position, way, traces,
                          lambda new: self._score(obs, base, new), cfg.candidates,
                          cfg.iterations - 1, cfg.elite, self.step)

    def plan(self, obs: Observation) -> Plan:
        cfg = self.config
        t0 = time.perf_counter()
        way, sources = self._draw(obs.position)
        t1 = time.perf_counter()
        base = with_virtual(obs.belief, peer_virtual_points(obs.peers), "mean")
        traces = self._score(obs, base, way)
        if cfg.method == "cem":
            way, traces = self._refine(obs, base, way, traces)
            sources += refine_sources(cfg.candidates, cfg.iterations - 1)
        best = int(np.argmin(traces))
        path = way[best]
        seg = np.linalg.norm(np.diff(np.vstack([obs.position[None], path]), axis=0), axis=1)
        execute = float(seg[: cfg.execute_waypoints].sum())
        ta = cfg.execute_waypoints
        self.carry = plan_rest(path, ta)
        sampled = way.reshape(-1, 2) if cfg.intent == "samples" else path
        t2 = time.perf_counter()
        handed = handed_back(obs.position, path, obs.remaining, cfg.beyond_budget)
        return Plan(path=handed, execute=execute, chosen=best,
                    intent=fit_intent(sampled, path, obs.distance),
                    info={"candidates": len(way), "best_trace": float(traces[best]),
                          "timings": {"sample": t1 - t0, "score": t2 - t1},
                          "sources": best_by_source(sources, traces),
                          # the best paths of the search, which expert data may clone
                          "elite": way[np.argsort(traces, kind="stable")[: cfg.elite]]})

