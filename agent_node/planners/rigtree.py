"""RIG-tree with sequential greedy assignment: the paper's expert.

Grow an RRT from the agent (step 0.1, 400 nodes), take the root paths of cost in
(0.3, 0.4] as candidates, score each by the predicted covariance trace after virtual
measurements at its nodes, on top of virtual measurements along the peers' not-yet-
executed plans, and execute the first 0.2 of the best. With fixed 0.1 steps a cost of
0.3 sits on the boundary only through rounding: we compare with a 1e-9 tolerance and
exclude it, so every candidate has exactly four nodes.
"""

from __future__ import annotations

import time

import numpy as np

from agent_node.core.intent import fit_intent
from agent_node.core.planner import BasePlanner, Observation, Plan, peer_virtual_points
from belief_service.core.field import planner_rng
from belief_service.core.metric import (
    VirtualValue,
    predicted_trace_naive,
    predicted_traces,
    with_virtual,
)
from belief_service.core.scenario import Scenario

TOL = 1e-9


def grow_tree(root: np.ndarray, rng: np.random.Generator, n_nodes: int = 400,
              step: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RRT in the unit square: (nodes, parent index, depth). Steps leaving it are dropped.

    Samples are drawn in blocks to keep the random calls out of the loop; the nearest-node
    search is a numpy reduction over the nodes so far, exactly the sequential RRT.
    """
    nodes = np.empty((n_nodes, 2))
    parent = np.full(n_nodes, -1, dtype=np.int64)
    depth = np.zeros(n_nodes, dtype=np.int64)
    nodes[0] = root
    n = 1
    while n < n_nodes:
        for s in rng.uniform(0.0, 1.0, size=(2 * n_nodes, 2)):
            d = nodes[:n] - s
            dist2 = np.einsum("ij,ij->i", d, d)
            j = int(dist2.argmin())
            dj = np.sqrt(dist2[j])
            if dj < 1e-12:
                continue
            new = nodes[j] - d[j] * (step / dj)
            if new[0] < 0.0 or new[0] > 1.0 or new[1] < 0.0 or new[1] > 1.0:
                continue
            nodes[n], parent[n], depth[n] = new, j, depth[j] + 1
            n += 1
            if n == n_nodes:
                break
    return nodes, parent, depth


def root_paths(nodes: np.ndarray, parent: np.ndarray, leaves: np.ndarray, length: int):
    """(C, length, 2) node coordinates from the root's child to each leaf."""
    idx = np.empty((len(leaves), length), dtype=np.int64)
    cur = leaves.copy()
    for t in range(length - 1, -1, -1):
        idx[:, t] = cur
        cur = parent[cur]
    return nodes[idx]


class RigTreePlanner(BasePlanner):
    """RIG-tree + SGA. virtual='zero' is the paper's code; 'mean' is rigtree-pm."""

    def __init__(self, name: str = "rigtree", virtual: VirtualValue = "zero",
                 naive: bool = False, n_nodes: int = 400, step: float = 0.1,
                 cost_range: tuple[float, float] = (0.3, 0.4), execute: float = 0.2):
        self.name, self.virtual, self.naive = name, virtual, naive
        self.n_nodes, self.step, self.cost_range, self.execute = n_nodes, step, cost_range, execute
        self.scenario = Scenario()  # the episode's and its own stream, from reset
        self.rng = planner_rng(0, 0)

    def reset(self, scenario: Scenario, seed: int, agent_id: int) -> None:
        self.scenario = scenario
        self.rng = planner_rng(seed, agent_id)

    def candidates(self, position: np.ndarray) -> np.ndarray:
        nodes, parent, depth = grow_tree(position, self.rng, self.n_nodes, self.step)
        cost = depth * self.step
        lo, hi = self.cost_range
        leaves = np.flatnonzero((cost > lo + TOL) & (cost <= hi + TOL))
        length = int(round(hi / self.step))
        if len(leaves) == 0:  # a tree that never got that deep: take its deepest paths
            length = int(depth.max())
            leaves = np.flatnonzero(depth == length)
        return root_paths(nodes, parent, leaves, length)

    def plan(self, obs: Observation) -> Plan:
        sc = self.scenario
        t0 = time.perf_counter()
        cands = self.candidates(obs.position)
        t1 = time.perf_counter()
        peers = peer_virtual_points(obs.peers)
        if self.naive:
            traces = self._score_naive(obs, peers, cands)
        else:
            base = with_virtual(obs.belief, peers, self.virtual)
            traces = predicted_traces(base, cands, sc.mu_th, sc.beta, self.virtual)
        t2 = time.perf_counter()
        best = int(np.argmin(traces))
        path = cands[best]
        return Plan(
            path=path,
            execute=self.execute,
            intent=fit_intent(path, distance=obs.distance),
            info={"candidates": len(cands), "best_trace": float(traces[best]),
                  "timings": {"tree": t1 - t0, "score": t2 - t1}},
        )

    def _score_naive(self, obs: Observation, peers: np.ndarray, cands: np.ndarray):
        """A fresh dense GP fit per candidate, as the paper's implementation scores."""
        sc, gp = self.scenario, obs.belief
        X, y = gp.X, gp.y
        if len(peers):
            if self.virtual == "zero":
                pv = np.zeros(len(peers))
            else:
                pv = gp.predict(peers)[0]
            X, y = np.vstack([X, peers]), np.concatenate([y, pv])
        return np.array([
            predicted_trace_naive(X, y, c, gp.grid, sc.length_scale, sc.noise_var,
                                  sc.mu_th, sc.beta, self.virtual)
            for c in cands
        ])
