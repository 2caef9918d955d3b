"""The AID diffusion policy: observation encoder, conditional U-Net denoiser, samplers
(DDPM, DDIM, one-step; with the denoising-chain log-probabilities DPPO needs), critic, and
safe checkpoints.

Pure torch: nothing here imports the bus. The names below load on first use (PEP 562), so
that importing a torch-free submodule (planning settings, which every planner spec is
checked against) does not load torch: a `greedy` agent process stays ~100 MB smaller.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING

_WHERE = {
    "CheckpointError": "checkpoint", "LoadedPolicy": "checkpoint",
    "load_checkpoint": "checkpoint", "save_checkpoint": "checkpoint",
    "PolicyConfig": "config",
    "Critic": "critic",
    "DDPM": "ddpm", "cosine_betas": "ddpm", "log_prob": "ddpm",
    "SampleResult": "samplers", "Sampler": "samplers", "from_planning": "samplers",
    "make_sampler": "samplers",
    "EncoderInput": "encoder", "GraphEncoder": "encoder", "ObservationEncoder": "encoder",
    "neighbor_mask": "encoder",
    "ConditionalUnet1D": "unet",
}
__all__ = [  # literal, for linters and `from agent_node.policy import *`; = _WHERE's keys
    "DDPM", "CheckpointError", "ConditionalUnet1D", "Critic", "EncoderInput", "GraphEncoder",
    "LoadedPolicy", "ObservationEncoder", "PolicyConfig", "SampleResult", "Sampler",
    "cosine_betas", "from_planning", "load_checkpoint", "log_prob", "make_sampler",
    "neighbor_mask", "save_checkpoint",
]

if TYPE_CHECKING:
    from .checkpoint import CheckpointError, LoadedPolicy, load_checkpoint, save_checkpoint
    from .config import PolicyConfig
    from .critic import Critic
    from .ddpm import DDPM, cosine_betas, log_prob
    from .encoder import EncoderInput, GraphEncoder, ObservationEncoder, neighbor_mask
    from .samplers import Sampler, SampleResult, from_planning, make_sampler
    from .unet import ConditionalUnet1D


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f".{_WHERE[name]}", __name__), name)
    globals()[name] = value  # once: later lookups skip this function
    return value
