"""What the diffusion policy sees: roadmap node features, the Laplacian positional
encoding, agent features, over two frames (t-1 and t, oldest first as the encoder expects).

Node features (5): position relative to the agent (2), GP mean, GP standard deviation,
fused intent of the other agents; a policy of 6 node features also sees each node's
interest margin, mean + beta * std - mu_th (positive: of interest, the score's test).
Agent features (4): position (2), remaining budget, mu_th. The positional encoding is
computed once per roadmap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent_node.core.intent import fuse_intents
from agent_node.core.planner import Observation
from belief_service.core.field import Roadmap

NODE_FEATURES, AGENT_FEATURES, POS_ENC_DIM = 5, 4, 32
WITH_INTEREST = NODE_FEATURES + 1  # node features of a policy that sees the interest margin


def margin_beta(node_features: int, beta: float) -> float | None:
    """What build_frame takes as `beta` for a policy of `node_features`: the scenario's
    beta if it sees the interest margin, else None (5 features)."""
    return beta if node_features == WITH_INTEREST else None


def interest_margin(mean: np.ndarray, std: np.ndarray, mu_th: float | np.ndarray,
                    beta: float) -> np.ndarray:
    """mean + beta * std - mu_th: where the interest test passes (> 0) and by how much."""
    return mean + beta * std - mu_th


def laplacian_encoding(roadmap: Roadmap, dim: int = POS_ENC_DIM) -> np.ndarray:
    """The `dim` eigenvectors of the symmetric normalised Laplacian after the trivial one.

    The kNN graph is directed; symmetrising it gives a real spectrum. Signs are arbitrary
    (training flips them at random).
    """
    n = len(roadmap.nodes)
    A = np.zeros((n, n))
    rows = np.repeat(np.arange(n), roadmap.neighbors.shape[1])
    A[rows, roadmap.neighbors.ravel()] = 1.0
    A = np.maximum(A, A.T)
    d = A.sum(axis=1)
    dinv = 1.0 / np.sqrt(np.maximum(d, 1e-12))
    L = np.eye(n) - dinv[:, None] * A * dinv[None, :]
    _, vecs = np.linalg.eigh(L)
    enc = vecs[:, 1:dim + 1]
    if enc.shape[1] < dim:  # tiny roadmaps (tests): pad with zeros
        enc = np.pad(enc, ((0, 0), (0, dim - enc.shape[1])))
    return enc.astype(np.float32)


@dataclass
class Frame:
    node_feats: np.ndarray  # (N, 5) float32
    agent_feats: np.ndarray  # (4,) float32


def build_frame(obs: Observation, roadmap: Roadmap, mu_th: float,
                beta: float | None = None) -> Frame:
    """The frame; with `beta`, the interest margin as a sixth node feature."""
    mean, var = obs.belief.predict(roadmap.nodes)
    fused = fuse_intents(roadmap.nodes, obs.peers.values())
    std = np.sqrt(var)
    cols = [roadmap.nodes - obs.position, mean, std, fused]
    if beta is not None:
        cols.append(interest_margin(mean, std, mu_th, beta))
    node = np.column_stack(cols)
    agent = np.array([obs.position[0], obs.position[1], obs.remaining, mu_th])
    return Frame(node.astype(np.float32), agent.astype(np.float32))


def blind_frame(frame: Frame, what: str, budget: float) -> Frame:
    """The frame with one input hidden (planning `blind`, an ablation): "mean" and "std"
    keep the feature's average over the nodes and lose where it varies; "budget" reads half
    the scenario's budget; "position" puts the agent at the map's centre."""
    node, agent = frame.node_feats.copy(), frame.agent_feats.copy()
    if what in ("mean", "std"):
        for col in (2 if what == "mean" else 3, *range(NODE_FEATURES, node.shape[1])):
            node[:, col] = node[:, col].mean()  # and the interest margin made of it
    elif what == "budget":
        agent[2] = budget / 2
    elif what == "position":
        agent[:2] = 0.5
    elif what not in ("none", "previous"):  # "previous" is the encoder's frame t-1
        raise ValueError(f"unknown input to hide {what!r}")
    return Frame(node, agent)


class ObservationBuilder:
    """Keeps frame t-1 for one agent; the first frame is duplicated at the start."""

    def __init__(self, roadmap: Roadmap, mu_th: float, beta: float | None = None):
        self.roadmap = roadmap
        self.mu_th, self.beta = mu_th, beta  # beta: the interest margin too (build_frame)
        self.pos_enc = laplacian_encoding(roadmap)
        self.previous: Frame | None = None

    def __call__(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """(node_feats (2, N, 5 or 6), agent_feats (2, 4)), oldest first: t-1, then t."""
        now = build_frame(obs, self.roadmap, self.mu_th, self.beta)
        before = self.previous or now
        self.previous = now
        return (np.stack([before.node_feats, now.node_feats]),
                np.stack([before.agent_feats, now.agent_feats]))


def future_deltas(path: np.ndarray, start_index: int, horizon: int = 8,
                  step: float = 0.1) -> tuple[np.ndarray, int]:
    """The next `horizon` executed deltas from path[start_index], resampled every `step`
    of arc length; past the end of the path the last delta repeats (as Diffusion Policy
    pads). Returns (deltas (horizon, 2), how many are real)."""
    pts = np.asarray(path, dtype=float)[start_index:]
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    real = int(np.floor(cum[-1] / step + 1e-9))
    at = step * np.arange(1, min(real, horizon) + 1)
    idx = np.clip(np.searchsorted(cum, at - 1e-12, side="left"), 1, len(cum) - 1)
    frac = (at - cum[idx - 1]) / np.maximum(cum[idx] - cum[idx - 1], 1e-12)
    way = pts[idx - 1] + frac[:, None] * (pts[idx] - pts[idx - 1])
    way = np.vstack([pts[:1], way])
    deltas = np.diff(way, axis=0)
    if len(deltas) == 0:
        deltas = np.zeros((1, 2))
    if len(deltas) < horizon:
        deltas = np.vstack([deltas, np.repeat(deltas[-1:], horizon - len(deltas), axis=0)])
    return deltas[:horizon], min(real, horizon)
