"""The free-running decision order: real processes on loopback, free ports.

A free-running team must keep the engine's sequential assignment: an agent plans knowing
the intents of the peers that come before it in (distance, id) order, waiting for them
only up to a deadline. The old `async` order is kept for comparison, and must still show
the collapse it was replaced for (agents that decide at once with the same information).
"""

from __future__ import annotations

import os
import signal

import pytest

from belief_service.core.scenario import Scenario
from launcher.run import RunConfig, run

pytestmark = pytest.mark.slow


def bus_run(tmp_path, name: str, seed: int, order: str, agents: int = 3, deadline: float = 2.0,
            before_start=None) -> dict:
    import json

    cfg = RunConfig(scenario=Scenario(agents=agents, budget=3.0),
                    planners={i: "greedy" for i in range(agents)}, seed=seed, order=order,
                    order_deadline=deadline, out=tmp_path / name, port=0, team=name,
                    timeout=180, live=False)
    summary = run(cfg, before_start=before_start)
    record = json.loads((tmp_path / name / "record.jsonl").read_text().splitlines()[0])
    return {"summary": summary, "record": record}


def engine_trace(seed: int, agents: int = 3) -> float:
    from agent_node.core.episode import run_episode
    from agent_node.planners import make_planner

    sc = Scenario(agents=agents, budget=3.0)
    return run_episode(sc, seed, [make_planner("greedy") for _ in range(agents)]).record[
        "final_trace"]


def test_sequential_order_spreads_a_greedy_team_and_async_collapses(tmp_path):
    seq = bus_run(tmp_path, "seq", seed=3, order="sequential")["record"]
    paths = seq["paths"]
    assert seq["order"] == "sequential"
    assert not all(p == paths[0] for p in paths[1:]), "a free-running greedy team walked one path"
    firsts = {tuple(p[1]) for p in paths}
    assert len(firsts) == 3, f"agents took the same first step: {firsts}"
    # Each agent's first decision waited for the plans of the agents before it.
    first = {d["agent"]: d for d in reversed(seq["decisions"])}
    assert first[0]["wait_s"] < first[2]["wait_s"]
    engine = engine_trace(3)
    assert seq["final_trace"] <= 1.25 * engine, (seq["final_trace"], engine)

    # The old order: at distance 0 nobody waits, so the deterministic planner makes the same
    # choice for everyone and the team maps far less (measured 2.8-8.9x the engine's trace).
    old = bus_run(tmp_path, "async", seed=3, order="async")["record"]
    assert old["order"] == "async"
    assert old["final_trace"] > 1.5 * seq["final_trace"], (old["final_trace"],
                                                          seq["final_trace"])


def test_a_stopped_peer_delays_the_others_at_most_the_deadline(tmp_path):
    deadline = 1.0
    stopped = []

    def freeze(team):  # agent 0 comes first in (distance, id) order: everyone waits for it
        victim = team.child("agent-0").proc.pid
        os.kill(victim, signal.SIGSTOP)
        stopped.append(victim)

    # Four agents: were the deadline counted per follower, agent 3 would wait ~3 of them.
    out = bus_run(tmp_path, "stopped", seed=5, order="sequential", agents=4,
                  deadline=deadline, before_start=freeze)
    rec = out["record"]
    assert stopped
    assert 0 in rec["dead_agents"] + rec["hung_agents"]
    assert rec["distances"][1:] == pytest.approx([3.0, 3.0, 3.0])
    others = [d for d in rec["decisions"] if d["agent"] != 0]
    assert others and all(d["wait_s"] is not None for d in others)
    # Without the deadline they would wait until agent 0 is declared hung (3 s) or dead.
    assert max(d["wait_s"] for d in others) <= deadline + 0.5, [d["wait_s"] for d in others]
    assert any(0 in d["order_missed"] for d in others)
