"""An example planner of your own: walk towards where the team knows least.

At each decision it takes the grid point of highest posterior standard deviation among those
that may still be of interest, discounted near the peers' intents (so that the team spreads
out), and walks a 0.2 step towards it. No network, no roadmap. Run it with

    aid bench --planners py:examples/planners/max_std.py:MaxStdPlanner,greedy --seeds 0-9
    aid run --agents 3 --planner py:examples/planners/max_std.py:MaxStdPlanner

(docs/PLANNERS.md explains the interface and the spec).
"""

from __future__ import annotations

import time

import numpy as np

from agent_node.core.intent import fit_intent
from agent_node.core.planner import BasePlanner, Observation, Plan
from belief_service.core.scenario import Scenario


class MaxStdPlanner(BasePlanner):
    """Towards the highest posterior std of interest, away from the peers' intents."""

    def __init__(self, step: float = 0.2, peer_radius: float = 0.15):
        self.name = "max-std"  # what `version` reports (BasePlanner: the name)
        self.step, self.peer_radius = step, peer_radius
        self.scenario = Scenario()

    def reset(self, scenario: Scenario, seed: int, agent_id: int) -> None:
        self.scenario = scenario  # nothing random here, so the seed is not needed

    def plan(self, obs: Observation) -> Plan:
        t0 = time.perf_counter()
        sc, grid, std = self.scenario, obs.belief.grid, obs.belief.grid_std()
        # Only where the field may still be of interest (mu + beta sigma >= mu_th) counts.
        score = std * (obs.belief.grid_mean + sc.beta * std >= sc.mu_th)
        for intent in obs.peers.values():  # a peer heading there already: look elsewhere
            d2 = ((grid - intent.mean) ** 2).sum(axis=1)
            score *= 1.0 - np.exp(-d2 / (2.0 * self.peer_radius**2))
        target = grid[int(np.argmax(score))]
        offset = target - obs.position
        gap = float(np.linalg.norm(offset))
        step = min(self.step, obs.remaining)
        if gap < 1e-9:  # standing on it: any direction will do, keep inside the square
            offset, gap = 0.5 - obs.position, float(np.linalg.norm(0.5 - obs.position)) or 1.0
        end = np.clip(obs.position + offset * (step / gap), 0.0, 1.0)
        walked = float(np.linalg.norm(end - obs.position))
        return Plan(path=end[None, :], execute=walked,
                    intent=fit_intent(end[None, :], distance=obs.distance),
                    info={"timings": {"score": time.perf_counter() - t0}})
