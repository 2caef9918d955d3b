"""The diffusion planner and its behaviour cloning, with tiny real models."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from agent_node.core.episode import run_episode
from agent_node.planners.diffusion import DiffusionPlanner
from agent_node.policy.checkpoint import load_checkpoint, save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.ddpm import DDPM
from agent_node.policy.encoder import EncoderInput, ObservationEncoder
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.core.scenario import Scenario


def tiny_checkpoint(path, seed=0):
    torch.manual_seed(seed)
    cfg = PolicyConfig.tiny()
    save_checkpoint(path, encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg)
    return path


def synthetic(n: int, rng: np.random.Generator, n_nodes: int = 12):
    """An expert whose path heads along an angle that only the node features reveal."""
    theta = rng.uniform(0, 2 * np.pi, size=n)
    nodes = rng.uniform(size=(n, 2, n_nodes, 5)).astype(np.float32)
    nodes[..., 2] = np.cos(theta)[:, None, None]
    nodes[..., 3] = np.sin(theta)[:, None, None]
    agent = rng.uniform(size=(n, 2, 4)).astype(np.float32)
    target = np.stack([np.cos(theta), np.sin(theta)], axis=-1)[:, None, :].repeat(8, axis=1)
    return nodes, agent, target.astype(np.float32), theta


def test_tiny_model_learns_an_observation_dependent_expert():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = PolicyConfig.tiny().replace(attention="full", denoise_steps=10, ft_steps=5)
    enc, den = ObservationEncoder(cfg), ConditionalUnet1D.from_config(cfg)
    ddpm = DDPM.from_config(cfg)
    opt = torch.optim.AdamW(list(enc.parameters()) + list(den.parameters()), lr=3e-3)
    pos = torch.zeros(12, 32)
    for _ in range(400):
        nodes, agent, target, _ = synthetic(64, rng)
        inp = EncoderInput(torch.from_numpy(nodes), pos, torch.from_numpy(agent))
        loss = ddpm.training_loss(den, torch.from_numpy(target) * 0.7, enc(inp), n_noise=2)
        opt.zero_grad()
        loss.backward()
        opt.step()
    nodes, agent, _, theta = synthetic(200, np.random.default_rng(99))
    inp = EncoderInput(torch.from_numpy(nodes), pos, torch.from_numpy(agent))
    g = torch.Generator().manual_seed(0)

    def hit_rate(cond):
        x0 = ddpm.sample(den, cond, 1, generator=g).x0[:, 0, 0].numpy()
        err = np.angle(np.exp(1j * (np.arctan2(x0[:, 1], x0[:, 0]) - theta)))
        return np.mean(np.abs(err) < np.deg2rad(30))

    with torch.no_grad():
        cond = enc(inp)
        assert hit_rate(cond) >= 0.9
        assert hit_rate(torch.zeros_like(cond)) < 0.5


def test_diffusion_team_stays_on_the_map_and_spends_its_budget(tmp_path):
    policy = load_checkpoint(tiny_checkpoint(tmp_path / "ck"))
    sc = Scenario(agents=2, budget=0.7)
    rec = run_episode(sc, 3, [DiffusionPlanner(policy) for _ in range(2)], "diffusion").record
    for path in rec["paths"]:
        p = np.array(path)
        assert ((p >= 0) & (p <= 1)).all()
    total = sum(np.linalg.norm(np.diff(np.array(p), axis=0), axis=1).sum() for p in rec["paths"])
    if not rec["stuck_agents"]:
        assert total == pytest.approx(1.4, abs=1e-9)
    parts = rec["decisions"][0]["timings"]
    assert {"observation", "encoder", "denoise", "score"} <= set(parts)
    # Intent fitted to all 5 x 8 candidate waypoints.
    assert len(rec["intents"][0]["waypoints"]) == 8


def test_diffusion_episode_reproduces_for_a_seed(tmp_path):
    policy = load_checkpoint(tiny_checkpoint(tmp_path / "ck"))
    sc = Scenario(agents=2, budget=0.5)
    a, b = (run_episode(sc, 4, [DiffusionPlanner(policy) for _ in range(2)]).record
            for _ in range(2))
    assert a["paths"] == b["paths"] and a["final_trace"] == b["final_trace"]


def aid(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "launcher.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow
def test_collect_train_bench_round_trip(tmp_path):
    data, out = tmp_path / "data", tmp_path / "bc"
    r = aid("collect", "--seeds", "1000-1001", "--agents", "2", "--budget", "0.6",
            "--workers", "1", "--out", str(data))
    assert r.returncode == 0, r.stderr
    assert "collect: 2 episodes written" in r.stderr  # progress where no bar is drawn
    r = aid("collect", "--seeds", "1000-1002", "--agents", "2", "--budget", "0.6",
            "--workers", "1", "--out", str(data))
    assert "skipped 2" in r.stdout, r.stdout
    r = aid("train", "bc", "--data", str(data), "--out", str(out), "--preset", "tiny",
            "--steps", "6", "--batch", "8", "--eval-every", "3", "--eval-seeds", "100",
            "--eval-agents", "2")
    assert r.returncode == 0, r.stderr
    assert "bc: step 6/6 loss" in r.stderr
    validation = json.loads((out / "best" / "config.json").read_text())["evaluation"]
    assert validation["validation"]["agents"] == 2  # --eval-agents sets the team evaluated
    assert (out / "best" / "model.safetensors").exists()
    log = (out / "train_log.csv").read_text().splitlines()
    assert log[0].startswith("step") and len(log) == 3
    r = aid("train", "bc", "--data", str(data), "--out", str(out), "--preset", "tiny",
            "--steps", "9", "--batch", "8", "--eval-every", "3", "--eval-seeds", "100",
            "--resume")
    assert r.returncode == 0, r.stderr
    assert len((out / "train_log.csv").read_text().splitlines()) == 4
    cfg = json.loads((out / "best" / "config.json").read_text())
    assert cfg["training"]["samples"] > 0
    r = aid("bench", "--planners", f"diffusion:{out / 'best'},greedy", "--agents", "2",
            "--seeds", "0", "--budget", "0.4", "--workers", "1")
    assert r.returncode == 0, r.stderr


def test_bad_training_arguments_name_the_flag(tmp_path):
    r = aid("train", "bc", "--data", str(tmp_path), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "--data" in r.stderr
    for name, mu_th in (("a", 0.4), ("b", 0.5)):  # two sets whose frames would not compare
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(json.dumps(
            {"expert": "greedy", "scenario": {"mu_th": mu_th, "beta": 1.0}, "seeds": [1000]}))
    r = aid("train", "bc", "--data", str(tmp_path / "a"), "--data", str(tmp_path / "b"),
            "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "--data" in r.stderr and "mu_th" in r.stderr
    assert not (tmp_path / "o").exists()
    r = aid("bench", "--planners", f"diffusion:{tmp_path / 'nothing'}", "--seeds", "0")
    assert r.returncode == 2 and "--planners" in r.stderr
