"""The samplers as objects: one name picks one, a checkpoint's planning settings pick the
same one, and a setting that does not fit a sampler is refused with its reason."""

import pytest
import torch

from agent_node.policy.config import PolicyConfig
from agent_node.policy.ddpm import DDPM
from agent_node.policy.planning import PlanningConfig
from agent_node.policy.samplers import (
    DDIMSampler,
    DDPMSampler,
    DirectSampler,
    from_planning,
    make_sampler,
)
from agent_node.policy.unet import ConditionalUnet1D

CFG = PolicyConfig.tiny()  # 6 denoising steps, the last 3 fine-tuned


def tiny():
    torch.manual_seed(0)
    ddpm = DDPM.from_config(CFG)
    unet = ConditionalUnet1D(2, 16, 8, channels=(8, 16), n_groups=4, step_embed_dim=8).eval()
    return ddpm, unet, torch.randn(2, 16)


def test_each_name_is_one_sampler_with_its_chain():
    ddpm = DDPM.from_config(CFG)
    assert isinstance(make_sampler(ddpm, "ddpm"), DDPMSampler)
    ddim = make_sampler(ddpm, "ddim", steps=3, eta=0.5)
    assert isinstance(ddim, DDIMSampler) and ddim.eta == 0.5
    assert ddim.chain_steps() == ([5, 2, 0], [2, 0, -1]) and ddim.ft_count() == 2
    assert make_sampler(ddpm, "ddpm").chain_steps() == ([5, 4, 3, 2, 1, 0], [4, 3, 2, 1, 0, -1])
    assert make_sampler(ddpm, "ddpm").ft_count() == 3
    assert isinstance(make_sampler(ddpm, "direct"), DirectSampler)


@pytest.mark.parametrize("name, steps, why", [
    ("ddim2", None, "unknown sampler 'ddim2'"),
    ("ddpm", 3, "sampler 'ddpm' runs all 6 steps"),
    ("ddim", 7, r"DDIM steps must be in \[1, 6\]"),
    ("direct", 2, "sampler 'direct' makes one network call"),
])
def test_a_sampler_that_cannot_be_is_refused(name, steps, why):
    with pytest.raises(ValueError, match=why):
        make_sampler(DDPM.from_config(CFG), name, steps)


def test_direct_has_no_chain_to_fine_tune():
    with pytest.raises(ValueError, match="no chain to fine-tune"):
        make_sampler(DDPM.from_config(CFG), "direct").ft_count()


def test_planning_settings_pick_the_sampler_the_wrapper_runs():
    """from_planning(planning) draws what DDPM.sample(sampler=..., steps=..., eta=...) does,
    bit for bit; eta= overrides the settings' noise scale (DPPO explores with its own)."""
    ddpm, unet, cond = tiny()
    plan = PlanningConfig(sampler="ddim", steps=3, eta=0.3)
    a = from_planning(plan, ddpm).sample(unet, cond, 4,
                                         generator=torch.Generator().manual_seed(1))
    b = ddpm.sample(unet, cond, 4, generator=torch.Generator().manual_seed(1),
                    sampler="ddim", steps=3, eta=0.3)
    assert torch.equal(a.x0, b.x0) and torch.equal(a.ks, b.ks)
    assert from_planning(plan, ddpm, eta=1.0).eta == 1.0
    assert ddpm.sampler_for(plan).chain_steps() == ([5, 2, 0], [2, 0, -1])
