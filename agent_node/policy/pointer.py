"""IntentMAIPP's network: an attention encoder over the roadmap and a pointer decoder that
chooses the next neighbour node, one hop at a time (REFERENCE.md, "Expert: IntentMAIPP").

    node feats (N,5) --Linear--> d  \
                                      +--> L pre-norm self-attention layers (full) --> H (N,d)
    Laplacian (N,32) --Linear--> d  /                                    g = mean(H)
    per hop, at the current node c with remaining budget r:
        E_j = Linear([H_j, (r - dist(c, j)) / 10, mu_th])      for c and its k neighbours
        h   = LSTMCell([g, E_c], h)                             over the agent's decisions
        q   = Linear([E_c, h]);  q += cross-attention(q -> E of the k neighbours)
        logit_j = 10 tanh(<W_q q, W_k E_j> / sqrt(d))           masked: unreachable, c itself
        value   = MLP(q)                                        (at the decision's first hop)

The budget feature depends on the hop, the encoder does not: the encoder runs once a
decision and the hops of all sampled paths only re-project the k + 1 nodes they look at.
Pure torch; nothing here imports the bus. The `RoadmapTables` are numpy, built once an
episode, and shared by the planner and the trainer so both see the same distances.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
from torch import Tensor, nn

from .encoder import MultiHeadAttention, SelfAttentionLayer

NEG = -1e9  # masked logits: exp underflows to exactly 0 in float32
LIMITS = {"embed_dim": 1024, "n_heads": 32, "n_layers": 16, "ff_dim": 8192, "hops": 32,
          "pos_enc_dim": 256, "node_features": 16}


@dataclass(frozen=True)
class PointerConfig:
    node_features: int = 5  # rel. x, rel. y, GP mean, GP std, fused intent
    pos_enc_dim: int = 32
    embed_dim: int = 128
    n_heads: int = 8
    n_layers: int = 3
    ff_dim: int = 512
    logit_clip: float = 10.0
    hops: int = 5  # hops of a sampled path
    budget_scale: float = 10.0  # budget feature = (remaining - distance) / budget_scale

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "int":
                if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                    raise ValueError(f"invalid PointerConfig: {f.name} must be a positive int, "
                                     f"got {v!r}")
                if v > LIMITS.get(f.name, v):
                    raise ValueError(f"invalid PointerConfig: {f.name} {v} is over its limit "
                                     f"{LIMITS[f.name]}")
            elif not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"invalid PointerConfig: {f.name} must be a positive number, "
                                 f"got {v!r}")
        if self.embed_dim % self.n_heads:
            raise ValueError(f"invalid PointerConfig: embed_dim {self.embed_dim} not divisible "
                             f"by n_heads {self.n_heads}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PointerConfig:
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"invalid PointerConfig: unknown keys {unknown}")
        return cls(**d)

    @classmethod
    def reference(cls) -> PointerConfig:
        """The paper's sizes: embedding 128, 3 layers x 8 heads, feed-forward 512."""
        return cls()

    @classmethod
    def cpu(cls) -> PointerConfig:
        """What we train on the shared 2-core machine: embedding 32, 2 layers x 2 heads,
        feed-forward 128. The full attention over 201 nodes dominates a PPO minibatch
        (its score matrices grow with batch x heads x 201^2): measured here, forward and
        backward of the encoder on 256 graphs took 6.2 s at 64 x 4 heads, 4.4 s at 64 x 2
        and 2.0 s at 32 x 2 (one thread, loaded machine)."""
        return cls(embed_dim=32, n_heads=2, n_layers=2, ff_dim=128)

    @classmethod
    def tiny(cls) -> PointerConfig:
        """For tests."""
        return cls(embed_dim=16, n_heads=2, n_layers=1, ff_dim=32)


SCALES = {"cpu": PointerConfig.cpu, "reference": PointerConfig.reference,
          "tiny": PointerConfig.tiny}


