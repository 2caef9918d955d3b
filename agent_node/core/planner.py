"""The planner interface shared by the in-process engine and the agent processes.

Every planner has a name, says whether it needs the roadmap, has a version (what it plans
with), resets per episode, plans, and may pay its one-off costs in warm_up. A learned
planner adds a checkpoint it can swap during a run (`learned` is True, `swap` takes a
validated policy). Built-in planners inherit the defaults from BasePlanner.

One attribute is optional (read with a default): `exact_belief`, True for a planner whose
waypoints move with the last bits of the belief (a network's continuous outputs, not a
choice among discrete candidates). An agent process fuses such a planner's peers'
batches one by one, as the engine does, so that a large team stays the engine's episode
to the last bit (agent_node/core/fusion.py); otherwise in blocks, which costs less."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from agent_node.core.intent import Intent
from belief_service.core.field import Roadmap
from belief_service.core.gp import GP
from belief_service.core.scenario import Scenario


@dataclass
class Observation:
    """What an agent knows when it plans. The belief is read-only for planners."""

    position: np.ndarray  # (2,)
    remaining: float  # budget left
    distance: float  # travelled so far
    residual: float  # path length since the last measurement (spacing carry-over)
    belief: GP
    roadmap: Roadmap | None
    peers: dict[int, Intent] = field(default_factory=dict)


@dataclass
class Plan:
    """A planned absolute path (excluding the current position) and how much to execute."""

    path: np.ndarray  # (P, 2)
    execute: float  # path length to execute now
    intent: Intent
    info: dict[str, Any] = field(default_factory=dict)
    chosen: int = 0  # which of the sampled candidate paths `path` is (learned planners)


class Planner(Protocol):
    """What every planner has; the engine and the agent node use nothing else."""

    name: str
    needs_roadmap: bool  # Observation.roadmap is filled only for a planner that needs it
    learned: bool  # True: a LearnedPlanner

    @property
    def version(self) -> str: ...  # the built-in's name, or the checkpoint's version

    def reset(self, scenario: Scenario, seed: int, agent_id: int) -> None: ...

    def plan(self, obs: Observation) -> Plan: ...

    def warm_up(self) -> None: ...  # one-off costs, paid before an episode


class LearnedPlanner(Planner, Protocol):
    """A planner with a checkpoint, which `aid swap` replaces during a run."""

    # policy: a validated agent_node.policy.checkpoint.LoadedPolicy (typed Any: the core
    # names nothing of the policy layer above it)
    def swap(self, policy: Any) -> None: ...


class BasePlanner:
    """The defaults of a built-in planner: no roadmap, no checkpoint, nothing to warm."""

    name: str
    needs_roadmap = False
    learned = False
    exact_belief = False  # agents fuse peers' batches in blocks (module docstring)

    @property
    def version(self) -> str:
        return self.name

    def warm_up(self) -> None:
        pass


def measurement_points(start: np.ndarray, path: np.ndarray, residual: float,
                       spacing: float, limit: float = np.inf) -> np.ndarray:
    """Where measurements fall along start->path, every `spacing`, with the carry-over.

    residual is the length already travelled since the last measurement; limit caps the
    path length walked. A tiny tolerance keeps 0.1-steps from missing their endpoint.
    """
    pts = np.vstack([np.asarray(start, float)[None], np.asarray(path, float).reshape(-1, 2)])
    seg = np.diff(pts, axis=0)
    seglen = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seglen)])
    total = min(cum[-1], limit)
    first = spacing - residual
    if total + 1e-9 < first:
        return np.zeros((0, 2))
    at = np.arange(first, total + 1e-9, spacing)
    at = np.minimum(at, total)
    return points_at(pts, cum, at)


def points_at(pts: np.ndarray, cum: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Points at arc lengths `at` along the polyline pts with cumulative lengths cum."""
    i = np.clip(np.searchsorted(cum, at, side="right") - 1, 0, len(cum) - 2)
    seglen = cum[i + 1] - cum[i]
    frac = np.where(seglen > 0, (at - cum[i]) / np.where(seglen > 0, seglen, 1.0), 0.0)
    return pts[i] + frac[:, None] * (pts[i + 1] - pts[i])


def peer_virtual_points(peers: dict[int, Intent]) -> np.ndarray:
    """The not-yet-executed planned waypoints of every peer, stacked."""
    parts = [it.waypoints for it in peers.values() if len(it.waypoints)]
    return np.vstack(parts) if parts else np.zeros((0, 2))


def cut_to_budget(start: np.ndarray, way: np.ndarray, budget: float) -> np.ndarray:
    """(C, T, 2) waypoints -> bool mask of those reachable within the remaining budget."""
    pts = np.concatenate([np.broadcast_to(start, (len(way), 1, 2)), way], axis=1)
    cum = np.cumsum(np.linalg.norm(np.diff(pts, axis=1), axis=-1), axis=1)
    mask = cum <= budget + 1e-9
    mask[:, 0] = True  # the first waypoint is always walked towards (the walk is cut)
    return mask


BEYOND_BUDGET = ("kept", "cut")  # a planner's beyond_budget option: what within_budget is for


def within_budget(start: np.ndarray, path: np.ndarray, budget: float) -> np.ndarray:
    """The waypoints of path (P, 2) reachable within budget from start, a prefix (the first
    always: the walk is cut on the way to it). Peers count on a plan's unwalked waypoints as
    measurements to come; those past the budget never come."""
    return path[cut_to_budget(start, path[None], budget)[0]]


def handed_back(start: np.ndarray, path: np.ndarray, budget: float,
                beyond_budget: str) -> np.ndarray:
    """The plan a planner hands back for its chosen path: all of it ("kept"), or only
    within_budget's prefix ("cut")."""
    return path if beyond_budget == "kept" else within_budget(start, path, budget)
