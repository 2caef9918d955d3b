"""Policy improvement by search (trainer/improve.py) with a tiny real model: a round lowers
the imitation loss on the search's new choices, and a killed run resumes where it stopped."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from agent_node.policy.checkpoint import save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.encoder import ObservationEncoder
from agent_node.policy.planning import PlanningConfig
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.core.scenario import Scenario
from trainer.improve import ImproveConfig, done_rounds, improve, round_seeds

SC = Scenario(agents=2, budget=0.6)
PLANNING = PlanningConfig(candidates=4, virtual="mean", sampler="ddim", steps=2)


def tiny_policy(path):
    torch.manual_seed(0)
    cfg = PolicyConfig.tiny()
    save_checkpoint(path, encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg, planning=PLANNING)
    return path


def test_a_round_lowers_the_imitation_loss_on_the_searchs_choices(tmp_path):
    init = tiny_policy(tmp_path / "init")
    cfg = ImproveConfig(expert="shoot@candidates=16", rounds=1, episodes=4, workers=1,
                        preset="tiny", bc_steps=60, bc_batch=32, bc_lr=3e-3, bc_warmup=5,
                        validation_seeds=[100, 101])
    result = improve(init, tmp_path / "run", SC, cfg, log=lambda m: None)
    (row,) = result["rounds"]
    assert row["imitation_loss_after"] < row["imitation_loss_before"]
    assert row["seeds"] == "5000-5003" and row["episodes"] == 4 and row["bc_steps"] == 60
    assert row["expert"] == "shoot@candidates=16" and row["samples"] > 0
    assert set(row["validation"]) >= {"trace_mean", "traces"}
    assert done_rounds(tmp_path / "run") == result["rounds"]
    assert json.loads((tmp_path / "run" / "baseline.json").read_text()) == result["baseline"]
    # Asked again, nothing runs: the round is kept, and another expert is refused.
    again = improve(init, tmp_path / "run", SC, cfg, log=lambda m: None)
    assert again["rounds"] == result["rounds"]
    with pytest.raises(ValueError, match="another expert"):
        improve(init, tmp_path / "run", SC, ImproveConfig(expert="greedy", rounds=1,
                episodes=4, preset="tiny"), log=lambda m: None)


def test_elite_data_adds_the_searchs_best_plans_beside_each_walked_path():
    from trainer.expert_data import collect_episode

    spec = "shoot@candidates=16,method=cem,iterations=2"
    plain = collect_episode(SC, 5000, spec)
    elite = collect_episode(SC, 5000, spec, elite=3)
    n = len(plain["agent"])
    assert len(elite["agent"]) == 4 * n  # every decision: its walked path and 3 plans
    assert elite["final_trace"] == plain["final_trace"]  # recording changes no decision
    for key in ("actions", "position", "belief", "prev", "real"):
        assert (elite[key][:n] == plain[key]).all()
    for key in ("agent", "position", "remaining", "belief", "prev"):  # same observation
        assert (elite[key][n:] == plain[key].repeat(3, axis=0)).all()
    # A planned path of the search starts at the agent and stays within its budget.
    steps = np.linalg.norm(elite["actions"][n:], axis=-1)
    real = elite["real"][n:]
    assert all(steps[i, :r].sum() <= elite["remaining"][n + i] + 1e-5 for i, r in
               enumerate(real))
    assert real.max() == round(SC.budget / SC.spacing)  # the first plan spends it all


def test_refine_searches_on_from_the_networks_proposals(tmp_path):
    from agent_node.core.episode import run_episode
    from agent_node.planners.diffusion import DiffusionPlanner, shared_policy

    policy = shared_policy(tiny_policy(tmp_path / "p"))
    plans = {}
    for refine in (0, 2):
        planners = [DiffusionPlanner(policy, options={"refine": str(refine), "elite": "2"})
                    for _ in range(SC.agents)]
        plans[refine] = seen = []
        run_episode(SC, 0, planners, on_decision=lambda i, obs, plan, seen=seen:
                    seen.append(plan))
    assert {p.info["candidates"] for p in plans[0]} == {4}
    assert {p.info["candidates"] for p in plans[2]} == {12}  # 4 proposals, 2 rounds of 4
    # The first decision sees the same proposals; searching on never scores worse.
    assert plans[2][0].info["best_trace"] <= plans[0][0].info["best_trace"] + 1e-9
    with pytest.raises(ValueError, match="elite=8 exceeds"):
        DiffusionPlanner(policy, options={"refine": "1"})


def test_round_seeds_stay_in_the_policy_improvement_range():
    cfg = ImproveConfig(episodes=2000, rounds=3)
    assert round_seeds(cfg, 1)[0] == 5000 and round_seeds(cfg, 2)[-1] == 8999
    with pytest.raises(ValueError, match="beyond the policy-improvement range"):
        round_seeds(cfg, 3)


@pytest.mark.slow
def test_a_killed_improve_resumes_without_collecting_again(tmp_path):
    init = tiny_policy(tmp_path / "init")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "launcher.cli", "train", "improve", "--init", str(init),
           "--out", str(out), "--expert", "shoot@candidates=16", "--rounds", "1",
           "--episodes", "4", "--workers", "1", "--preset", "tiny", "--bc-steps", "400",
           "--bc-batch", "32", "--validation-seeds", "100-103", "--agents", "2",
           "--budget", "0.6", "--threads", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    state = out / "round_1" / "bc" / "train_state.pt"
    deadline = time.monotonic() + 120
    while not state.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # mid-training: the data is in, the round is not
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()
    assert not done_rounds(out)
    (shard,) = (out / "round_1" / "data").glob("shard_*.npz")
    stamp = shard.stat().st_mtime_ns
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert shard.stat().st_mtime_ns == stamp  # the collected episodes were kept, not redone
    (row,) = done_rounds(out)
    assert row["bc_steps"] == 400
    log = (out / "round_1" / "bc" / "train_log.csv").read_text().splitlines()
    assert [int(line.split(",")[0]) for line in log[1:]][-1] == 400
    assert json.loads((out / "config.json").read_text())["expert"] == "shoot@candidates=16"