# --------------------------------------------------------------------------- roadmap tables
@dataclass
class RoadmapTables:
    """Per-episode numpy tables: kNN neighbours (N,k), shortest-path distances over the
    symmetrised roadmap (N,N), node coordinates (N,2)."""

    nodes: np.ndarray
    neighbors: np.ndarray
    dist: np.ndarray

    @classmethod
    def build(cls, nodes: np.ndarray, neighbors: np.ndarray) -> RoadmapTables:
        nodes = np.asarray(nodes, dtype=np.float64)
        nb = np.asarray(neighbors, dtype=np.int64)
        n, k = nb.shape
        rows = np.repeat(np.arange(n), k)
        w = np.linalg.norm(nodes[rows] - nodes[nb.ravel()], axis=1)
        graph = csr_matrix((np.maximum(w, 1e-12), (rows, nb.ravel())), shape=(n, n))
        dist = shortest_path(graph, method="D", directed=False)
        dist = np.where(np.isfinite(dist), dist, 1e6)  # a disconnected node is never in budget
        return cls(nodes, nb, dist.astype(np.float32))


# --------------------------------------------------------------------------- the network
class PointerNet(nn.Module):
    def __init__(self, cfg: PointerConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.embed_dim
        self.node_embed = nn.Linear(cfg.node_features, d)
        self.pos_embed = nn.Linear(cfg.pos_enc_dim, d)
        self.layers = nn.ModuleList(SelfAttentionLayer(d, cfg.n_heads, cfg.ff_dim)
                                    for _ in range(cfg.n_layers))
        self.norm = nn.LayerNorm(d)
        self.budget_proj = nn.Linear(d + 2, d)  # [H_j, budget feature, mu_th] -> d
        self.lstm = nn.LSTMCell(2 * d, d)
        self.query = nn.Linear(2 * d, d)
        self.cross = MultiHeadAttention(d, cfg.n_heads)
        self.cross_norm = nn.LayerNorm(d)
        self.ptr_q = nn.Linear(d, d, bias=False)
        self.ptr_k = nn.Linear(d, d, bias=False)
        self.value_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 1))

    def encode(self, node_feats: Tensor, pos_enc: Tensor) -> tuple[Tensor, Tensor]:
        """(B,N,5), (B,N,32) -> node embeddings H (B,N,d) and graph summary g (B,d)."""
        x = self.node_embed(node_feats) + self.pos_embed(pos_enc)
        for layer in self.layers:
            x = layer(x)
        h = self.norm(x)
        return h, h.mean(dim=1)

    def step(self, H: Tensor, g: Tensor, dist: Tensor, neighbors: Tensor, ep: Tensor,
             current: Tensor, remaining: Tensor, mu_th: float, state: tuple[Tensor, Tensor],
             force: bool = False):
        """One hop for R rows. H (R,N,d), g (R,d); dist (E,N,N) and neighbors (E,N,k) long
        are the episodes' tables, ep (R,) each row's episode; current (R,) long, remaining
        (R,), state ((R,d), (R,d)). force: a row whose every neighbour is out of budget
        takes the nearest one (a certain move, log-probability 0).

        Returns logits (R,k) with masked entries at NEG, valid (R,k), value (R,), state.
        """
        R = H.shape[0]
        rows = torch.arange(R, device=H.device)
        nb = neighbors[ep, current]  # (R, k)
        idx = torch.cat([current[:, None], nb], dim=1)  # (R, k+1): c first
        d_c = dist[ep[:, None], current[:, None], idx]  # (R, k+1) distances from c
        left = remaining[:, None] - d_c
        feat = torch.cat([H[rows[:, None], idx], (left / self.cfg.budget_scale)[..., None],
                          torch.full_like(left, mu_th)[..., None]], dim=-1)
        E = self.budget_proj(feat)  # (R, k+1, d)
        E_c, E_nb = E[:, 0], E[:, 1:]
        h, c = self.lstm(torch.cat([g, E_c], dim=-1), state)
        other = nb != current[:, None]
        valid = (left[:, 1:] > 0) & other
        if force:
            nearest = torch.zeros_like(valid)
            nearest[rows, torch.where(other, d_c[:, 1:], torch.inf).argmin(dim=1)] = True
            valid = torch.where(valid.any(dim=1, keepdim=True), valid, nearest)
        attend = valid | ~valid.any(dim=1, keepdim=True)  # an all-masked row: no NaN, unused
        q = self.query(torch.cat([E_c, h], dim=-1))[:, None]  # (R, 1, d)
        q = (q + self.cross(self.cross_norm(q), E_nb, attend[:, None, :])).squeeze(1)
        score = (self.ptr_q(q)[:, None] * self.ptr_k(E_nb)).sum(-1) / math.sqrt(q.shape[-1])
        logits = (self.cfg.logit_clip * torch.tanh(score)).masked_fill(~valid, NEG)
        return logits, valid, self.value_head(q).squeeze(-1), (h, c)


