"""A random 0.2 step inside the square: the floor every planner must clear."""

from __future__ import annotations

import numpy as np

from agent_node.core.intent import fit_intent
from agent_node.core.planner import BasePlanner, Observation, Plan
from agent_node.planners.greedy import inside
from belief_service.core.field import planner_rng
from belief_service.core.scenario import Scenario


class RandomPlanner(BasePlanner):
    def __init__(self, name: str = "random", step: float = 0.2):
        self.name, self.step = name, step
        self.rng = planner_rng(0, 0)  # the episode's, from reset

    def reset(self, scenario: Scenario, seed: int, agent_id: int) -> None:
        self.rng = planner_rng(seed, agent_id)

    def plan(self, obs: Observation) -> Plan:
        step = min(self.step, obs.remaining)
        while True:
            a = self.rng.uniform(0.0, 2.0 * np.pi)
            end = obs.position + step * np.array([np.cos(a), np.sin(a)])
            if inside(end):
                break
        return Plan(path=end[None, :], execute=step,
                    intent=fit_intent(end[None, :], distance=obs.distance))
