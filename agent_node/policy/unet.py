"""Conditional 1-D U-Net denoiser over the action sequence (Chi et al., Diffusion Policy).

    x_k (B, T, A), step k (B,), condition (B, C)  ->  predicted noise eps (B, T, A)

Convolutions run over time with the action dimensions as channels. Every residual block
is modulated by FiLM (per-channel scale and bias) computed from
concat(step embedding, condition), so both the noise level and the observation steer
every resolution. Each down level halves the horizon (8 -> 4 for two levels) and the up
path mirrors it with skip connections, hence horizon % 2**(levels-1) == 0.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .config import PolicyConfig


class SinusoidalStepEmbedding(nn.Module):
    """Transformer-style sin/cos features of the (integer) denoising step."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, k: Tensor) -> Tensor:
        half = self.dim // 2
        freqs = torch.exp(
            -math.log(10000.0) * torch.arange(half, device=k.device, dtype=torch.float32)
            / max(half - 1, 1)
        )
        angles = k.float()[:, None] * freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int):
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; FiLM from the condition between them; 1x1 conv on the skip."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel_size, n_groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        h = self.block1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)  # (B, c_out, 1) each
        h = self.block2(scale * h + bias)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        horizon: int,
        channels: tuple[int, ...] = (64, 128),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 64,
    ):
        super().__init__()
        levels = len(channels)
        if levels < 1:
            raise ValueError("ConditionalUnet1D needs at least one channel level")
        if horizon % (2 ** (levels - 1)) != 0:
            raise ValueError(
                f"horizon {horizon} is not divisible by 2**(levels-1) = {2 ** (levels - 1)} "
                f"for channels {tuple(channels)}: each down level halves the sequence"
            )
        bad = [c for c in channels if c % n_groups]
        if bad:
            raise ValueError(f"channels {bad} not divisible by n_groups={n_groups}")
        self.action_dim, self.cond_dim, self.horizon = action_dim, cond_dim, horizon

        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        film_dim = step_embed_dim + cond_dim

        def res(c_in: int, c_out: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(c_in, c_out, film_dim, kernel_size, n_groups)

        dims = [action_dim, *channels]
        pairs = list(zip(dims[:-1], dims[1:], strict=True))
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([
                res(c_in, c_out),
                res(c_out, c_out),
                nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1),
            ]))
        self.mid = nn.ModuleList([res(channels[-1], channels[-1]), res(channels[-1], channels[-1])])
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(pairs[1:]):
            # input: upsampled features (c_out) concatenated with the skip (c_out)
            self.up.append(nn.ModuleList([
                res(2 * c_out, c_in),
                res(c_in, c_in),
                nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1),
            ]))
        self.final = nn.Sequential(
            Conv1dBlock(channels[0], channels[0], kernel_size, n_groups),
            nn.Conv1d(channels[0], action_dim, 1),
        )

    @classmethod
    def from_config(cls, cfg: PolicyConfig) -> ConditionalUnet1D:
        return cls(
            action_dim=cfg.action_dim,
            cond_dim=cfg.cond_dim,
            horizon=cfg.horizon,
            channels=cfg.unet_channels,
            kernel_size=cfg.kernel_size,
            n_groups=cfg.n_groups,
            step_embed_dim=cfg.step_embed_dim,
        )

    def forward(self, x: Tensor, k: Tensor | int, cond: Tensor) -> Tensor:
        """x (B, T, A) noisy actions, k int or (B,) step indices, cond (B, C) -> eps (B, T, A)."""
        if x.dim() != 3 or x.shape[1:] != (self.horizon, self.action_dim):
            raise ValueError(
                f"expected x of shape (B, {self.horizon}, {self.action_dim}), got {tuple(x.shape)}"
            )
        B = x.shape[0]
        if cond.shape != (B, self.cond_dim):
            raise ValueError(
                f"expected cond of shape ({B}, {self.cond_dim}), got {tuple(cond.shape)}"
            )
        k = torch.as_tensor(k, device=x.device)
        k = k.expand(B) if k.dim() == 0 else k
        if k.shape != (B,):
            raise ValueError(f"expected step k as an int or shape ({B},), got {tuple(k.shape)}")

        film = torch.cat([self.step_encoder(k), cond], dim=-1)
        h = x.transpose(1, 2)  # (B, A, T): actions as channels, convolve over time
        skips = []
        for res1, res2, downsample in self.down:
            h = res2(res1(h, film), film)
            skips.append(h)
            h = downsample(h)
        for block in self.mid:
            h = block(h, film)
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = upsample(res2(res1(h, film), film))
        return self.final(h).transpose(1, 2)
