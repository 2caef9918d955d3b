"""AID's planner: a diffusion policy that samples whole 8-waypoint paths in one shot.

Per decision: build the two-frame observation, encode it once, denoise 5 candidate delta
sequences (20 DDPM steps), turn them into waypoints clipped to the map and to the remaining
budget, score each by the predicted covariance trace after measuring at its waypoints (on
top of the peers' not-yet-executed plans, as the expert it clones does; the reference code
leaves the peers out here), execute the best one's first T_a = 2 waypoints, and publish an
intent fitted to all 5 x 8 sampled waypoints.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from agent_node.intent import fit_intent
from agent_node.observation import ObservationBuilder
from agent_node.planners.base import Observation, Plan, peer_virtual_points
from agent_node.policy.checkpoint import LoadedPolicy, load_checkpoint
from agent_node.policy.encoder import EncoderInput
from belief_service.metric import VirtualValue, predicted_traces, with_virtual
from belief_service.scenario import Scenario

BUNDLED = {"diffusion": "diffusion", "diffusion-ft": "diffusion-ft"}


def checkpoint_root() -> Path:
    """Where bundled checkpoints live: $AID_CHECKPOINTS, else the repository's checkpoints/."""
    env = os.environ.get("AID_CHECKPOINTS")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "checkpoints"


def resolve_checkpoint(name: str, ckpt: str | None) -> Path:
    return Path(ckpt) if ckpt else checkpoint_root() / BUNDLED[name]


def cut_to_budget(start: np.ndarray, way: np.ndarray, budget: float) -> np.ndarray:
    """(C, T, 2) waypoints -> bool mask of those reachable within the remaining budget."""
    pts = np.concatenate([np.broadcast_to(start, (len(way), 1, 2)), way], axis=1)
    cum = np.cumsum(np.linalg.norm(np.diff(pts, axis=1), axis=-1), axis=1)
    mask = cum <= budget + 1e-9
    mask[:, 0] = True  # the first waypoint is always walked towards (the walk is cut)
    return mask


class DiffusionPlanner:
    needs_roadmap = True

    def __init__(self, policy: LoadedPolicy, name: str = "diffusion", candidates: int = 5,
                 execute_waypoints: int = 2, virtual: VirtualValue = "zero",
                 score_with_peers: bool = True):
        self.policy, self.name = policy, name
        self.candidates, self.execute_waypoints = candidates, execute_waypoints
        self.virtual, self.score_with_peers = virtual, score_with_peers
        self.device = next(policy.denoiser.parameters()).device

    @classmethod
    def from_spec(cls, name: str, ckpt: str | None, device: str = "cpu") -> DiffusionPlanner:
        return cls(load_checkpoint(resolve_checkpoint(name, ckpt), device=device), name)

    @property
    def version(self) -> str:
        return self.policy.version

    def swap(self, policy: LoadedPolicy) -> None:
        """Take a new (already validated) checkpoint; frames restart with the next episode."""
        self.policy = policy
        self.device = next(policy.denoiser.parameters()).device

    def reset(self, scenario: Scenario, seed: int, agent_id: int) -> None:
        self.scenario = scenario
        self.builder: ObservationBuilder | None = None
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(1_000_003 * seed + agent_id)

    def _static(self, obs: Observation) -> None:
        """Per-episode tensors: the roadmap's encoding and neighbours, built once."""
        self.builder = ObservationBuilder(obs.roadmap, self.scenario.mu_th)
        self.pos_enc = torch.from_numpy(self.builder.pos_enc).to(self.device)
        self.neighbors = torch.from_numpy(obs.roadmap.neighbors).to(self.device)

    @torch.inference_mode()
    def sample_paths(self, obs: Observation) -> tuple[np.ndarray, dict]:
        """(C, T, 2) absolute waypoints, clipped to the map, and timings."""
        t0 = time.perf_counter()
        if self.builder is None or self.builder.roadmap is not obs.roadmap:
            self._static(obs)
        nodes, agent = self.builder(obs)
        inp = EncoderInput(torch.from_numpy(nodes)[None].to(self.device), self.pos_enc,
                           torch.from_numpy(agent)[None].to(self.device), self.neighbors)
        t1 = time.perf_counter()
        p = self.policy
        cond = p.encoder(inp)
        ft_cond = p.ft_encoder(inp) if p.ft_encoder is not None else None
        t2 = time.perf_counter()
        out = p.ddpm.sample(p.denoiser, cond, self.candidates, generator=self.generator,
                            ft_model=p.ft_denoiser, ft_cond=ft_cond)
        deltas = (out.x0[0] * p.config.action_scale).double().cpu().numpy()
        t3 = time.perf_counter()
        way = np.clip(obs.position + np.cumsum(deltas, axis=1), 0.0, 1.0)
        return way, {"observation": t1 - t0, "encoder": t2 - t1, "denoise": t3 - t2}

    def plan(self, obs: Observation) -> Plan:
        sc = self.scenario
        way, timings = self.sample_paths(obs)
        t0 = time.perf_counter()
        mask = cut_to_budget(obs.position, way, obs.remaining)
        peers = peer_virtual_points(obs.peers) if self.score_with_peers else np.zeros((0, 2))
        base = with_virtual(obs.belief, peers, self.virtual)
        traces = predicted_traces(base, way, sc.mu_th, sc.beta, self.virtual, mask)
        best = int(np.argmin(traces))
        path = way[best]
        pts = np.vstack([obs.position[None], path])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        execute = float(seg[: self.execute_waypoints].sum())
        timings["score"] = time.perf_counter() - t0
        return Plan(path=path, execute=execute,
                    intent=fit_intent(way.reshape(-1, 2), path, obs.distance),
                    info={"candidates": len(way), "best_trace": float(traces[best]),
                          "timings": timings, "version": self.policy.version})
