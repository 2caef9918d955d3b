"""The in-process team simulation: the engine of the bench, of the expert data collection
and of the DPPO rollouts.

Event order (docs/DESIGN.md): the unfinished agent with the least distance travelled acts next,
ties to the lower id. It plans, moves along its path up to the planned execution length
(or its remaining budget), and the measurements of that move enter the shared belief at
once. A step that would overrun the budget is cut so the agent stops exactly on it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from agent_node.core.intent import Intent
from agent_node.core.planner import Observation, Plan, Planner, measurement_points, points_at
from belief_service.core.field import Environment, new_belief
from belief_service.core.gp import GP
from belief_service.core.metric import covariance_trace
from belief_service.core.record import episode_record
from belief_service.core.scenario import EPS, Scenario
from belief_service.core.scenario import is_done as budget_done


@dataclass
class AgentState:
    position: np.ndarray
    distance: float = 0.0
    residual: float = 0.0  # path length since the last measurement
    done: bool = False
    path: list = field(default_factory=list)  # executed waypoints, start included


def walk(position: np.ndarray, path: np.ndarray, length: float):
    """Follow start->path for `length`; returns (end point, walked length, vertices)."""
    pts = np.vstack([position[None], np.asarray(path, float).reshape(-1, 2)])
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    length = float(min(length, cum[-1]))
    end = points_at(pts, cum, np.array([length]))[0]
    inner = pts[1:][cum[1:] < length - EPS]
    return end, length, np.vstack([inner, end[None]]), pts, cum


def remaining_waypoints(pts: np.ndarray, cum: np.ndarray, walked: float) -> np.ndarray:
    """Planned waypoints beyond the walked length: what peers still expect to be visited."""
    return pts[1:][cum[1:] > walked + EPS]


def execute_plan(scenario: Scenario, measure: Callable[[np.ndarray], np.ndarray],
                 state: AgentState, plan: Plan):
    """Move along the plan, measuring with `measure` (the truth in-process, the world
    queryable on the bus); returns (points, values, walked, remaining waypoints)."""
    sc = scenario
    remaining = sc.budget - state.distance
    length = min(max(plan.execute, 0.0), remaining)
    end, walked, verts, pts, cum = walk(state.position, plan.path, length)
    meas = measurement_points(state.position, plan.path, state.residual, sc.spacing, walked)
    values = measure(meas) if len(meas) else np.zeros(0)
    state.residual = (state.residual + walked) - len(meas) * sc.spacing
    state.residual = max(state.residual, 0.0)
    state.position = end
    state.distance += walked
    state.path.extend(verts.tolist())
    return meas, values, walked, remaining_waypoints(pts, cum, walked)


def is_done(scenario: Scenario, state: AgentState, walked: float) -> bool:
    """Budget spent, or a move of zero length (a stuck planner would loop forever)."""
    return budget_done(scenario.budget, state.distance, walked)


@dataclass
class EpisodeResult:
    record: dict
    belief: GP


def run_episode(scenario: Scenario, seed: int, planners: Sequence[Planner],
                planner_name: str | None = None,
                on_decision: Callable[[int, Observation, Plan], None] | None = None
                ) -> EpisodeResult:
    """One team episode. planners[i] drives agent i; returns the record of docs/DESIGN.md."""
    n = len(planners)
    if n != scenario.agents:
        raise ValueError(f"{n} planners for a scenario of {scenario.agents} agents")
    t_start = time.perf_counter()
    env = Environment.make(scenario, seed)
    belief = new_belief(scenario)
    agents = [AgentState(env.start.copy(), path=[env.start.tolist()]) for _ in range(n)]
    intents: dict[int, Intent] = {}
    for i, p in enumerate(planners):
        p.reset(scenario, seed, i)
    decisions, intent_log, measurements = [], [], []
    trace_curve = [[0.0, covariance_trace(belief, scenario.mu_th, scenario.beta)]]
    stuck = []
    while True:
        active = [i for i, a in enumerate(agents) if not a.done]
        if not active:
            break
        i = min(active, key=lambda j: (agents[j].distance, j))
        a = agents[i]
        remaining = scenario.budget - a.distance
        obs = Observation(
            position=a.position.copy(), remaining=remaining, distance=a.distance,
            residual=a.residual, belief=belief,
            roadmap=env.roadmap if planners[i].needs_roadmap else None,
            peers={j: it for j, it in intents.items() if j != i},
        )
        t0 = time.perf_counter()
        plan = planners[i].plan(obs)
        seconds = time.perf_counter() - t0
        if on_decision is not None:
            on_decision(i, obs, plan)
        meas, values, walked, rest = execute_plan(scenario, env.measure, a, plan)
        t1 = time.perf_counter()
        if len(meas):
            belief.add(meas, values)
        update = time.perf_counter() - t1
        if len(meas):
            measurements.extend([[i, float(x), float(y), float(v)]
                                 for (x, y), v in zip(meas, values, strict=True)])
        if walked <= EPS:  # a planner that cannot move would loop forever
            stuck.append(i)
        a.done = is_done(scenario, a, walked)
        it = plan.intent
        intents[i] = Intent(it.mean, it.cov, np.zeros((0, 2)) if a.done else rest, it.distance)
        decisions.append({"agent": i, "distance": obs.distance, "seconds": seconds,
                          "timings": {**plan.info.get("timings", {}), "gp_update": update},
                          "evaluations": plan.info.get("evaluations", {})})
        intent_log.append({"agent": i, "distance": obs.distance, "mean": it.mean.tolist(),
                           "cov": it.cov.tolist(), "waypoints": plan.path.tolist()})
        team = sum(ag.distance for ag in agents)
        trace_curve.append([team, covariance_trace(belief, scenario.mu_th, scenario.beta)])
    record = episode_record(
        seed=seed, planner=planner_name or planners[0].name, agents=n,
        scenario=scenario.model_dump(), trace_curve=trace_curve,
        wall_time_s=time.perf_counter() - t_start, decisions=decisions,
        paths=[a.path for a in agents], intents=intent_log, measurements=measurements,
        stuck_agents=stuck)
    return EpisodeResult(record, belief)
