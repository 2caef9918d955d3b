"""The AID diffusion policy: observation encoder, conditional U-Net denoiser, DDPM sampler
(with the denoising-chain log-probabilities DPPO needs), critic, and safe checkpoints.

Pure torch: nothing here imports the bus.
"""

from .checkpoint import CheckpointError, LoadedPolicy, load_checkpoint, save_checkpoint
from .config import PolicyConfig
from .critic import Critic
from .ddpm import DDPM, SampleResult, cosine_betas, log_prob
from .encoder import EncoderInput, GraphEncoder, ObservationEncoder, neighbor_mask
from .unet import ConditionalUnet1D

__all__ = [
    "DDPM",
    "CheckpointError",
    "ConditionalUnet1D",
    "Critic",
    "EncoderInput",
    "GraphEncoder",
    "LoadedPolicy",
    "ObservationEncoder",
    "PolicyConfig",
    "SampleResult",
    "cosine_betas",
    "load_checkpoint",
    "log_prob",
    "neighbor_mask",
    "save_checkpoint",
]