def init_state(net: PointerNet, rows: int, device=None) -> tuple[Tensor, Tensor]:
    z = torch.zeros(rows, net.cfg.embed_dim, device=device)
    return z, z.clone()


@dataclass
class Walk:
    paths: Tensor  # (R, hops) node ids, -1 past a path's end
    logp: Tensor  # (R,) log-probability of the path, summed over its hops
    hop_logp: Tensor  # (R, hops) each hop's log-probability (0 past the end)
    value: Tensor  # (R,) the value at the first hop (the decision's state)
    state: tuple[Tensor, Tensor]  # LSTM state after the first hop: the agent's memory
    entropy: Tensor  # (R,) pointer entropies summed over the path's hops


def walk(net: PointerNet, H: Tensor, g: Tensor, dist: Tensor, neighbors: Tensor, ep: Tensor,
         current: Tensor, remaining: Tensor, mu_th: float, state: tuple[Tensor, Tensor],
         paths: Tensor | None = None, generator: torch.Generator | None = None) -> Walk:
    """Up to cfg.hops hops from `current`: sampled from the pointer (multinomial), or, with
    `paths` (R,hops), the log-probability of those recorded paths (what the trainer
    recomputes). A path ends when no neighbour is within budget (the first hop is forced
    to the nearest then) or where `paths` has a -1."""
    R, hops = H.shape[0], net.cfg.hops if paths is None else paths.shape[1]
    rows = torch.arange(R, device=H.device)
    alive = torch.ones(R, dtype=torch.bool, device=H.device)
    out = torch.full((R, hops), -1, dtype=torch.long, device=H.device)
    hop_logp = torch.zeros(R, hops, device=H.device)
    ent = torch.zeros(R, device=H.device)
    cur, rem = current.clone(), remaining.clone()
    value = first = None
    for t in range(hops):
        if paths is not None:
            alive = alive & (paths[:, t] >= 0)
        if t > 0 and not bool(alive.any()):
            break
        logits, valid, v, state = net.step(H, g, dist, neighbors, ep, cur, rem, mu_th, state,
                                           force=t == 0)
        if t == 0:
            value, first = v, state
        alive = alive & valid.any(dim=1)
        lsm = torch.log_softmax(logits, dim=-1)
        nb = neighbors[ep, cur]
        if paths is None:
            col = torch.multinomial(lsm.exp(), 1, generator=generator).squeeze(1)
        else:  # the recorded node's column (argmax of an all-False row: 0, then unused)
            col = ((nb == paths[:, t, None]) & valid).float().argmax(dim=1)
        zero = torch.zeros_like(ent)
        hop_logp[:, t] = torch.where(alive, lsm[rows, col], zero)
        ent = ent + torch.where(alive, -(lsm.exp() * lsm.masked_fill(~valid, 0)).sum(-1), zero)
        nxt = nb[rows, col]
        rem = torch.where(alive, rem - dist[ep, cur, nxt], rem)
        out[:, t] = torch.where(alive, nxt, torch.full_like(nxt, -1))
        cur = torch.where(alive, nxt, cur)
    return Walk(out, hop_logp.sum(dim=1), hop_logp, value, first, ent)
