"""Graph attention encoder: roadmap observation -> condition vector for the denoiser.

Per frame (one observation of one agent):

    node feats (N,5) --Linear--> d  \
                                      +--> n x pre-norm self-attention layers --> h (N,d)
    pos. enc. (N,32) --Linear--> d  /
    agent feats (4)  --Linear--> q (1,d);  cross-attention(q, h, h) --> (d,)

`ObservationEncoder` applies the same `GraphEncoder` to each of the `frames` frames and
concatenates the outputs: condition (B, frames * d).

Input contract (`EncoderInput`, all float32 except `neighbors`):
    node_feats  (B, F, N, 5)  per frame: rel. x, rel. y, GP mean, GP std, fused intent
    pos_enc     (N, 32) or (B, N, 32)  Laplacian eigenvectors, shared by the F frames
    agent_feats (B, F, 4)  per frame: x, y, remaining budget, mu_th
    neighbors   (N, k) or (B, N, k) long, optional; -1 entries are padding.
                Needed when config.attention == "neighbors"; ignored for "full".
Frames are ordered oldest first: index F-1 is the current observation t.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import PolicyConfig


@dataclass
class EncoderInput:
    node_feats: Tensor
    pos_enc: Tensor
    agent_feats: Tensor
    neighbors: Tensor | None = None

    @classmethod
    def coerce(cls, obs: EncoderInput | Mapping[str, Tensor]) -> EncoderInput:
        return obs if isinstance(obs, EncoderInput) else cls(**obs)

    @property
    def batch_size(self) -> int:
        return self.node_feats.shape[0]

    def to(self, device: torch.device | str) -> EncoderInput:
        nb = None if self.neighbors is None else self.neighbors.to(device)
        return EncoderInput(
            self.node_feats.to(device), self.pos_enc.to(device), self.agent_feats.to(device), nb
        )


def neighbor_mask(neighbors: Tensor, n_nodes: int) -> Tensor:
    """Neighbour index array (..., N, k) -> bool mask (..., N, N), True = may attend.

    Row i allows node i itself and every listed neighbour; negative entries are padding.
    The kNN graph is directed: node i attends to its own k nearest nodes.
    """
    if neighbors.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"neighbors must be an integer tensor, got {neighbors.dtype}")
    if neighbors.shape[-2] != n_nodes:
        raise ValueError(f"neighbors has {neighbors.shape[-2]} rows, expected {n_nodes} nodes")
    if neighbors.numel() and int(neighbors.max()) >= n_nodes:
        raise ValueError(f"neighbor index {int(neighbors.max())} out of range for {n_nodes} nodes")
    idx = neighbors.long()
    idx = torch.where(idx < 0, torch.full_like(idx, n_nodes), idx)  # padding -> spare column
    allowed = torch.zeros(*idx.shape[:-1], n_nodes + 1, dtype=torch.bool, device=idx.device)
    allowed.scatter_(-1, idx, True)
    allowed = allowed[..., :n_nodes]
    return allowed | torch.eye(n_nodes, dtype=torch.bool, device=idx.device)


class MultiHeadAttention(nn.Module):
    """Plain multi-head attention; `allowed` is a bool mask, True = may attend."""

    def __init__(self, d: int, n_heads: int):
        super().__init__()
        self.n_heads = n_heads
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)

    def forward(self, q: Tensor, kv: Tensor, allowed: Tensor | None = None) -> Tensor:
        B, Lq, d = q.shape
        h = self.n_heads

        def heads(x: Tensor) -> Tensor:  # (B, L, d) -> (B, h, L, d/h)
            return x.view(B, x.shape[1], h, d // h).transpose(1, 2)

        k, v = self.kv(kv).chunk(2, dim=-1)
        if allowed is not None and allowed.dim() == 3:
            allowed = allowed.unsqueeze(1)  # (B, 1, Lq, Lk): same mask for every head
        y = F.scaled_dot_product_attention(heads(self.q(q)), heads(k), heads(v), attn_mask=allowed)
        return self.out(y.transpose(1, 2).reshape(B, Lq, d))


class FeedForward(nn.Sequential):
    def __init__(self, d: int, ff: int):
        super().__init__(nn.Linear(d, ff), nn.ReLU(), nn.Linear(ff, d))


class SelfAttentionLayer(nn.Module):
    """Pre-norm transformer encoder layer (norm -> attention -> residual, norm -> FF)."""

    def __init__(self, d: int, n_heads: int, ff: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(d)
        self.attn = MultiHeadAttention(d, n_heads)
        self.norm2 = nn.LayerNorm(d)
        self.ff = FeedForward(d, ff)

    def forward(self, x: Tensor, allowed: Tensor | None = None) -> Tensor:
        y = self.norm1(x)
        x = x + self.attn(y, y, allowed)
        return x + self.ff(self.norm2(x))


class CrossAttentionLayer(nn.Module):
    """The agent's embedding queries the node embeddings: where on the roadmap to look."""

    def __init__(self, d: int, n_heads: int, ff: int):
        super().__init__()
        self.norm_q = nn.LayerNorm(d)
        self.norm_kv = nn.LayerNorm(d)
        self.attn = MultiHeadAttention(d, n_heads)
        self.norm2 = nn.LayerNorm(d)
        self.ff = FeedForward(d, ff)

    def forward(self, q: Tensor, nodes: Tensor) -> Tensor:
        x = q + self.attn(self.norm_q(q), self.norm_kv(nodes))
        return x + self.ff(self.norm2(x))


