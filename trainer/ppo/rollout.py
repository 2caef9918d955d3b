"""PPO rollouts in-process (pure: no bus): one team episode with the intentmaipp planner
recording its decisions, the payload a worker publishes, payloads back into a Batch, and
the deterministic evaluation on validation seeds.

Rewards are DPPO's (trainer/dppo/rollout.py): -5 sqrt(Tr(P_f)/Tr(P_0)) at each agent's last
decision ("terminal", the reference), or the same sum paid per decision ("shaped").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from agent_node.core.episode import run_episode
from agent_node.planners.intentmaipp import IntentMAIPPPlanner, roadmap_tables
from agent_node.policy.pointer import RoadmapTables
from agent_node.policy.pointer_checkpoint import LoadedPointer
from belief_service.core.scenario import Scenario
from trainer.dppo.rollout import REWARDS
from trainer.ppo.core import Batch, PPOConfig

PER_DECISION = ("node_feats", "current", "remaining", "h", "c", "paths", "logprobs",
                "agent", "rewards", "dones")
PAYLOAD_KEYS = PER_DECISION + ("pos_enc", "nodes", "neighbors")


def collect_episode(policy: LoadedPointer, scenario: Scenario, seed: int,
                    cfg: PPOConfig) -> dict:
    """One team episode -> the rollout payload, each agent's decisions contiguous."""
    planners = [IntentMAIPPPlanner(policy, "intentmaipp-ppo", record=cfg.action)
                for _ in range(scenario.agents)]
    steps: list[dict] = []
    rec = run_episode(scenario, seed, planners, "intentmaipp-ppo",
                      on_decision=lambda i, obs, plan: steps.append(
                          {**plan.info["ppo"], "roadmap": obs.roadmap})).record
    rewards, dones = REWARDS[cfg.reward](rec)
    agent = np.array([d["agent"] for d in rec["decisions"]], dtype=np.int32)
    order = np.argsort(agent, kind="stable")
    roadmap = steps[0]["roadmap"]
    _, enc = roadmap_tables(roadmap)

    def stack(key: str, dtype) -> np.ndarray:
        return np.stack([np.asarray(steps[i][key]) for i in order]).astype(dtype)

    return {
        "kind": "episode", "seed": int(seed),
        "node_feats": stack("node_feats", np.float32), "current": stack("current", np.int32),
        "remaining": stack("remaining", np.float32), "h": stack("h", np.float32),
        "c": stack("c", np.float32), "paths": stack("path", np.int32),
        "logprobs": stack("logprob", np.float32), "agent": agent[order],
        "rewards": rewards[order], "dones": dones[order],
        "pos_enc": enc.astype(np.float32), "nodes": np.asarray(roadmap.nodes, np.float64),
        "neighbors": np.asarray(roadmap.neighbors, np.int32),
        "final_trace": float(rec["final_trace"]), "trace0": float(rec["trace_curve"][0][1]),
        "wall_time_s": float(rec["wall_time_s"]),
    }


def check_payload(p: dict, hops: int | None = None) -> None:
    """ValueError unless `p` is a well-formed episode payload (the trainer's gate)."""
    missing = [k for k in PAYLOAD_KEYS if k not in p]
    if missing:
        raise ValueError(f"rollout payload lacks {missing}")
    n = len(p["rewards"])
    for k in PER_DECISION:
        if len(p[k]) != n:
            raise ValueError(f"rollout payload: {k} has {len(p[k])} rows, rewards {n}")
    if n == 0 or not bool(np.asarray(p["dones"])[-1]):
        raise ValueError("rollout payload: the last decision must end a trajectory")
    N = len(p["nodes"])
    if np.asarray(p["node_feats"]).shape[1] != N or len(p["pos_enc"]) != N or \
            len(p["neighbors"]) != N:
        raise ValueError("rollout payload: node tables disagree on the number of nodes")
    for k in ("current", "paths", "neighbors"):
        a = np.asarray(p[k])
        if a.size and (a.max() >= N or a.min() < (-1 if k == "paths" else 0)):
            raise ValueError(f"rollout payload: {k} holds a node index outside 0-{N - 1}")
    if hops is not None and np.asarray(p["paths"]).shape[1] != hops:
        raise ValueError(f"rollout payload: paths of {np.asarray(p['paths']).shape[1]} hops, "
                         f"expected {hops}")


def batch_from_payloads(payloads: Sequence[dict]) -> Batch:
    """Episode payloads -> one Batch (episodes in the given order)."""
    cat = lambda k: np.concatenate([np.asarray(p[k]) for p in payloads])  # noqa: E731
    episode = np.concatenate([np.full(len(p["rewards"]), e) for e, p in enumerate(payloads)])
    return Batch(node_feats=cat("node_feats").astype(np.float32), current=cat("current"),
                 remaining=cat("remaining"), h=cat("h").astype(np.float32),
                 c=cat("c").astype(np.float32), paths=cat("paths"),
                 logprobs=cat("logprobs").astype(np.float32),
                 rewards=cat("rewards").astype(np.float64), dones=cat("dones").astype(bool),
                 episode=episode,
                 pos_enc=np.stack([np.asarray(p["pos_enc"], np.float32) for p in payloads]),
                 tables=[RoadmapTables.build(p["nodes"], p["neighbors"]) for p in payloads])


def evaluate(policy: LoadedPointer, scenario: Scenario, seeds: Sequence[int]) -> dict:
    """The bench's planner (generators seeded by seed and agent): same weights, same
    traces."""
    traces = []
    for s in seeds:
        planners = [IntentMAIPPPlanner(policy) for _ in range(scenario.agents)]
        traces.append(float(run_episode(scenario, s, planners,
                                        "intentmaipp").record["final_trace"]))
    return {"seeds": list(seeds), "traces": traces, "trace_mean": float(np.mean(traces)),
            "trace_std": float(np.std(traces))}
