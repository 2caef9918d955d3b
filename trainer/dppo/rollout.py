"""DPPO rollouts in-process (pure: no bus): one team episode with the fine-tuning sampler,
turned into the payload a worker publishes, and payloads back into a training batch.

Per decision the rollout keeps what PPO needs: the agent's two-frame observation, the
denoising chain of the executed candidate over the fine-tuned steps (the DPPO action), its
log-probabilities, and the reward. The reference reward is zero except at each agent's last
decision, where it is r_f = -5 * sqrt(Tr(P_f) / Tr(P_0)) with Tr(P_f) the team belief's
trace right after that agent's last move (docs/DESIGN.md); `shaped_rewards` spreads the same
sum over the decisions (DPPOConfig.reward).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import torch

from agent_node.core.episode import run_episode
from agent_node.core.planner import Observation, Plan
from agent_node.planners.diffusion import DiffusionPlanner
from agent_node.policy.checkpoint import LoadedPolicy
from agent_node.policy.encoder import EncoderInput
from agent_node.policy.observation import ObservationBuilder, margin_beta
from agent_node.policy.planning import PlanningError
from belief_service.core.scenario import Scenario
from trainer.dppo.core import Batch, DPPOConfig, FineTunedChain, element_log_prob

REWARD_SCALE = 5.0
PAYLOAD_KEYS = ("node_feats", "agent_feats", "agent", "chains", "logprobs", "rewards", "dones",
                "pos_enc", "neighbors")


class RolloutPlanner(DiffusionPlanner):
    """The diffusion planner sampling as DPPO does (std floor on every step, fine-tuned
    denoiser on the last K'), recording the chain of the candidate it executes."""

    def __init__(self, policy: LoadedPolicy, cfg: DPPOConfig, **kw):
        super().__init__(policy, name="diffusion-dppo", **kw)
        plan = self.planning
        if plan.sampler == "direct":
            raise PlanningError("DPPO fine-tunes a denoising chain; a one-step (sampler "
                                "'direct') checkpoint has none: fine-tune its teacher")
        if plan.warm_candidates:
            first_ft = FineTunedChain.of(policy.ddpm, plan.sampler, plan.steps).ks[0]
            if plan.warm_level < first_ft:
                # a warm candidate entering later would jump inside the chain DPPO optimises
                raise PlanningError(f"DPPO needs warm_level >= {first_ft}, the first "
                                    f"fine-tuned step of this chain, so that warm candidates "
                                    f"enter before it; got warm_level={plan.warm_level}")
        self.cfg = cfg
        self.builder: ObservationBuilder | None = None  # the episode's, with its tensors
        self.pos_enc_t = self.neighbors_t = None
        self._last: dict[str, np.ndarray] = {}  # the last decision's candidates and chains

    def reset(self, scenario: Scenario, seed: int, agent_id: int) -> None:
        super().reset(scenario, seed, agent_id)
        self.builder = None

    @torch.inference_mode()
    def sample_paths(self, obs: Observation) -> tuple[np.ndarray, dict]:
        """Like the parent's, but with the floor and the chain; the two-frame observation
        is built here from the public builder, exactly as the trainer will encode it."""
        t0 = time.perf_counter()
        if self.builder is None or self.builder.roadmap is not obs.roadmap:
            beta = margin_beta(self.policy.config.node_features, self.scenario.beta)
            self.builder = ObservationBuilder(obs.roadmap, self.scenario.mu_th, beta)
            self.pos_enc_t = torch.from_numpy(self.builder.pos_enc).to(self.device)
            self.neighbors_t = torch.from_numpy(obs.roadmap.neighbors).to(self.device)
        nodes, agent = self.builder(obs)
        inp = EncoderInput(torch.from_numpy(nodes)[None].to(self.device), self.pos_enc_t,
                           torch.from_numpy(agent)[None].to(self.device), self.neighbors_t)
        p, scale = self.policy, self.policy.config.action_scale
        cond = p.encoder(inp)
        ft_cond = p.ft_encoder(inp) if p.ft_encoder is not None else None
        t1 = time.perf_counter()
        plan = self.planning
        eta = self.cfg.ddim_eta  # a DDIM chain explores with DPPO's eta, not the bench's
        warm = self._warm_guesses(obs.position)
        self.warmed = 0 if warm is None else len(warm[0])
        sampler = p.ddpm.sampler_for(plan, eta=eta)
        out = sampler.sample(p.denoiser, cond, self.candidates, generator=self.generator,
                             ft_model=p.ft_denoiser, ft_cond=ft_cond, return_chain=True,
                             min_std=self.cfg.min_std(scale), warm=warm)
        self.evaluations = {"encoder": 1 + (p.ft_encoder is not None), "denoiser": len(out.ks)}
        n = sampler.ft_count()
        chains = out.chain[0, :, -(n + 1):]  # (C, K'+1, T, A)
        lp = element_log_prob(chains[:, 1:], out.means[0, :, -n:], out.stds[0, :, -n:],
                              self.cfg, scale)  # (C, K')
        deltas = (out.x0[0] * scale).double().cpu().numpy()
        way = np.clip(obs.position + np.cumsum(deltas, axis=1), 0.0, 1.0)
        self._last = {"way": way, "nodes": nodes, "agent": agent,
                      "chains": chains.float().cpu().numpy(), "logprobs": lp.float().cpu().numpy()}
        return way, {"observation+encoder": t1 - t0, "denoise": time.perf_counter() - t1}

    def plan(self, obs: Observation) -> Plan:
        plan = super().plan(obs)
        last = self._last
        best = plan.chosen
        plan.info["dppo"] = {"node_feats": last["nodes"], "agent_feats": last["agent"],
                             "chain": last["chains"][best], "logprobs": last["logprobs"][best]}
        return plan


def terminal_rewards(record: dict) -> tuple[np.ndarray, np.ndarray]:
    """(rewards, dones) per decision of an episode record, in decision order."""
    agents = np.array([d["agent"] for d in record["decisions"]])
    curve = np.array([t for _, t in record["trace_curve"]])
    trace0, after = curve[0], curve[1:]  # after[d]: the team's trace once decision d moved
    rewards = np.zeros(len(agents), dtype=np.float32)
    dones = np.zeros(len(agents), dtype=bool)
    for a in np.unique(agents):
        d = int(np.flatnonzero(agents == a)[-1])
        dones[d] = True
        rewards[d] = -REWARD_SCALE * np.sqrt(max(after[d], 0.0) / trace0)
    return rewards, dones


def shaped_rewards(record: dict) -> tuple[np.ndarray, np.ndarray]:
    """Potential-based rewards: decision d of agent a is paid Phi(after d) - Phi(after a's
    previous decision), Phi = -5 sqrt(trace / trace0) of the team belief, the first
    decision measured from the trace when it was taken. An agent's rewards sum to its
    terminal r_f minus Phi at its first decision."""
    agents = np.array([d["agent"] for d in record["decisions"]])
    curve = np.array([t for _, t in record["trace_curve"]])
    phi = -REWARD_SCALE * np.sqrt(np.maximum(curve, 0.0) / curve[0])  # phi[d]: before d
    rewards = np.zeros(len(agents), dtype=np.float32)
    dones = np.zeros(len(agents), dtype=bool)
    for a in np.unique(agents):
        ds = np.flatnonzero(agents == a)
        before = np.concatenate([phi[ds[:1]], phi[ds[:-1] + 1]])  # after the previous one
        rewards[ds] = phi[ds + 1] - before
        dones[ds[-1]] = True
    return rewards, dones


REWARDS = {"terminal": terminal_rewards, "shaped": shaped_rewards}


def collect_episode(policy: LoadedPolicy, scenario: Scenario, seed: int,
                    cfg: DPPOConfig) -> dict:
    """One team episode with the current policy -> the rollout payload (arrays, scalars),
    decisions ordered agent by agent so that each trajectory is contiguous."""
    planners = [RolloutPlanner(policy, cfg, execute_waypoints=cfg.execute_waypoints)
                for _ in range(scenario.agents)]
    steps: list[dict] = []
    result = run_episode(scenario, seed, planners, "diffusion-dppo",
                         on_decision=lambda i, obs, plan: steps.append(plan.info["dppo"]))
    rec = result.record
    rewards, dones = REWARDS[cfg.reward](rec)
    agent = np.array([d["agent"] for d in rec["decisions"]], dtype=np.int32)
    order = np.argsort(agent, kind="stable")
    b = planners[0]

    def stack(key: str) -> np.ndarray:
        return np.stack([steps[i][key] for i in order]).astype(np.float32)

    return {
        "kind": "episode", "seed": int(seed),
        "node_feats": stack("node_feats"), "agent_feats": stack("agent_feats"),
        "chains": stack("chain"), "logprobs": stack("logprobs"),
        "agent": agent[order], "rewards": rewards[order], "dones": dones[order],
        "pos_enc": b.builder.pos_enc.astype(np.float32),
        "neighbors": np.asarray(b.builder.roadmap.neighbors, dtype=np.int32),
        "final_trace": float(rec["final_trace"]), "trace0": float(rec["trace_curve"][0][1]),
        "wall_time_s": float(rec["wall_time_s"]),
    }


def check_payload(p: dict, ft_steps: int | None = None) -> None:
    """ValueError unless `p` is a well-formed episode payload (the trainer's gate)."""
    missing = [k for k in PAYLOAD_KEYS if k not in p]
    if missing:
        raise ValueError(f"rollout payload lacks {missing}")
    n = len(p["rewards"])
    for k in ("node_feats", "agent_feats", "agent", "chains", "logprobs", "dones"):
        if len(p[k]) != n:
            raise ValueError(f"rollout payload: {k} has {len(p[k])} rows, rewards {n}")
    if n == 0 or not bool(np.asarray(p["dones"])[-1]):
        raise ValueError("rollout payload: the last decision must end a trajectory")
    if ft_steps is not None and p["chains"].shape[1] != ft_steps + 1:
        raise ValueError(f"rollout payload: chains cover {p['chains'].shape[1] - 1} steps, "
                         f"expected {ft_steps}")


def batch_from_payloads(payloads: Sequence[dict]) -> Batch:
    """Episode payloads -> one Batch (episodes in the given order)."""
    cat = lambda k: np.concatenate([np.asarray(p[k]) for p in payloads])  # noqa: E731
    episode = np.concatenate([np.full(len(p["rewards"]), e) for e, p in enumerate(payloads)])
    return Batch(node_feats=cat("node_feats"), agent_feats=cat("agent_feats"), episode=episode,
                 pos_enc=np.stack([np.asarray(p["pos_enc"]) for p in payloads]),
                 neighbors=np.stack([np.asarray(p["neighbors"]) for p in payloads]),
                 chains=cat("chains"), rewards=cat("rewards").astype(np.float64),
                 dones=cat("dones").astype(bool), worker_logprobs=cat("logprobs"))


def evaluate(policy: LoadedPolicy, scenario: Scenario, seeds: Sequence[int]) -> dict:
    """Deterministic evaluation: the bench's diffusion planner (no std floor, generators
    seeded by (seed, agent)), so the same weights give the same traces."""
    traces = []
    for s in seeds:
        planners = [DiffusionPlanner(policy, "diffusion-ft") for _ in range(scenario.agents)]
        traces.append(float(run_episode(scenario, s, planners,
                                        "diffusion-ft").record["final_trace"]))
    return {"seeds": list(seeds), "traces": traces, "trace_mean": float(np.mean(traces)),
            "trace_std": float(np.std(traces))}
