"""The GEMM re-layout of the U-Net (planning kernels "gemm") computes the same function as
the module it was built from, and a planner using it makes the same decisions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from agent_node.core.episode import run_episode
from agent_node.planners import make_planner
from agent_node.planners.traced import _TRACED
from agent_node.policy.checkpoint import save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.encoder import ObservationEncoder
from agent_node.policy.planning import PlanningConfig
from agent_node.policy.unet import ConditionalUnet1D
from agent_node.policy.unet_gemm import GemmConv1d, GemmConvTranspose1d, GemmUnet
from belief_service.core.scenario import Scenario

TOL = 1e-5  # float32 rounding: the sums run in another order


@pytest.mark.parametrize(("c_in", "c_out", "kernel", "stride", "pad"),
                         [(2, 8, 5, 1, 2), (8, 8, 3, 2, 1), (16, 4, 1, 1, 0), (3, 6, 5, 2, 2)])
def test_gemm_convolution_equals_conv1d(c_in, c_out, kernel, stride, pad):
    torch.manual_seed(0)
    conv = nn.Conv1d(c_in, c_out, kernel, stride=stride, padding=pad)
    x = torch.randn(7, c_in, 8)
    with torch.no_grad():  # the GEMM layout is time-major: (B, T, C)
        torch.testing.assert_close(GemmConv1d(conv)(x.transpose(1, 2)),
                                   conv(x).transpose(1, 2), atol=TOL, rtol=0)


def test_gemm_transposed_convolution_equals_conv_transpose1d():
    torch.manual_seed(0)
    conv = nn.ConvTranspose1d(6, 5, 4, stride=2, padding=1)
    x = torch.randn(3, 6, 4)
    with torch.no_grad():
        torch.testing.assert_close(GemmConvTranspose1d(conv)(x.transpose(1, 2)),
                                   conv(x).transpose(1, 2), atol=TOL, rtol=0)
    with pytest.raises(ValueError, match="kernel 4, stride 2, padding 1"):
        GemmConvTranspose1d(nn.ConvTranspose1d(6, 5, 3, stride=2, padding=1))


@pytest.mark.parametrize("channels", [(8,), (8, 16), (8, 16, 16)])
def test_gemm_unet_equals_the_unet(channels):
    torch.manual_seed(1)
    unet = ConditionalUnet1D(2, 12, horizon=8, channels=channels, kernel_size=5, n_groups=4,
                             step_embed_dim=8).eval()
    gemm = GemmUnet(unet).eval()
    x = torch.randn(6, 8, 2)
    with torch.no_grad():
        # the planner's case: one condition and one step for the whole batch (FiLM on one row)
        cond = torch.randn(1, 12).expand(6, -1)
        torch.testing.assert_close(gemm(x, 4, cond), unet(x, 4, cond), atol=TOL, rtol=0)
        # distinct rows: FiLM per row
        k, cond = torch.randint(0, 20, (6,)), torch.randn(6, 12)
        torch.testing.assert_close(gemm(x, k, cond), unet(x, k, cond), atol=TOL, rtol=0)


def test_a_planner_on_gemm_kernels_makes_the_same_decisions(tmp_path):
    torch.manual_seed(0)
    cfg = PolicyConfig.tiny()
    planning = PlanningConfig(candidates=12, virtual="mean", sampler="ddim", steps=3)
    save_checkpoint(tmp_path / "ck", encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg, planning=planning)
    sc = Scenario(agents=2, budget=0.6)
    conv = run_episode(sc, 2, [make_planner(f"diffusion:{tmp_path / 'ck'}") for _ in range(2)],
                       "p").record
    planners = [make_planner(f"diffusion:{tmp_path / 'ck'}@kernels=gemm") for _ in range(2)]
    assert planners[0].planning.kernels == "gemm"
    gemm = run_episode(sc, 2, planners, "p").record
    assert len(gemm["paths"]) == len(conv["paths"])
    for a, b in zip(gemm["paths"], conv["paths"], strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)
    assert gemm["final_trace"] == pytest.approx(conv["final_trace"], rel=1e-4)
    # ...and ran traced: the untraced fallback computes the same but is no faster (a module
    # left in training mode once made every freeze fail, silently)
    fast = _TRACED[planners[0].policy.denoiser][(12, "gemm")]
    assert isinstance(fast.body, torch.jit.ScriptModule)
