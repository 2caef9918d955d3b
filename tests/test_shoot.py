"""`shoot`, the learning-free sample-and-score planner: in the map, in the budget, one
trace per seed, its options checked, its warm start and cem doing what they say."""

from __future__ import annotations

import numpy as np
import pytest

from agent_node.core.episode import run_episode
from agent_node.core.planner import Observation
from agent_node.planners import make_planner, parse_spec
from agent_node.planners.shoot import ShootConfig, ShootPlanner, heading_walk, warm_walks
from belief_service.core.field import new_belief
from belief_service.core.scenario import Scenario

SC = Scenario(agents=2, budget=1.0)


def episode(spec: str, seed: int = 3, sc: Scenario = SC) -> dict:
    return run_episode(sc, seed, [make_planner(spec) for _ in range(sc.agents)], spec).record


@pytest.mark.parametrize("spec", ["shoot", "shoot@candidates=16,method=cem,iterations=2,elite=4",
                                  "shoot@candidates=8,warm_candidates=0,turn=2.0"])
def test_shoot_stays_in_the_map_and_the_budget(spec):
    rec = episode(spec)
    for path in rec["paths"]:
        pts = np.asarray(path)
        assert ((pts >= 0.0) & (pts <= 1.0)).all()
        walked = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
        assert walked == pytest.approx(SC.budget, abs=1e-9)
    assert rec["stuck_agents"] == []


def test_shoot_is_reproducible_per_seed_and_differs_across_seeds():
    a, b, c = episode("shoot@candidates=16"), episode("shoot@candidates=16"), episode(
        "shoot@candidates=16", seed=4)
    assert a["paths"] == b["paths"] and a["final_trace"] == b["final_trace"]
    assert a["paths"] != c["paths"]


def test_heading_walk_keeps_every_step_length_and_reflects_at_the_edges():
    start = np.array([0.02, 0.98])
    headings = np.tile(np.array([[np.pi * 0.75]]), (1, 8))  # up and left: out of the corner
    way = heading_walk(start, headings, 0.1)[0]
    steps = np.linalg.norm(np.diff(np.vstack([start, way]), axis=0), axis=1)
    assert ((way >= 0) & (way <= 1)).all()
    # A mirrored step is shorter only by the reflection fold; after it, full steps again.
    assert np.allclose(steps[1:], 0.1)
    assert way[-1, 0] > start[0] and way[-1, 1] < start[1]  # mirrored back into the map


def test_warm_candidates_start_from_the_previous_plans_rest():
    p = ShootPlanner(config=ShootConfig(candidates=8, warm_candidates=4))
    p.reset(SC, seed=0, agent_id=0)
    belief = new_belief(SC)
    obs = Observation(position=np.array([0.5, 0.5]), remaining=1.0, distance=0.0,
                      residual=0.0, belief=belief, roadmap=None)
    plan = p.plan(obs)
    where, rest = p.carry
    assert np.allclose(where, plan.path[1]) and np.allclose(rest, plan.path[2:])
    warm = p._warm_paths(where, 4)
    assert warm.shape == (4, 8, 2)
    assert np.allclose(warm[0, :6], rest)  # the first keeps all of the rest
    for w in warm:  # every one keeps a prefix of it
        assert np.allclose(w[0], rest[0])
    assert p._warm_paths(where + 0.01, 4) is None  # not where the plan left the agent


def walked_alone(rng, position, rest, n, horizon, step, turn):
    """warm_walks as it was written first: each path walked on by itself."""
    keep = rng.integers(1, len(rest) + 1, size=n)
    keep[0] = len(rest)
    seg = np.diff(np.vstack([position[None], rest]), axis=0)
    heading0 = np.arctan2(seg[:, 1], seg[:, 0])
    turns = rng.normal(0.0, turn, size=(n, horizon))
    way = np.empty((n, horizon, 2))
    for j, k in enumerate(keep):
        way[j, :k] = rest[:k]
        if k < horizon:
            h = heading0[k - 1] + np.cumsum(turns[j, : horizon - k])
            way[j, k:] = heading_walk(rest[k - 1], h[None], step)[0]
    return way


