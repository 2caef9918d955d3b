"""IntentMAIPP's planner: the pointer policy on the roadmap (agent_node/policy/pointer.py).

Per decision: build the node features (as the diffusion planner does), encode the roadmap
once, sample `candidates` (8) paths of up to 5 hops from the agent's node, score each by
the predicted covariance trace after virtual measurements every `spacing` (0.1) along it,
on top of the peers' not-yet-executed plans, move `execute_waypoints` (1) hops along the
best, and publish the intent fitted to all sampled waypoints. Virtual measurements take
the value 0 by default, as the reference's predictor does (REFERENCE.md); `@virtual=mean`
gives them the posterior mean instead. The LSTM state is the agent's memory of its
decisions: it advances by the executed hop.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from agent_node.core.intent import fit_intent
from agent_node.core.planner import Observation, Plan, measurement_points, peer_virtual_points
from agent_node.policy.observation import build_frame, laplacian_encoding
from agent_node.policy.planning import PlanningError
from agent_node.policy.pointer import RoadmapTables, init_state, walk
from agent_node.policy.pointer_checkpoint import LoadedPointer, check_planning, load_pointer
from belief_service.core.metric import predicted_traces, with_virtual
from belief_service.core.scenario import Scenario

_POLICIES: dict[tuple, LoadedPointer] = {}
_TABLES: list[tuple] = []  # (roadmap, tables, pos_enc) of the last few roadmaps


def shared_pointer(path: Path) -> LoadedPointer:
    """One loaded checkpoint per directory (and version on disk) per process."""
    weights = Path(path) / "model.safetensors"
    stat = weights.stat() if weights.exists() else None
    key = (str(Path(path).resolve()), stat and (stat.st_mtime_ns, stat.st_size))
    if key not in _POLICIES:
        _POLICIES[key] = load_pointer(path)
    return _POLICIES[key]


def roadmap_tables(roadmap) -> tuple[RoadmapTables, np.ndarray]:
    """Distances and the Laplacian encoding of a roadmap, shared by the agents of an
    episode (the same object) instead of being computed once per agent."""
    for rm, tables, enc in _TABLES:
        if rm is roadmap:
            return tables, enc
    tables = RoadmapTables.build(roadmap.nodes, roadmap.neighbors)
    enc = laplacian_encoding(roadmap)
    _TABLES.append((roadmap, tables, enc))
    del _TABLES[:-4]
    return tables, enc


def nearest_node(nodes: np.ndarray, position: np.ndarray) -> int:
    return int(np.argmin(((nodes - position) ** 2).sum(axis=1)))


def score_paths(obs: Observation, scenario: Scenario, coords: list[np.ndarray],
                virtual: str) -> np.ndarray:
    """Predicted trace after measuring every `spacing` along each path (padded batch)."""
    pts = [measurement_points(obs.position, c, obs.residual, scenario.spacing) if len(c)
           else np.zeros((0, 2)) for c in coords]
    m = max(len(p) for p in pts)
    if m == 0:
        return np.zeros(len(coords))
    cand = np.zeros((len(pts), m, 2))
    mask = np.zeros((len(pts), m), dtype=bool)
    for i, p in enumerate(pts):
        cand[i, :len(p)], mask[i, :len(p)] = p, True
        cand[i, len(p):] = p[-1] if len(p) else obs.position  # padding: any point will do
    base = with_virtual(obs.belief, peer_virtual_points(obs.peers), virtual)
    return predicted_traces(base, cand, scenario.mu_th, scenario.beta, virtual, mask)


class IntentMAIPPPlanner:  # a LearnedPlanner (agent_node/core/planner.py)
    needs_roadmap = True
    learned = True
    exact_belief = False  # it picks roadmap nodes: blocks are exact in practice

    def __init__(self, policy: LoadedPointer, name: str = "intentmaipp",
                 options: dict[str, str] | None = None, record: str | None = None):
        """options: a spec's planning overrides (candidates, virtual, execute_waypoints).
        record: keep what PPO needs in plan.info["ppo"] (the rollout workers), with the
        action either "sampled" (on-policy: the first hop of the first sampled path is
        walked, nothing is scored) or "best" (the planner's own choice, the best of the
        sampled paths by predicted trace, all of its hops the action)."""
        if record not in (None, "sampled", "best"):
            raise ValueError(f"record must be None, 'sampled' or 'best', got {record!r}")
        self.name, self.overrides, self.record = name, dict(options or {}), record
        self._take(policy)

    def _take(self, policy: LoadedPointer) -> None:
        planning = policy.planning.with_options(self.overrides)
        check_planning(planning, policy.config)
        self.policy, self.planning = policy, planning

    @classmethod
    def from_spec(cls, name: str, ckpt: str | None, options: dict[str, str] | None = None
                  ) -> IntentMAIPPPlanner:
        from agent_node.planners.diffusion import checkpoint_root

        path = Path(ckpt) if ckpt else checkpoint_root() / "intentmaipp"
        return cls(shared_pointer(path), name, options)

    # The agent node's swap loads with the planner's own loader.
    load_policy = staticmethod(load_pointer)

    @property
    def version(self) -> str:
        return self.policy.version

    def swap(self, policy: LoadedPointer) -> None:
        """Take a new checkpoint from the next decision on; the LSTM memory belongs to the
        old network, so it starts over."""
        self._take(policy)
        self.state = None

    def warm_up(self) -> None:
        """Nothing is traced or compiled: the first decision costs what the others do."""

    def reset(self, scenario: Scenario, seed: int, agent_id: int) -> None:
        self.scenario = scenario
        self.state = None
        self.generator = torch.Generator()
        self.generator.manual_seed(1_000_003 * seed + agent_id)

    @torch.inference_mode()
    def plan(self, obs: Observation) -> Plan:
        if obs.roadmap is None:
            raise ValueError("intentmaipp plans on the roadmap: the observation has none")
        sc, net, C = self.scenario, self.policy.net, self.planning.candidates
        t0 = time.perf_counter()
        tables, enc = roadmap_tables(obs.roadmap)
        frame = build_frame(obs, obs.roadmap, sc.mu_th)
        current = nearest_node(tables.nodes, obs.position)
        if self.state is None:
            self.state = init_state(net, 1)
        state_before = self.state
        t1 = time.perf_counter()
        H, g = net.encode(torch.from_numpy(frame.node_feats)[None], torch.from_numpy(enc)[None])
        rows = torch.zeros(C, dtype=torch.long)
        w = walk(net, H.expand(C, -1, -1), g.expand(C, -1),
                 torch.from_numpy(tables.dist)[None], torch.from_numpy(tables.neighbors)[None],
                 rows, torch.full((C,), current, dtype=torch.long),
                 torch.full((C,), float(obs.remaining)), sc.mu_th,
                 (state_before[0].expand(C, -1), state_before[1].expand(C, -1)),
                 generator=self.generator)
        t2 = time.perf_counter()
        paths = w.paths.numpy()
        coords = [tables.nodes[p[p >= 0]] for p in paths]
        if self.record == "sampled":  # a draw from the policy itself: PPO's action
            traces, best = np.full(C, np.nan), 0
        else:
            traces = score_paths(obs, sc, coords, self.planning.virtual)
            best = int(np.argmin(traces))
        path = coords[best]
        pts = np.vstack([obs.position[None], path])
        execute = float(np.linalg.norm(np.diff(pts, axis=0), axis=1)
                        [: self.planning.execute_waypoints].sum())
        self.state = (w.state[0][best:best + 1].clone(), w.state[1][best:best + 1].clone())
        info = {"candidates": C, "best_trace": float(traces[best]), "version": self.version,
                "timings": {"observation": t1 - t0, "policy": t2 - t1,
                            "score": time.perf_counter() - t2}}
        if self.record:
            action, logp = paths[best].copy(), float(w.logp[best])
            if self.record == "sampled":  # the action is the walked hop alone
                action[1:], logp = -1, float(w.hop_logp[best, 0])
            info["ppo"] = {"node_feats": frame.node_feats, "current": current,
                           "remaining": float(obs.remaining),
                           "h": state_before[0][0].numpy().copy(),
                           "c": state_before[1][0].numpy().copy(),
                           "path": action, "logprob": logp}
        return Plan(path=path, execute=execute, chosen=best,
                    intent=fit_intent(np.vstack(coords), path, obs.distance), info=info)


def check_options(options: dict[str, str]) -> None:
    """The spec's options against the paper's planning (the checkpoint's come at load)."""
    from agent_node.policy.pointer import PointerConfig
    from agent_node.policy.pointer_checkpoint import PLANNING

    try:
        check_planning(PLANNING.with_options(options), PointerConfig())
    except PlanningError as e:
        raise ValueError(str(e)) from None
