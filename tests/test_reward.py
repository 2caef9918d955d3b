"""Reward fine-tuning (trainer/reward.py): the torch score is the numpy score, the torch
walk is the planner's walk, recorded decisions replay, and training through the score
lowers it; tiny real models, real episodes."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from agent_node.core.planner import cut_to_budget
from agent_node.planners.shoot import cold_walks, heading_walk
from agent_node.policy.checkpoint import load_checkpoint, save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.encoder import ObservationEncoder
from agent_node.policy.planning import PlanningConfig
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.core.field import grid_points
from belief_service.core.gp import GP
from belief_service.core.metric import predicted_traces, with_virtual
from belief_service.core.scenario import Scenario
from trainer.reward import (
    RewardConfig,
    States,
    collect_states,
    condition,
    decision_loss,
    score_state,
    state_score,
    traces_t,
    train_reward,
    walk_t,
    within_budget,
)

GRID = grid_points(30)


def belief(rng, n: int) -> GP:
    gp = GP(GRID, 0.25, 1e-6)
    if n:
        gp.add(rng.random((n, 2)), rng.normal(0.3, 0.5, n))
    return gp


@pytest.mark.parametrize("n, p", [(0, 0), (0, 10), (40, 0), (120, 30)])
def test_the_torch_score_is_the_planners_score(n, p):
    rng = np.random.default_rng(n + p)
    gp = belief(rng, n)
    peers = rng.random((p, 2))
    start = np.array([0.02, 0.97])  # near a corner: walks reflect
    way = cold_walks(rng, start, 24, 8, 0.1)
    way[3] = way[2]  # an exact tie stays a tie
    mask = cut_to_budget(start, way, 0.45)  # padded waypoints past the budget
    want = predicted_traces(with_virtual(gp, peers, "mean"), way, 0.4, 1.0, "mean", mask)
    st = score_state(np.asarray(gp.X).reshape(-1, 2), peers, GRID, gp.grid_mean, 0.25, 1.0,
                     1e-6, 0.4, 1.0)
    got = traces_t(st, torch.from_numpy(way), torch.from_numpy(mask)).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    assert got[3] == got[2]


def test_the_torch_walk_and_budget_are_the_planners_and_the_score_has_a_gradient():
    rng = np.random.default_rng(3)
    start = np.array([0.95, 0.04])
    deltas = rng.normal(size=(16, 8, 2))
    want = heading_walk(start, np.arctan2(deltas[..., 1], deltas[..., 0]), 0.1)
    got = walk_t(torch.from_numpy(start), torch.from_numpy(deltas), 0.1).numpy()
    np.testing.assert_allclose(got, want, atol=1e-12)
    mask = within_budget(torch.from_numpy(start), torch.from_numpy(want), 0.35).numpy()
    assert (mask == cut_to_budget(start, want, 0.35)).all()

    gp = belief(rng, 30)
    st = score_state(gp.X, np.zeros((0, 2)), GRID, gp.grid_mean, 0.25, 1.0, 1e-6, 0.4, 1.0)
    d = torch.from_numpy(deltas).requires_grad_(True)
    way = walk_t(torch.from_numpy(start), d, 0.1)
    traces_t(st, way, torch.ones(16, 8, dtype=torch.bool)).sum().backward()
    assert torch.isfinite(d.grad).all() and d.grad.abs().sum() > 0


SCENARIO = Scenario(agents=2, budget=0.8)
PLANNING = PlanningConfig(candidates=6, virtual="mean", sampler="direct", warm_candidates=2,
                          warm_level=2, stride="spacing")


@pytest.fixture(scope="module")
def proposer(tmp_path_factory):
    """A tiny untrained one-call proposer and the states of its own episodes."""
    root = tmp_path_factory.mktemp("reward")
    torch.manual_seed(0)
    cfg = PolicyConfig.from_dict(PolicyConfig.tiny().to_dict() | {"prediction": "x0"})
    save_checkpoint(root / "init", encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg, planning=PLANNING)
    spec = f"aid:{root / 'init'}"
    states = collect_states(spec, 2, [6000, 6001], root / "states.npz", every=1,
                            scenario=SCENARIO.model_dump())
    return root / "init", states


def test_recorded_decisions_replay_their_belief(proposer):
    _, path = proposer
    states = States([path])
    assert len(states) == states.meta[0]["states"] > 4
    assert states.meta[0]["agents"] == 2
    s = states.get(len(states) - 1)
    assert len(s["measured"]) > 0 and s["cond"].ndim == 1
    assert any(states.get(k)["has_guess"] for k in range(len(states)))
    # the encoder of the recorded frames t-1 and t gives the recorded condition
    policy = load_checkpoint(proposer[0])
    for k in (0, len(states) - 1):
        with torch.no_grad():
            got = condition(policy, states.get(k), train_encoder=True)
        np.testing.assert_allclose(got.numpy()[0], states.get(k)["cond"], atol=1e-5)
    # the recorded belief's trace before any candidate is the belief's own, conditioned on
    # the peers' plans: at most the trace of the measured points alone
    alone = score_state(s["measured"], np.zeros((0, 2)), s["grid"], s["grid_mean"], 0.25 *
                        1.0, 1.0, s["gp"]["noise_var"], 0.4, 1.0)
    assert state_score(s).trace <= alone.trace + 1e-9


def test_training_through_the_score_lowers_it_and_keeps_the_planning(proposer, tmp_path):
    init, path = proposer
    cfg = RewardConfig(steps=30, batch=4, candidates=6, lr=3e-3, warmup=2, eval_every=30,
                       eval_seeds=[], held_out=2, best_weight=0.0)
    summary = train_reward(init, [path], tmp_path / "o", cfg)
    assert summary["steps"] == 30
    before, after = load_checkpoint(init), load_checkpoint(tmp_path / "o" / "last")
    assert after.planning == before.planning and after.config == before.config
    assert after.meta["training"]["reward"]["steps"] == 30
    # the proposals' mean relative trace on the training decisions, same noise
    states = States([path])
    ids = range(len(states))

    def mean_loss(policy) -> float:
        gen = torch.Generator().manual_seed(7)
        with torch.no_grad():
            return float(np.mean([float(decision_loss(policy.denoiser, policy, states.get(k),
                                                      state_score(states.get(k)), cfg,
                                                      gen)[1].mean()) for k in ids]))

    assert mean_loss(after) < mean_loss(before) - 1e-3


def test_a_cache_too_small_for_any_state_trains_the_same_weights(proposer, tmp_path):
    # Conditioned states dropped past the memory bound are rebuilt when drawn again, the
    # same numbers: a bound that keeps none of them changes nothing but the time.
    init, path = proposer
    cfg = RewardConfig(steps=6, batch=3, candidates=4, warmup=2, eval_every=6,
                       eval_seeds=[], held_out=1)
    train_reward(init, [path], tmp_path / "kept", cfg)
    train_reward(init, [path], tmp_path / "dropped", replace(cfg, cache_gb=0.0))
    kept, dropped = (load_checkpoint(tmp_path / d / "last") for d in ("kept", "dropped"))
    for a, b in zip(kept.denoiser.parameters(), dropped.denoiser.parameters(), strict=True):
        assert torch.equal(a, b)


def test_a_checkpoint_that_does_not_propose_in_one_call_is_refused(tmp_path):
    cfg = PolicyConfig.tiny()
    save_checkpoint(tmp_path / "eps", encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg,
                    planning=PlanningConfig(candidates=4, virtual="mean"))
    with pytest.raises(ValueError, match="one call"):
        train_reward(tmp_path / "eps", [], tmp_path / "o", RewardConfig(steps=1))


def test_the_commands_name_the_bad_argument(proposer, tmp_path):
    init, states = proposer

    def aid(*args):
        return subprocess.run([sys.executable, "-m", "launcher.cli", "train", *args],
                              capture_output=True, text=True, timeout=300)

    eps = tmp_path / "eps"
    cfg = PolicyConfig.tiny()
    save_checkpoint(eps, encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg,
                    planning=PlanningConfig(candidates=4, virtual="mean"))
    r = aid("reward", "--init", str(eps), "--states", str(states), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "--init" in r.stderr and "one call" in r.stderr
    r = aid("reward", "--init", str(init), "--states", str(tmp_path / "none.npz"), "--out",
            str(tmp_path / "o"))
    assert r.returncode == 2 and "--states" in r.stderr
    r = aid("states", "--planner", "greedy", "--out", str(tmp_path / "s.npz"))
    assert r.returncode == 2 and "--planner" in r.stderr and "learned" in r.stderr
    r = aid("states", "--planner", f"aid:{init}", "--out", str(tmp_path / "s.txt"))
    assert r.returncode == 2 and "--out" in r.stderr
    assert not (tmp_path / "o").exists()
