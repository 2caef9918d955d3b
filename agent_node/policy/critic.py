"""DPPO value function: its own observation encoder, then a three-layer MLP to V(s)."""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor, nn

from .config import PolicyConfig
from .encoder import EncoderInput, ObservationEncoder


class Critic(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        h = cfg.critic_hidden
        # A separate encoder: value targets must not pull on the actor's features.
        self.encoder = ObservationEncoder(cfg)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.cond_dim, h), nn.Mish(), nn.Linear(h, h), nn.Mish(), nn.Linear(h, 1)
        )

    def forward(self, obs: EncoderInput | Mapping[str, Tensor]) -> Tensor:
        """-> values (B,)."""
        return self.mlp(self.encoder(obs)).squeeze(-1)