def test_warm_walks_in_one_batch_equal_each_path_walked_alone():
    for trial in range(300):
        r = np.random.default_rng(trial)
        length = int(r.integers(1, 9))
        horizon = int(r.integers(max(length, 2), 12))
        position = r.uniform(0, 1, 2)  # rests that leave the map now and then
        rest = np.clip(position + np.cumsum(r.normal(0, 0.3, (length, 2)), axis=0), 0, 1)
        n = int(r.integers(1, 40))
        args = (position, rest, n, horizon, 0.1, ShootConfig.turn)
        got = warm_walks(np.random.default_rng(trial), *args)
        assert np.array_equal(got, walked_alone(np.random.default_rng(trial), *args))


def test_cem_scores_more_paths_and_does_not_do_worse_on_its_own_score():
    sc = Scenario(agents=1)
    belief = new_belief(sc)
    obs = Observation(position=np.array([0.3, 0.3]), remaining=3.0, distance=0.0,
                      residual=0.0, belief=belief, roadmap=None)
    plans = {}
    for method in ("random", "cem"):
        p = ShootPlanner(config=ShootConfig(candidates=32, method=method, iterations=3))
        p.reset(sc, seed=5, agent_id=0)
        plans[method] = p.plan(obs)
    assert plans["random"].info["candidates"] == 32 and plans["cem"].info["candidates"] == 96
    # cem's first draw is the random one (same stream), so its best is at least as good.
    assert plans["cem"].info["best_trace"] <= plans["random"].info["best_trace"]


@pytest.mark.parametrize(("spec", "reason"), [
    ("shoot@candidates=0", "candidates must be an integer >= 1"),
    ("shoot@candidates=x", "candidates='x' is not an integer"),
    ("shoot@warm_candidates=99", "warm_candidates must be in 0-64"),
    ("shoot@method=mppi", "method must be one of random, cem"),
    ("shoot@execute_waypoints=9", "exceeds horizon=8"),
    ("shoot@colour=red", "unknown shoot option 'colour'"),
    ("shoot@intent=none", "intent must be one of samples, path"),
])
def test_bad_shoot_options_name_the_option(spec, reason):
    with pytest.raises(ValueError, match=reason):
        parse_spec(spec)


def test_intent_path_publishes_the_chosen_paths_gaussian():
    sc = Scenario(agents=1)
    obs = Observation(position=np.array([0.5, 0.5]), remaining=3.0, distance=0.0,
                      residual=0.0, belief=new_belief(sc), roadmap=None)
    p = make_planner("shoot@candidates=16,intent=path")
    p.reset(sc, seed=1, agent_id=0)
    plan = p.plan(obs)
    assert np.allclose(plan.intent.mean, plan.path.mean(axis=0))


@pytest.mark.parametrize("remaining, kept", [(1.0, 8), (0.35, 3), (0.05, 1)])
def test_beyond_budget_cut_hands_back_only_the_reachable_waypoints(remaining, kept):
    """The same draw and choice either way (the carry is the whole path); "cut" hands back
    the prefix the remaining budget reaches, the first waypoint always."""
    obs = Observation(position=np.array([0.5, 0.5]), remaining=remaining, distance=1.0 - remaining,
                      residual=0.0, belief=new_belief(SC), roadmap=None)
    plans = {}
    for mode in ("kept", "cut"):
        p = ShootPlanner(config=ShootConfig(candidates=8, beyond_budget=mode))
        p.reset(SC, seed=0, agent_id=0)
        plans[mode] = p.plan(obs)
    whole, cut = plans["kept"].path, plans["cut"].path
    assert len(whole) == 8 and len(cut) == kept  # steps of the spacing, 0.1
    assert np.array_equal(cut, whole[:kept]) and plans["cut"].execute == plans["kept"].execute


def test_cem_is_shoot_with_the_cross_entropy_settings_and_takes_options():
    from agent_node.planners.shoot import CEM

    assert make_planner("cem").config == CEM
    assert (CEM.method, CEM.candidates, CEM.execute_waypoints, CEM.beyond_budget) == (
        "cem", 32, 1, "cut")
    wider = make_planner("cem@candidates=64,iterations=2").config
    assert (wider.candidates, wider.iterations, wider.method, wider.precision) == (
        64, 2, "cem", "single")
    long = ("shoot@candidates=32,method=cem,iterations=3,precision=single,"
            "execute_waypoints=1,beyond_budget=cut")
    a, b = episode("cem"), episode(long)
    assert a["paths"] == b["paths"] and a["final_trace"] == b["final_trace"]
    with pytest.raises(ValueError, match="unknown shoot option 'bogus'"):
        parse_spec("cem@bogus=1")
    with pytest.raises(ValueError, match="takes no checkpoint"):
        parse_spec("cem:checkpoints/aid")
