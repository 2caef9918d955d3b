"""Planning `belief_seen=peers`: the network sees the belief after the peers' planned
waypoints (as the scoring conditions each candidate), the collection stores that belief
when asked, and data and checkpoint must agree on which belief they see."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent_node.core.intent import Intent
from agent_node.core.planner import Observation
from agent_node.planners.diffusion import peers_measured
from agent_node.policy.planning import PlanningConfig, PlanningError
from belief_service.core.gp import GP
from belief_service.core.scenario import Scenario
from trainer.bc import check_belief_seen
from trainer.expert_data import ExpertData, collect_episode, joined_config, save_shard, write_config

SC = Scenario(agents=2, budget=0.6)
EXPERT = "shoot@candidates=8,method=cem,iterations=2"


def observation(peer_waypoints: np.ndarray) -> Observation:
    grid = np.stack(np.meshgrid(np.linspace(0, 1, 10), np.linspace(0, 1, 10)), -1).reshape(-1, 2)
    gp = GP(grid, 0.25, 1e-6)
    gp.add(np.array([[0.2, 0.2], [0.5, 0.6]]), np.array([0.3, 0.8]))
    peers = {1: Intent(np.zeros(2), np.eye(2), peer_waypoints)}
    return Observation(np.array([0.2, 0.2]), 1.0, 0.0, 0.0, gp, None, peers)


def test_the_peers_planned_waypoints_lower_the_std_there_and_keep_the_mean():
    near, far = np.array([[0.8, 0.8]]), np.array([[0.05, 0.95]])
    obs = observation(np.array([[0.8, 0.8], [0.85, 0.8]]))
    seen = peers_measured(obs, "mean")
    mean, var = obs.belief.predict(np.vstack([near, far]))
    mean_p, var_p = seen.predict(np.vstack([near, far]))
    assert np.allclose(mean_p, mean, atol=1e-9)  # virtual values are the posterior mean
    assert var_p[0] < 0.1 * var[0]  # a peer will measure here
    assert var_p[1] == pytest.approx(var[1], rel=0.05)  # far from every peer: as before
    alone = observation(np.zeros((0, 2)))
    assert peers_measured(alone, "mean") is alone.belief  # no peer plans: the same belief


def test_an_unknown_belief_is_refused_naming_the_field():
    with pytest.raises(PlanningError, match="belief_seen"):
        PlanningConfig(belief_seen="theirs")


def test_the_collection_stores_the_belief_asked_for_and_the_checkpoint_must_agree(tmp_path):
    own = collect_episode(SC, 5000, EXPERT)
    peers = collect_episode(SC, 5000, EXPERT, belief_seen="peers")
    assert np.array_equal(own["actions"], peers["actions"])  # the same expert episode
    assert np.array_equal(own["belief"][:, :, 0], peers["belief"][:, :, 0])  # the mean
    first_with_a_peer_plan = 2  # both agents have planned once
    later = slice(first_with_a_peer_plan, None)
    assert (peers["belief"][later, :, 1] <= own["belief"][later, :, 1] + 1e-3).all()
    assert (peers["belief"][later, :, 1] < own["belief"][later, :, 1] - 1e-3).any()

    for name, seen, episode in (("own", "own", own), ("peers", "peers", peers)):
        (tmp_path / name).mkdir()
        save_shard(tmp_path / name, [episode])
        write_config(tmp_path / name, {"expert": EXPERT, "scenario": SC.model_dump(),
                                       "seeds": [5000],
                                       **({"belief_seen": seen} if seen != "own" else {})})
    data = ExpertData.load(tmp_path / "peers")
    check_belief_seen(data.config, PlanningConfig(belief_seen="peers"))
    with pytest.raises(ValueError, match="belief_seen=peers"):
        check_belief_seen(data.config, None)  # planning that sees its own belief
    with pytest.raises(ValueError, match="different beliefs"):
        joined_config([json.loads((tmp_path / n / "config.json").read_text())
                       for n in ("own", "peers")], [tmp_path / "own", tmp_path / "peers"])
    with pytest.raises(ValueError, match="belief_seen"):  # one directory, one belief
        write_config(tmp_path / "peers", {"expert": EXPERT, "scenario": SC.model_dump(),
                                          "seeds": [5001]})


def test_a_planner_seeing_the_peers_plans_builds_its_frame_from_them(tmp_path):
    import dataclasses

    import torch

    from agent_node.core.episode import run_episode
    from agent_node.planners import make_planner
    from agent_node.policy.checkpoint import save_checkpoint
    from agent_node.policy.config import PolicyConfig
    from agent_node.policy.encoder import ObservationEncoder
    from agent_node.policy.observation import build_frame
    from agent_node.policy.unet import ConditionalUnet1D

    torch.manual_seed(0)
    cfg = dataclasses.replace(PolicyConfig.tiny(), prediction="x0")
    save_checkpoint(tmp_path / "ck", encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg,
                    planning=PlanningConfig(candidates=4, virtual="mean", sampler="direct",
                                            belief_seen="peers"))
    planners = [make_planner(f"diffusion:{tmp_path / 'ck'}") for _ in range(SC.agents)]
    lower = []

    def seen(i, obs, plan):
        own = build_frame(obs, obs.roadmap, SC.mu_th).node_feats[:, 3]  # the std column
        lower.append(bool((planners[i].frame.node_feats[:, 3] < own - 1e-6).any()))

    run_episode(SC, 100, planners, "diffusion", on_decision=seen)
    assert not lower[0] and any(lower[2:])  # no peer plan at the first decision, then some
