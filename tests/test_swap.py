"""Per-agent checkpoints on the bus: swap during a run, refusal keeps the old one."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from agent_node.policy.checkpoint import save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.encoder import ObservationEncoder
from agent_node.policy.unet import ConditionalUnet1D

ROOT = Path(__file__).resolve().parents[1]


def tiny(path: Path, seed: int) -> str:
    torch.manual_seed(seed)
    cfg = PolicyConfig.tiny()
    return save_checkpoint(path, encoder=ObservationEncoder(cfg),
                           denoiser=ConditionalUnet1D.from_config(cfg), config=cfg)


@pytest.mark.slow
def test_swap_during_a_run_and_refusal_of_a_corrupt_checkpoint(tmp_path):
    from belief_service.core.scenario import Scenario
    from belief_service.transport.bus import free_port
    from launcher.commands.swap import request_swap
    from launcher.run import RunConfig, run

    a, b, bad = tmp_path / "a", tmp_path / "b", tmp_path / "bad"
    va, vb = tiny(a, 0), tiny(b, 1)
    shutil.copytree(a, bad)
    raw = bytearray((bad / "model.safetensors").read_bytes())
    raw[-1] ^= 0xFF
    (bad / "model.safetensors").write_bytes(bytes(raw))

    port, team = free_port(), f"swap{free_port()}"
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = RunConfig(scenario=Scenario(agents=3, budget=0.8),
                    planners={0: f"diffusion:{a}", 1: f"diffusion:{a}", 2: "greedy"},
                    seed=2, out=tmp_path / "run", port=port, team=team, timeout=180, live=False)
    replies = {}

    def before_start(t):
        op = t.credential("operator")  # only the operator may swap
        replies["ok"] = request_swap(endpoint, team, 0, str(b), credentials=op)
        replies["corrupt"] = request_swap(endpoint, team, 1, str(bad), credentials=op)
        replies["greedy"] = request_swap(endpoint, team, 2, str(b), credentials=op)
        replies["cli"] = subprocess.run(
            [sys.executable, "-m", "launcher.cli", "swap", "--team", team, "--agent", "1",
             "--checkpoint", str(tmp_path / "missing"), "--connect", endpoint,
             "--credentials", str(op)],
            cwd=ROOT, capture_output=True, text=True, timeout=60)

    summary = run(cfg, before_start=before_start)
    assert summary["complete"]  # the run went on
    assert replies["ok"].ok and replies["ok"].version == vb != va
    assert not replies["corrupt"].ok and "sha256" in replies["corrupt"].reason
    assert replies["corrupt"].version == va  # agent 1 kept the old weights
    assert not replies["greedy"].ok and "no checkpoint" in replies["greedy"].reason
    cli = replies["cli"]
    assert cli.returncode == 1 and "refused" in cli.stdout, cli.stdout + cli.stderr
    tracks = {i: json.loads((tmp_path / "run" / "agents" / f"agent-{i}.json").read_text())
              for i in (0, 1)}
    assert {d["version"] for d in tracks[0]["decisions"]} == {vb}
    assert {d["version"] for d in tracks[1]["decisions"]} == {va}
    stats = json.loads((tmp_path / "run" / "stats.json").read_text())
    assert stats["0"]["swaps.ok"] == 1
    assert stats["1"]["swaps.refused"] == 2  # the corrupt and the missing checkpoint


def test_a_checkpoint_the_planner_cannot_take_is_refused_not_a_crash(tmp_path):
    """The planner's own check can fail after the checkpoint loaded (here the
    agent's `execute_waypoints=8` against a new horizon of 4): the agent answers with the
    reason and keeps the old checkpoint, instead of raising in zenoh's callback."""
    from agent_node.node import AgentNode
    from belief_service.transport import bus
    from launcher.commands.swap import request_swap

    a, b = tmp_path / "a", tmp_path / "b"
    va = tiny(a, 0)
    torch.manual_seed(1)
    cfg = dataclasses.replace(PolicyConfig.tiny(), horizon=4)
    save_checkpoint(b, encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg)
    port = bus.free_port()
    router = bus.open_router(port)
    node = AgentNode(router, "sw", 0, f"diffusion:{a}@execute_waypoints=8")
    try:
        reply = request_swap(bus.endpoint(port), "sw", 0, str(b), timeout=20)
        assert reply is not None and not reply.ok, reply
        assert "planner refused it" in reply.reason and "horizon" in reply.reason
        assert reply.version == va == node.version()
        assert node.counters.snapshot()["swaps.refused"] == 1
    finally:
        node.close()
        router.close()