class GraphEncoder(nn.Module):
    """One frame: (B,N,5) nodes, (B|1,N,32) pos. enc., (B,4) agent -> (B,d)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        d = cfg.embed_dim
        self.node_embed = nn.Linear(cfg.node_features, d)
        self.pos_embed = nn.Linear(cfg.pos_enc_dim, d)
        self.agent_embed = nn.Linear(cfg.agent_features, d)
        self.layers = nn.ModuleList(
            SelfAttentionLayer(d, cfg.n_heads, cfg.ff_dim) for _ in range(cfg.n_layers)
        )
        self.cross = CrossAttentionLayer(d, cfg.n_heads, cfg.ff_dim)

    def forward(
        self,
        node_feats: Tensor,
        pos_enc: Tensor,
        agent_feats: Tensor,
        allowed: Tensor | None = None,
    ) -> Tensor:
        """`pos_enc` (N,32) or (B,N,32); `allowed` None (full), (N,N) or (B,N,N) bool."""
        x = self.node_embed(node_feats) + self.pos_embed(pos_enc)
        for layer in self.layers:
            x = layer(x, allowed)
        q = self.agent_embed(agent_feats).unsqueeze(1)  # (B, 1, d)
        return self.cross(q, x).squeeze(1)


class ObservationEncoder(nn.Module):
    """`frames` observations through one shared GraphEncoder -> condition (B, frames*d).

    The embedding of a frame depends on that frame alone, so a caller may cache frame t's
    embedding (`graph(...)`) and reuse it as frame t-1 at the next decision.
    """

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        self.graph = GraphEncoder(cfg)

    def attention_mask(self, obs: EncoderInput) -> Tensor | None:
        """The (N,N) or (B,N,N) bool mask the config asks for; None for full attention."""
        if self.cfg.attention == "full":
            return None
        if obs.neighbors is None:
            raise ValueError('attention="neighbors" needs EncoderInput.neighbors (N, k)')
        return neighbor_mask(obs.neighbors, obs.node_feats.shape[2])

    def check(self, obs: EncoderInput) -> None:
        c = self.cfg
        nf, pe, af = obs.node_feats, obs.pos_enc, obs.agent_feats
        if nf.dim() != 4 or nf.shape[1] != c.frames or nf.shape[3] != c.node_features:
            raise ValueError(
                f"node_feats must be (B, {c.frames}, N, {c.node_features}), got {tuple(nf.shape)}"
            )
        B, _, N, _ = nf.shape
        if pe.shape[-2:] != (N, c.pos_enc_dim) or pe.dim() not in (2, 3) or (
            pe.dim() == 3 and pe.shape[0] != B
        ):
            raise ValueError(
                f"pos_enc must be ({N}, {c.pos_enc_dim}) or ({B}, {N}, {c.pos_enc_dim}), "
                f"got {tuple(pe.shape)}"
            )
        if af.shape != (B, c.frames, c.agent_features):
            raise ValueError(
                f"agent_feats must be ({B}, {c.frames}, {c.agent_features}), got {tuple(af.shape)}"
            )
        nb = obs.neighbors
        if nb is not None and (nb.dim() not in (2, 3) or (nb.dim() == 3 and nb.shape[0] != B)):
            raise ValueError(f"neighbors must be (N, k) or ({B}, N, k), got {tuple(nb.shape)}")

    def forward(self, obs: EncoderInput | Mapping[str, Tensor]) -> Tensor:
        obs = EncoderInput.coerce(obs)
        self.check(obs)
        B, Fr, N, _ = obs.node_feats.shape
        allowed = self.attention_mask(obs)
        pos = obs.pos_enc
        # Fold frames into the batch: row b*F + f is frame f of sample b.
        if pos.dim() == 3:
            pos = pos.repeat_interleave(Fr, dim=0)
        if allowed is not None and allowed.dim() == 3:
            allowed = allowed.repeat_interleave(Fr, dim=0)
        z = self.graph(
            obs.node_feats.reshape(B * Fr, N, -1),
            pos,
            obs.agent_feats.reshape(B * Fr, -1),
            allowed,
        )
        return z.reshape(B, Fr * self.cfg.embed_dim)
