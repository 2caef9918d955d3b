"""AID's planner: a diffusion policy that samples whole 8-waypoint paths in one shot.

Per decision: build the two-frame observation, encode it once, denoise C candidate delta
sequences (20 DDPM steps, or S DDIM steps), turn them into waypoints clipped to the map and
to the remaining budget, score each by the predicted covariance trace after measuring at
its waypoints (on top of the peers' not-yet-executed plans, as the expert it clones does;
the reference code leaves the peers out here), execute the best one's first T_a waypoints,
and publish an intent fitted to all C x 8 sampled waypoints. C, T_a, the sampler and the
virtual values of the scoring are the checkpoint's planning settings
(agent_node/policy/planning.py; without the block the paper's: C = 5, T_a = 2, value 0,
DDPM), overridable per spec.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from agent_node.core.intent import fit_intent
from agent_node.core.planner import (
    Observation,
    Plan,
    cut_to_budget,
    handed_back,
    peer_virtual_points,
)
from agent_node.planners.shoot import (
    best_by_source,
    cem_refine,
    cold_walks,
    heading_walk,
    plan_rest,
    refine_sources,
    walks_on,
)
from agent_node.planners.traced import attention_bias, traced_graph, traced_unet
from agent_node.policy.checkpoint import LoadedPolicy, load_checkpoint
from agent_node.policy.encoder import neighbor_mask
from agent_node.policy.observation import (
    blind_frame,
    build_frame,
    laplacian_encoding,
    margin_beta,
)
from belief_service.core.field import planner_rng
from belief_service.core.gp import GP
from belief_service.core.metric import VirtualValue, predicted_traces, with_virtual
from belief_service.core.scenario import Scenario

# torch warns about Intel-GPU TF32 whenever the oneDNN flag is toggled; it does not apply.
warnings.filterwarnings("ignore", message="TF32 acceleration on top of oneDNN")

# the paper's rows: AID cloned from RIG-tree (PT, PT + FT) and from IntentMAIPP (PT, PT + FT);
# `aid` is the project's best learned planner: `aid-search-fast`'s one-call proposer searched
# on with 112 paths a decision; `aid-reward` the same block on that proposer trained through
# the score; `aid-onestep` the one-step student of `aid-ddim` (its 5-step DDIM teacher) and
# `aid-fast` that student with half the candidates (docs/MODEL_CARD.md)
BUNDLED = {name: name for name in ("diffusion", "diffusion-ft", "diffusion-im", "diffusion-im-ft",
                                   "aid", "aid-reward", "aid-onestep", "aid-ddim", "aid-fast",
                                   "aid-search", "aid-search-fast")}
ONEDNN_MIN_BATCH = 8  # candidates from which oneDNN convolutions pay on CPU


def peers_measured(obs: Observation, virtual: VirtualValue) -> GP:
    """The agent's belief after virtual measurements at the peers' planned waypoints: what
    the scoring conditions each candidate on, as a GP the observation can be built from."""
    belief = with_virtual(obs.belief, peer_virtual_points(obs.peers), virtual)
    return belief if isinstance(belief, GP) else belief.gp()


def checkpoint_root() -> Path:
    """Where bundled checkpoints live: $AID_CHECKPOINTS, else the repository's checkpoints/."""
    env = os.environ.get("AID_CHECKPOINTS")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "checkpoints"


def resolve_checkpoint(name: str, ckpt: str | None) -> Path:
    return Path(ckpt) if ckpt else checkpoint_root() / BUNDLED[name]


_POLICIES: dict[tuple, LoadedPolicy] = {}


def shared_policy(path: Path, device: str = "cpu") -> LoadedPolicy:
    """One loaded policy per checkpoint (and version on disk) per process: planners only
    read it, so the agents of a bench episode share it instead of loading it each."""
    weights = Path(path) / "model.safetensors"
    stat = weights.stat() if weights.exists() else None
    key = (str(Path(path).resolve()), device, stat and (stat.st_mtime_ns, stat.st_size))
    if key not in _POLICIES:
        _POLICIES[key] = load_checkpoint(path, device=device)
    return _POLICIES[key]


