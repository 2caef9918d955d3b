"""The encoder as the planner runs it (traced, on the additive form of the attention mask)
computes the module's function bit for bit, and a planner runs it traced."""

from __future__ import annotations

import numpy as np
import torch

from agent_node.core.episode import run_episode
from agent_node.planners import make_planner
from agent_node.planners.traced import _TRACED, attention_bias, traced_graph
from agent_node.policy.checkpoint import save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.encoder import ObservationEncoder, neighbor_mask
from agent_node.policy.planning import PlanningConfig
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.core.field import make_roadmap
from belief_service.core.scenario import Scenario


def test_attention_bias_is_zero_where_allowed_and_minus_infinity_elsewhere():
    allowed = neighbor_mask(torch.tensor([[1, -1], [0, 2], [1, 0]]), 3)
    bias = attention_bias(allowed)
    assert bias.dtype == torch.float32
    assert torch.equal(bias == 0, allowed)
    assert torch.isneginf(bias[~allowed]).all()
    assert attention_bias(None) is None


def test_the_traced_encoder_equals_the_module_bit_for_bit():
    torch.manual_seed(0)
    graph = ObservationEncoder(PolicyConfig.tiny()).graph.eval()
    roadmap = make_roadmap(Scenario(roadmap_nodes=40, roadmap_k=6), 3)
    n = len(roadmap.nodes)
    allowed = neighbor_mask(torch.from_numpy(roadmap.neighbors), n)
    fast = traced_graph(graph, n, attention_bias(allowed))
    assert isinstance(fast, torch.jit.ScriptModule)
    assert traced_graph(graph, n, attention_bias(allowed)) is fast  # traced once a size
    pos = torch.randn(n, graph.pos_embed.in_features)
    with torch.inference_mode():
        for seed in range(3):  # new inputs each call: the trace keeps no values
            g = torch.Generator().manual_seed(seed)
            node = torch.randn(1, n, graph.node_embed.in_features, generator=g)
            agent = torch.randn(1, graph.agent_embed.in_features, generator=g)
            assert torch.equal(fast(node, pos, agent, attention_bias(allowed)),
                               graph(node, pos, agent, allowed))


def test_a_planner_runs_its_encoder_traced(tmp_path):
    torch.manual_seed(0)
    cfg = PolicyConfig.tiny()
    save_checkpoint(tmp_path / "ck", encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg,
                    planning=PlanningConfig(candidates=6, virtual="mean", sampler="ddim",
                                            steps=2))
    sc = Scenario(agents=2, budget=0.5)
    planners = [make_planner(f"diffusion:{tmp_path / 'ck'}") for _ in range(2)]
    record = run_episode(sc, 1, planners, "p").record
    assert np.isfinite(record["final_trace"])
    graph = planners[0].policy.encoder.graph
    assert isinstance(_TRACED[graph][sc.roadmap_nodes + 1], torch.jit.ScriptModule)
