"""The sensitivity bench: an input the network cannot see changes nothing, one it sees does."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from agent_node.policy.checkpoint import save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.encoder import ObservationEncoder
from agent_node.policy.planning import PlanningConfig
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.core.scenario import Scenario
from launcher.benches.sensitivity import HIDDEN, main, sensitivity


def test_an_input_the_encoder_ignores_changes_nothing(tmp_path, capsys):
    torch.manual_seed(0)
    cfg = dataclasses.replace(PolicyConfig.tiny(), prediction="x0")
    encoder = ObservationEncoder(cfg)
    with torch.no_grad():
        encoder.graph.node_embed.weight[:, 2] = 0.0  # the GP mean's column: unseen
    save_checkpoint(tmp_path / "ck", encoder=encoder, denoiser=ConditionalUnet1D.from_config(cfg),
                    config=cfg, planning=PlanningConfig(candidates=4, virtual="mean",
                                                        sampler="direct"))
    spec = f"diffusion:{tmp_path / 'ck'}"
    out = sensitivity(spec, Scenario(agents=2, budget=0.5), seed=3, draws=4)
    assert set(out) == set(HIDDEN) | {"noise", "decisions"}
    assert out["decisions"] > 2
    assert out["mean"] == 0.0
    assert out["std"] > 0.0 and out["position"] > 0.0 and out["noise"] > 0.0
    assert main(["--planner", spec, "--agents", "2", "--seed", "3", "--draws", "2"]) == 0
    assert '"mean": 0.0' in capsys.readouterr().out


def test_a_noise_predicting_checkpoint_is_refused_with_the_reason(tmp_path):
    cfg = PolicyConfig.tiny()
    save_checkpoint(tmp_path / "eps", encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg)
    with pytest.raises(SystemExit, match="predicts the noise"):
        sensitivity(f"diffusion:{tmp_path / 'eps'}", Scenario(agents=1, budget=0.3), seed=3)