class DiffusionPlanner:  # a LearnedPlanner (agent_node/core/planner.py)
    needs_roadmap = True
    learned = True
    exact_belief = True  # its waypoints are the network's outputs: fused one by one

    def __init__(self, policy: LoadedPolicy, name: str = "diffusion",
                 candidates: int | None = None, execute_waypoints: int | None = None,
                 virtual: VirtualValue | None = None, score_with_peers: bool = True,
                 options: dict[str, str] | None = None):
        """Plans with the checkpoint's planning settings; `options` (a spec's, as strings)
        and the keyword arguments given override them, and keep doing so after a swap."""
        self.name, self.score_with_peers = name, score_with_peers
        self.overrides = dict(options or {})
        self.overrides.update({k: str(v) for k, v in (
            ("candidates", candidates), ("execute_waypoints", execute_waypoints),
            ("virtual", virtual)) if v is not None})
        self.device = next(policy.denoiser.parameters()).device
        self.evaluations: dict[str, int] = {}  # network calls of the last decision, by net
        self.warmed = 0  # candidates of the last decision started from the previous plan
        self._take(policy)
        # The episode's (reset) and its roadmap's tensors (_static, built at first use).
        self.scenario, self.roadmap, self.pos_enc, self.mask_bias = Scenario(), None, None, None
        self.previous: dict[str, torch.Tensor] = {}  # frame t-1's embedding per encoder
        self.generator = torch.Generator(device=self.device)
        self.carry: tuple[np.ndarray, np.ndarray] | None = None  # (where, deltas) to warm from
        self.last_plan = None  # (plan, where it leaves the agent, held count, peers seen)
        self.rng = planner_rng(0, 0)  # the episode's, from reset

    def _take(self, policy: LoadedPolicy) -> None:
        planning = policy.planning.with_options(self.overrides)
        planning.check_policy(policy.config.horizon, policy.config.denoise_steps,
                              policy.config.prediction)
        self.policy, self.planning = policy, planning

    @property
    def candidates(self) -> int:
        return self.planning.candidates

    @property
    def execute_waypoints(self) -> int:
        return self.planning.execute_waypoints

    @property
    def virtual(self) -> VirtualValue:
        return self.planning.virtual  # type: ignore[return-value]

    @classmethod
    def from_spec(cls, name: str, ckpt: str | None, device: str = "cpu",
                  options: dict[str, str] | None = None) -> DiffusionPlanner:
        return cls(shared_policy(resolve_checkpoint(name, ckpt), device), name,
                   options=options)

    @property
    def version(self) -> str:
        return self.policy.version

    def swap(self, policy: LoadedPolicy) -> None:
        """Take a new (already validated) checkpoint from the next decision on. The kept
        frame-(t-1) embedding belongs to the old encoder, so it is dropped. The planning
        settings come with the checkpoint (the spec's overrides still apply)."""
        self._take(policy)
        self.previous = {}
        self.carry = None  # the old policy's plan is not this one's to refine
        self.last_plan = None
        self.roadmap = None  # the attention mask depends on the new config: rebuild

    def _fast(self, unet):
        """The U-Net traced for this batch size and kernels (planners/traced.py)."""
        if self.device.type != "cpu":
            return unet
        return traced_unet(unet, self.candidates, self.planning.kernels,
                           self.policy.config.cond_dim)

    def _onednn(self) -> bool:
        """oneDNN convolutions on CPU only from ONEDNN_MIN_BATCH candidates: below it they
        are slower than the default kernels (measured 2-2.5x at 5), above it faster (the
        bundled U-Net at batch 16 / 32 / 64: 12 / 16 / 22 ms against 27 / 44 / 79 ms on one
        loaded thread). `diffusion` and `diffusion-ft` sample 5, so they keep their traces.
        The "gemm" kernels have no convolutions (and were traced with oneDNN off)."""
        if self.device.type == "cpu" and self.planning.kernels == "gemm":
            return False
        return self.device.type != "cpu" or self.candidates >= ONEDNN_MIN_BATCH

    def warm_up(self) -> None:
        """Trace the denoisers for this candidate count, and the encoders for the default
        roadmap's size, now, not at the first decision."""
        p = self.policy
        self._fast(p.denoiser)
        if p.ft_denoiser is not None:
            self._fast(p.ft_denoiser)
        if self.device.type == "cpu" and p.config.attention != "full":
            n = self.scenario.roadmap_nodes + 1  # the PRM's nodes and the start point
            bias = attention_bias(torch.ones(n, n, dtype=torch.bool))
            for encoder in (e for e in (p.encoder, p.ft_encoder) if e is not None):
                traced_graph(encoder.graph, n, bias)

    def reset(self, scenario: Scenario, seed: int, agent_id: int) -> None:
        self.scenario = scenario
        self.roadmap = None
        self.previous: dict[str, torch.Tensor] = {}  # frame t-1's embedding per encoder
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(1_000_003 * seed + agent_id)
        self.rng = planner_rng(seed, agent_id)  # random_candidates' draws
        self.carry = None
        self.kept = None  # (where the agent will stand, the chosen path's rest), for keep_plan
        self.last_plan = None

    def _static(self, obs: Observation) -> None:
        """Per-episode tensors: the roadmap's encoding and attention mask, built once."""
        self.roadmap = obs.roadmap
        self.pos_enc = torch.from_numpy(laplacian_encoding(obs.roadmap)).to(self.device)
        nb = torch.from_numpy(obs.roadmap.neighbors).to(self.device)
        # the attention mask as the additive bias the traced encoder takes (None: full)
        self.mask_bias = (None if self.policy.config.attention == "full"
                          else attention_bias(neighbor_mask(nb, len(obs.roadmap.nodes))))

    def _condition(self, encoder, key: str, node: torch.Tensor, agent: torch.Tensor):
        """Condition (1, 2d) from frames t-1 and t. A frame's embedding depends on that frame
        alone, so frame t's is kept and reused as frame t-1 next time: one encoder pass a
        decision, not two."""
        graph = encoder.graph
        if self.device.type == "cpu":
            graph = traced_graph(graph, len(self.roadmap.nodes), self.mask_bias)
        z = graph(node, self.pos_enc, agent, self.mask_bias)
        before = z if self.planning.blind == "previous" else self.previous.get(key, z)
        self.previous[key] = z
        return torch.cat([before, z], dim=-1)

    @torch.inference_mode()
    def sample_paths(self, obs: Observation) -> tuple[np.ndarray, dict]:
        """(C, T, 2) absolute waypoints, clipped to the map, and timings."""
        t0 = time.perf_counter()
        if self.roadmap is not obs.roadmap:
            self._static(obs)
        seen = obs if self.planning.peer_intents == "fused" else replace(obs, peers={})
        if self.planning.belief_seen == "peers":
            seen = replace(seen, belief=peers_measured(obs, self.virtual))
        frame = build_frame(seen, obs.roadmap, self.scenario.mu_th,
                            margin_beta(self.policy.config.node_features, self.scenario.beta))
        if self.planning.blind != "none":
            frame = blind_frame(frame, self.planning.blind, self.scenario.budget)
        self.frame = frame  # the last decision's, for trainers that record states
        node = torch.from_numpy(frame.node_feats)[None].to(self.device)
        agent = torch.from_numpy(frame.agent_feats)[None].to(self.device)
        t1 = time.perf_counter()
        p = self.policy  # read once: a swap between decisions takes effect at the next one
        cond = self._condition(p.encoder, "encoder", node, agent)
        self.condition = cond  # the last decision's, for trainers that record states
        ft_cond = (self._condition(p.ft_encoder, "ft_encoder", node, agent)
                   if p.ft_encoder is not None else None)
        t2 = time.perf_counter()
        plan = self.planning
        warm = self._warm_guesses(obs.position)
        with torch.backends.mkldnn.flags(enabled=self._onednn()):
            out = p.ddpm.sampler_for(plan).sample(
                self._fast(p.denoiser), cond, self.candidates,
                shape=(p.denoiser.horizon, p.denoiser.action_dim), generator=self.generator,
                ft_cond=ft_cond,
                ft_model=None if p.ft_denoiser is None else self._fast(p.ft_denoiser),
                warm=warm)
        deltas = (out.x0[0] * p.config.action_scale).double().cpu().numpy()
        t3 = time.perf_counter()
        if self.planning.stride == "spacing":
            headings = np.arctan2(deltas[..., 1], deltas[..., 0])
            way = heading_walk(obs.position, headings, self.scenario.spacing)
        else:
            way = np.clip(obs.position + np.cumsum(deltas, axis=1), 0.0, 1.0)
        # Network evaluations: one batched U-Net call (all candidates) per denoising step.
        self.evaluations = {"encoder": 1 + (p.ft_encoder is not None), "denoiser": len(out.ks)}
        self.warmed = 0 if warm is None else len(warm[0])
        return way, {"observation": t1 - t0, "encoder": t2 - t1, "denoise": t3 - t2}

    def _warm_guesses(self, position: np.ndarray) -> tuple[torch.Tensor, int] | None:
        """The previous plan's rest as warm_candidates guesses (normalised deltas), or None:
        warm starts off, no previous plan, or the agent is not where that plan left it."""
        W = self.planning.warm_candidates
        if not W or self.carry is None or not np.allclose(position, self.carry[0], atol=1e-9):
            return None
        guess = torch.from_numpy(self.carry[1]).float().to(self.device)
        return guess.expand(W, *guess.shape), self.planning.warm_level

    def _keep_for_warm(self, position: np.ndarray, path: np.ndarray) -> None:
        """Remember the chosen path's unexecuted rest, shifted to start where the agent will
        stand and extended straight by the executed count, to warm-start the next decision."""
        ta = self.execute_waypoints
        if not self.planning.warm_candidates or ta >= len(path):
            self.carry = None
            return
        cfg = self.policy.config
        deltas = np.diff(np.vstack([position[None], path]), axis=0) / cfg.action_scale
        rest = np.vstack([deltas[ta:], np.repeat(deltas[-1:], ta, axis=0)])
        self.carry = (path[ta - 1].copy(), np.clip(rest, -cfg.clip_sample, cfg.clip_sample))

    def plan(self, obs: Observation) -> Plan:
        held = self._held(obs)
        if held is not None:
            return held
        sc = self.scenario
        way, timings = self.sample_paths(obs)
        t0 = time.perf_counter()
        # The warm proposals are the last of the network's (the sampler's order).
        sources = [("network", len(way) - self.warmed), ("network warm", self.warmed)]
        if self.planning.random_candidates:
            walks = cold_walks(self.rng, obs.position, self.planning.random_candidates,
                               way.shape[1], sc.spacing)
            way = np.concatenate([way, walks])
            sources.append(("walks", len(walks)))
        kept = walks_on(self.rng, obs.position, self.kept, self.planning.keep_plan,
                        way.shape[1], sc.spacing)
        if kept is not None:
            way = np.concatenate([way, kept])
            sources.append(("warm walks", len(kept)))
        scored = self.score_with_peers and self.planning.peer_plans == "scored"
        peers = peer_virtual_points(obs.peers) if scored else np.zeros((0, 2))
        base = with_virtual(obs.belief, peers, self.virtual)

        def score(paths: np.ndarray) -> np.ndarray:  # waypoints past the budget left out
            return predicted_traces(base, paths, sc.mu_th, sc.beta, self.virtual,
                                    cut_to_budget(obs.position, paths, obs.remaining),
                                    self.planning.precision)

        traces = score(way)
        if self.planning.refine:
            way, traces = cem_refine(self.rng, obs.position, way, traces, score,
                                     self.candidates, self.planning.refine,
                                     self.planning.elite, sc.spacing)
            sources += refine_sources(self.candidates, self.planning.refine)
        best = int(np.argmin(traces))
        path = way[best]
        pts = np.vstack([obs.position[None], path])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        execute = float(seg[: self.execute_waypoints].sum())
        self._keep_for_warm(obs.position, path)
        self.kept = plan_rest(path, self.execute_waypoints)
        timings["score"] = time.perf_counter() - t0
        handed = handed_back(obs.position, path, obs.remaining, self.planning.beyond_budget)
        out = Plan(path=handed, execute=execute, chosen=best,
                   intent=fit_intent(way.reshape(-1, 2) if self.planning.intent == "samples"
                                     else path, path, obs.distance),
                   info={"candidates": len(way), "best_trace": float(traces[best]),
                         "sources": best_by_source(sources, traces),
                         "timings": timings, "version": self.policy.version,
                         "evaluations": self.evaluations, "warm": self.warmed})
        self._keep_for_hold(obs, out, 0)
        return out

    def _keep_for_hold(self, obs: Observation, plan: Plan, held: int) -> None:
        """With planning hold > 0: the plan, where it leaves the agent, and the peers' intents
        it was made against (by the distance each was made at)."""
        ta = self.execute_waypoints
        if not self.planning.hold or ta >= len(plan.path):
            self.last_plan = None
            return
        self.last_plan = (plan, plan.path[ta - 1].copy(), held,
                          {j: it.distance for j, it in obs.peers.items()})

    def _held(self, obs: Observation) -> Plan | None:
        """Walk on along the last plan, with no sampling and no scoring, while (up to `hold`
        decisions in a row) the agent stands where that plan left it and no peer's intent
        near its rest is new: a peer that replanned within two length scales of it (a
        kernel of 0.14 at 0.5) is worth a decision."""
        if not self.planning.hold or self.last_plan is None:
            return None
        t0 = time.perf_counter()
        plan, where, held, seen = self.last_plan
        rest = plan.path[self.execute_waypoints:]
        if held >= self.planning.hold or not np.allclose(obs.position, where, atol=1e-9):
            return None
        near = 2.0 * self.scenario.length_scale
        for j, it in obs.peers.items():
            if seen.get(j) == it.distance or not len(it.waypoints):
                continue
            d = np.linalg.norm(it.waypoints[:, None, :] - rest[None, :, :], axis=-1)
            if d.min() <= near:
                return None
        pts = np.vstack([obs.position[None], rest])
        execute = float(np.linalg.norm(np.diff(pts, axis=0), axis=1)[: self.execute_waypoints]
                        .sum())
        out = Plan(path=rest, execute=execute, chosen=-1, intent=plan.intent,
                   info={"candidates": 0, "held": held + 1, "version": self.policy.version,
                         "timings": {"hold": time.perf_counter() - t0}, "evaluations": {}})
        if self.carry is not None:  # the warm guesses walk on by the same waypoints
            ta, d = self.execute_waypoints, self.carry[1]
            self.carry = (rest[min(ta, len(rest)) - 1].copy(),
                          np.vstack([d[ta:], np.repeat(d[-1:], ta, axis=0)]))
        self._keep_for_hold(obs, out, held + 1)
        return out
