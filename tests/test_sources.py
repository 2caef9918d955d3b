"""Where a sampling planner's chosen path comes from (plan.info["sources"] and
launcher/benches/sources.py): every scored path belongs to one source, the chosen one is
the best source's best, and the tally counts what it says."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from agent_node.core.episode import run_episode
from agent_node.planners import make_planner
from agent_node.planners.shoot import best_by_source
from agent_node.policy.checkpoint import save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.encoder import ObservationEncoder
from agent_node.policy.planning import PlanningConfig
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.core.scenario import Scenario
from launcher.benches.sources import main, tally

SC = Scenario(agents=2, budget=0.6)


def test_each_source_holds_its_own_paths_best():
    traces = np.array([5.0, 4.0, 3.0, 9.0, 1.0, 2.0])
    got = best_by_source([("a", 2), ("empty", 0), ("b", 1), ("c", 3)], traces)
    assert got == {"a": 4.0, "b": 3.0, "c": 1.0}  # no paths, no entry
    with pytest.raises(ValueError, match="do not cover"):
        best_by_source([("a", 2)], traces)


def test_the_tally_counts_choices_and_excess():
    decisions = [{"net": 2.0, "walks": 1.0}, {"net": 1.0, "walks": 1.0}, {"walks": 4.0}]
    got = tally(decisions)
    assert list(got) == ["net", "walks"]
    assert got["net"]["chosen"] == pytest.approx(1 / 3)  # a tie goes to the first source
    assert got["walks"]["chosen"] == pytest.approx(2 / 3)
    assert got["net"]["present"] == pytest.approx(2 / 3)
    assert got["net"]["excess_median"] == pytest.approx(0.5)  # (1.0 and 0.0)
    assert got["walks"]["excess_mean"] == pytest.approx(0.0)


def episode_sources(spec: str) -> list[dict]:
    seen = []
    planners = [make_planner(spec) for _ in range(SC.agents)]
    run_episode(SC, 100, planners, spec, on_decision=lambda i, obs, plan: seen.append(plan))
    return seen


def test_the_search_reports_every_round_and_chooses_the_best_sources_best():
    plans = episode_sources("shoot@candidates=8,method=cem,iterations=3,warm_candidates=4")
    assert len(plans) > 3
    for plan in plans:
        src = plan.info["sources"]
        assert {"walks", "refine 1", "refine 2"} <= set(src) <= {"warm walks", "walks",
                                                                 "refine 1", "refine 2"}
        assert min(src.values()) == plan.info["best_trace"]
    assert any("warm walks" in p.info["sources"] for p in plans)  # once there is a plan


def test_a_diffusion_planner_names_its_proposals_walks_and_rounds(tmp_path):
    torch.manual_seed(0)
    cfg = dataclasses.replace(PolicyConfig.tiny(), prediction="x0")
    planning = PlanningConfig(candidates=6, virtual="mean", sampler="direct",
                              warm_candidates=2, warm_level=2, random_candidates=3,
                              keep_plan=2, refine=1, stride="spacing")
    save_checkpoint(tmp_path / "ck", encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg, planning=planning)
    plans = episode_sources(f"diffusion:{tmp_path / 'ck'}")
    names = {"network", "network warm", "walks", "warm walks", "refine 1"}
    for plan in plans:
        src = plan.info["sources"]
        assert {"network", "walks", "refine 1"} <= set(src) <= names
        assert min(src.values()) == plan.info["best_trace"]
    assert all(names == set(p.info["sources"]) for p in plans[SC.agents:])  # warm from then


def test_the_bench_prints_a_row_a_source(capsys):
    spec = "shoot@candidates=8,method=cem,iterations=2"
    assert main(["--planner", spec, "--agents", "2", "--seeds", "100", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["decisions"] > 3 and set(out["sources"]) >= {"walks", "refine 1"}
    assert sum(row["chosen"] for row in out["sources"].values()) == pytest.approx(1.0)
    with pytest.raises(SystemExit):
        main(["--planner", "greedy", "--agents", "2", "--seeds", "100"])  # no sources
    with pytest.raises(SystemExit):
        main(["--seeds", "x"])
