"""One-step greedy: the best of 16 directions for a 0.2 step, by predicted trace.

Virtual values are the posterior mean, conditioned on the peers' plans. Not in the
paper; the prototype of docs/DESIGN.md found it beats every row of Table 1, so every learned
planner is set beside it.
"""

from __future__ import annotations

import time

import numpy as np

from agent_node.core.intent import fit_intent
from agent_node.core.planner import (
    BasePlanner,
    Observation,
    Plan,
    measurement_points,
    peer_virtual_points,
)
from belief_service.core.metric import predicted_traces, with_virtual
from belief_service.core.scenario import Scenario


def directions(n: int) -> np.ndarray:
    angles = 2.0 * np.pi * np.arange(n) / n
    return np.column_stack([np.cos(angles), np.sin(angles)])


def inside(points: np.ndarray) -> np.ndarray:
    return ((points >= 0.0) & (points <= 1.0)).all(axis=-1)


class GreedyPlanner(BasePlanner):
    def __init__(self, name: str = "greedy", n_directions: int = 16, step: float = 0.2):
        self.name, self.n_directions, self.step = name, n_directions, step
        self.scenario = Scenario()  # the episode's, from reset

    def reset(self, scenario: Scenario, seed: int, agent_id: int) -> None:
        self.scenario = scenario

    def plan(self, obs: Observation) -> Plan:
        sc = self.scenario
        t0 = time.perf_counter()
        step = min(self.step, obs.remaining)
        ends = obs.position + step * directions(self.n_directions)
        ends = ends[inside(ends)]
        # Waypoints every spacing along the step, so the path carries the measurements.
        paths = [measurement_points(obs.position, e[None], obs.residual, sc.spacing) for e in ends]
        counts = {len(p) for p in paths}
        best = 0
        if len(counts) == 1 and counts.pop() > 0:
            base = with_virtual(obs.belief, peer_virtual_points(obs.peers), "mean")
            traces = predicted_traces(base, np.stack(paths), sc.mu_th, sc.beta, "mean")
            best = int(np.argmin(traces))
        end = ends[best]
        return Plan(path=end[None, :], execute=step, intent=fit_intent(end[None, :],
                    distance=obs.distance),
                    info={"candidates": len(ends),
                          "timings": {"score": time.perf_counter() - t0}})
