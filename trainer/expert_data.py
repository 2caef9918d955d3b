"""Expert demonstrations for behaviour cloning, stored compactly.

Per episode the roadmap and its positional encoding are stored once; per decision only the
per-node belief (GP mean, std, fused peer intent) in float16, the agent's state, the index
of its previous frame, and the expert's next 8 executed deltas. Shards are plain .npz
(never pickled) named by their seeds, so a collection resumes where it stopped.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent_node.core.episode import run_episode
from agent_node.core.planner import cut_to_budget
from agent_node.policy.observation import (
    build_frame,
    future_deltas,
    interest_margin,
    laplacian_encoding,
)
from belief_service.core import atomic
from belief_service.core.field import make_roadmap
from belief_service.core.scenario import Scenario

HORIZON = 8
STEP = 0.1  # arc length between target waypoints


def collect_episode(scenario: Scenario, seed: int, expert: str,
                    elite: int = 0, belief_seen: str = "own") -> dict[str, np.ndarray]:
    """Run one expert episode and return its samples as arrays: a sample a decision, whose
    action is the path the agent then walked. With `elite` E > 0 and a search expert that
    reports its best paths (plan.info["elite"], `shoot`'s), each decision adds up to E
    samples more, the same observation with each of the search's E best planned paths (cut
    to the remaining budget) as the action: a spread of good plans to clone, not one.
    `belief_seen` "peers" stores the belief after the peers' planned waypoints instead, as a
    planner of that planning setting sees it (agent_node/policy/planning.py)."""
    from dataclasses import replace

    from agent_node.planners import make_planner
    from agent_node.planners.diffusion import peers_measured

    roadmap = make_roadmap(scenario, seed)
    rows: list[dict] = []
    last_row: dict[int, int] = {}
    extra: list[tuple[int, np.ndarray]] = []  # (its decision's row, planned path)

    def on_decision(agent: int, obs, plan) -> None:
        # The planner's own frame; only the per-node belief columns (mean, std, fused
        # intent) are stored, the relative positions are rebuilt from the roadmap.
        seen = obs if belief_seen == "own" else replace(obs, belief=peers_measured(obs, "mean"))
        frame = build_frame(seen, roadmap, scenario.mu_th)
        rows.append({"agent": agent, "position": obs.position, "remaining": obs.remaining,
                     "distance": obs.distance, "belief": frame.node_feats[:, 2:5],
                     "prev": last_row.get(agent, len(rows))})
        last_row[agent] = len(rows) - 1
        for path in np.asarray(plan.info.get("elite", []))[:elite]:
            kept = path[cut_to_budget(obs.position, path[None], obs.remaining)[0]]
            extra.append((len(rows) - 1, np.vstack([obs.position[None], kept])))

    planners = [make_planner(expert) for _ in range(scenario.agents)]
    rec = run_episode(scenario, seed, planners, expert, on_decision=on_decision).record
    actions, real = [], []
    for r in rows:
        path = np.array(rec["paths"][r["agent"]])
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        start = int(np.argmin(np.abs(cum - r["distance"])))
        d, n = future_deltas(path, start, HORIZON, STEP)
        actions.append(d)
        real.append(n)
    for row, path in extra:  # after every decision's own row, so `prev` indices hold
        rows.append(rows[row])
        d, n = future_deltas(path, 0, HORIZON, STEP)
        actions.append(d)
        real.append(n)
    return {
        "seed": np.array(seed),
        "final_trace": np.array(rec["final_trace"]),
        "nodes": roadmap.nodes.astype(np.float32),
        "neighbors": roadmap.neighbors.astype(np.int16),
        "pos_enc": laplacian_encoding(roadmap),
        "agent": np.array([r["agent"] for r in rows], dtype=np.int8),
        "position": np.array([r["position"] for r in rows], dtype=np.float32),
        "remaining": np.array([r["remaining"] for r in rows], dtype=np.float32),
        "belief": np.array([r["belief"] for r in rows], dtype=np.float16),
        "prev": np.array([r["prev"] for r in rows], dtype=np.int32),
        "actions": np.array(actions, dtype=np.float32),
        "real": np.array(real, dtype=np.int8),
    }


def save_shard(out: Path, episodes: list[dict[str, np.ndarray]]) -> Path:
    """Concatenate episodes into one shard; per-sample arrays get an episode index."""
    seeds = [int(e["seed"]) for e in episodes]
    name = out / f"shard_{min(seeds):05d}_{max(seeds):05d}_{len(seeds)}.npz"
    per_ep = ["seed", "final_trace", "nodes", "neighbors", "pos_enc"]
    per_ep += ["scenario"] if "scenario" in episodes[0] else []  # a family's, per episode
    per_sample = ["agent", "position", "remaining", "belief", "prev", "actions", "real"]
    arrays = {k: np.stack([e[k] for e in episodes]) for k in per_ep}
    offsets = np.cumsum([0] + [len(e["agent"]) for e in episodes])
    for k in per_sample:
        arrays[k] = np.concatenate([e[k] for e in episodes])
    arrays["prev"] = np.concatenate([e["prev"] + o for e, o in zip(episodes, offsets,
                                                                     strict=False)])
    arrays["episode"] = np.concatenate([np.full(len(e["agent"]), i, dtype=np.int32)
                                        for i, e in enumerate(episodes)])
    def fill(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file, not a name: np.savez would add `.npz`
            np.savez(f, **arrays)

    atomic.write(name, fill)  # a crash never leaves a half shard that looks complete
    return name


def done_seeds(out: Path) -> set[int]:
    seeds: set[int] = set()
    for f in sorted(out.glob("shard_*.npz")):
        if f.name.endswith(".tmp.npz"):
            continue
        with np.load(f, allow_pickle=False) as z:
            seeds.update(int(s) for s in z["seed"])
    return seeds


def write_config(out: Path, config: dict) -> None:
    path = out / "config.json"
    if path.exists():
        old = json.loads(path.read_text())
        for key in ("expert", "scenario", "family", "belief_seen"):
            if old.get(key) != config.get(key):
                raise ValueError(f"{out} holds data of another {key} "
                                 f"({old.get(key)!r}); use a new --out")
        config = {**old, "seeds": sorted(set(old.get("seeds", [])) | set(config["seeds"]))}
    path.write_text(json.dumps(config, indent=2))


def joined_config(configs: list[dict], dirs: list[Path]) -> dict:
    """The collection config of several data directories read as one. The frames depend on
    the interest test (mu_th, beta), so that must agree; the rest (team size, budget, the
    expert) may differ and is kept per directory under "sources"."""
    if len(configs) == 1:
        return configs[0]
    scenarios = [c.get("scenario", {}) for c in configs]
    for key in ("mu_th", "beta"):
        values = {sc.get(key) for sc in scenarios}
        if len(values) > 1:
            raise ValueError(f"the data directories differ in the interest test's {key} "
                             f"({', '.join(map(str, sorted(values, key=str)))}); their frames "
                             "would not compare")
    seen = {c.get("belief_seen", "own") for c in configs}
    if len(seen) > 1:
        raise ValueError(f"the data directories store different beliefs ({', '.join(sorted(seen))}"
                         "); their frames would not compare")
    experts = sorted({str(c.get("expert")) for c in configs})
    return {"expert": experts[0] if len(experts) == 1 else experts,
            **({"belief_seen": seen.pop()} if seen != {"own"} else {}),
            "scenario": {k: scenarios[0][k] for k in ("mu_th", "beta") if k in scenarios[0]},
            "seeds": sorted({s for c in configs for s in c.get("seeds", [])}),
            "sources": [{"data": str(d), **c} for d, c in zip(dirs, configs, strict=True)]}


@dataclass
class ExpertData:
    """All shards of a data directory, concatenated (episode arrays re-indexed)."""

    nodes: np.ndarray  # (E, N, 2)
    neighbors: np.ndarray  # (E, N, k)
    pos_enc: np.ndarray  # (E, N, 32)
    seeds: np.ndarray  # (E,)
    episode: np.ndarray  # (S,)
    agent: np.ndarray
    position: np.ndarray
    remaining: np.ndarray
    belief: np.ndarray  # (S, N, 3) float16
    prev: np.ndarray
    actions: np.ndarray  # (S, 8, 2)
    real: np.ndarray
    config: dict
    episode_mu_th: np.ndarray | None = None  # (E,) a family's per-episode threshold

    def __len__(self) -> int:
        return len(self.agent)

    @classmethod
    def load(cls, paths: Path | str | list[Path]) -> ExpertData:
        """One data directory, or several (say one a team size) read as one set."""
        dirs = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
        files = []
        for path in dirs:
            found = sorted(f for f in path.glob("shard_*.npz")
                           if not f.name.endswith(".tmp.npz"))
            if not found:
                raise FileNotFoundError(f"no expert data shards in {path}")
            files += found
        parts: dict[str, list] = {}
        ep_off = s_off = 0
        for f in files:
            with np.load(f, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
            if parts and set(d) != set(parts):  # a family's shards carry their scenarios
                raise ValueError(f"{f} is not stored as the shards before it (a family's data "
                                 "and a fixed scenario's cannot be read as one set)")
            d["episode"] = d["episode"] + ep_off
            d["prev"] = d["prev"] + s_off
            ep_off += len(d["seed"])
            s_off += len(d["agent"])
            for k, v in d.items():
                parts.setdefault(k, []).append(v)
        cat = {k: np.concatenate(v) for k, v in parts.items()}
        config = joined_config([json.loads((p / "config.json").read_text())
                                if (p / "config.json").exists() else {} for p in dirs], dirs)
        mu_th = None
        if "scenario" in cat:  # a family's data: each episode's own interest threshold
            mu_th = np.array([json.loads(str(s))["mu_th"] for s in cat["scenario"]],
                             dtype=np.float32)
        return cls(cat["nodes"], cat["neighbors"], cat["pos_enc"], cat["seed"], cat["episode"],
                   cat["agent"], cat["position"], cat["remaining"], cat["belief"], cat["prev"],
                   cat["actions"], cat["real"], config, mu_th)

    def frames(self, idx: np.ndarray, mu_th: float,
               beta: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Model inputs for samples idx: node feats (B, 2, N, 5), agent feats (B, 2, 4),
        frames oldest first (t-1, t). A family's data uses each episode's own mu_th. With
        `beta`, the nodes' interest margin as a sixth feature (observation.build_frame)."""
        out_nodes, out_agent = [], []
        for j in (self.prev[idx], idx):
            ep = self.episode[j]
            rel = self.nodes[ep] - self.position[j][:, None, :]
            belief = self.belief[j].astype(np.float32)
            mu = (self.episode_mu_th[ep] if self.episode_mu_th is not None
                  else np.full(len(j), mu_th, dtype=np.float32))
            cols = [rel, belief]
            if beta is not None:  # mean, std are the belief's first two columns
                margin = interest_margin(belief[..., 0], belief[..., 1], mu[:, None], beta)
                cols.append(margin[..., None])
            node = np.concatenate(cols, axis=-1)
            agent = np.column_stack([self.position[j], self.remaining[j], mu])
            out_nodes.append(node)
            out_agent.append(agent)
        return (np.stack(out_nodes, axis=1).astype(np.float32),
                np.stack(out_agent, axis=1).astype(np.float32))


def _collect_worker(args):
    scenario_dict, seed, expert, drawn, elite, belief_seen = args
    episode = collect_episode(Scenario(**scenario_dict), seed, expert, elite, belief_seen)
    if drawn:  # a family's episode keeps the scenario it was drawn (JSON, no pickle)
        episode["scenario"] = np.array(json.dumps(scenario_dict))
    return episode


def collect(out: Path, expert: str, scenario: Scenario, seeds: list[int], workers: int,
            max_minutes: float | None = None, shard_size: int = 50, progress=None,
            family=None, agents: int | None = None, elite: int = 0,
            belief_seen: str = "own") -> dict:
    """Collect expert episodes into shards, skipping seeds already collected. With a
    `family` (belief_service/core/family.py), each seed's scenario is drawn from it over
    `scenario` (the team size too, unless `agents`), and stored with its episode. `elite`:
    the search's best paths cloned beside each decision's walked one; `belief_seen`: the
    belief the frames store (collect_episode)."""
    import time
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from belief_service.transport.supervise import init_worker, pin_env

    out.mkdir(parents=True, exist_ok=True)
    write_config(out, {"expert": expert, "scenario": scenario.model_dump(), "seeds": seeds,
                       "horizon": HORIZON, "step": STEP, **({"elite": elite} if elite else {}),
                       **({"family": family.name} if family is not None else {}),
                       **({"belief_seen": belief_seen} if belief_seen != "own" else {})})
    have = done_seeds(out)
    todo = [s for s in seeds if s not in have]
    deadline = time.monotonic() + 60 * max_minutes if max_minutes else None
    pin_env()
    written, buffer = 0, []
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn"),
                             initializer=init_worker) as pool:
        sc = scenario.model_dump()
        if family is not None:
            from belief_service.core.family import Member

            member = Member(family.name, family=family)
        for i in range(0, len(todo), shard_size):
            if deadline is not None and time.monotonic() > deadline:
                break
            chunk = todo[i:i + shard_size]
            jobs = [(member.scenario(sc, s, agents), s, expert, True, elite, belief_seen)
                    if family is not None else (sc, s, expert, False, elite, belief_seen)
                    for s in chunk]
            buffer = list(pool.map(_collect_worker, jobs))
            save_shard(out, buffer)
            written += len(buffer)
            if progress is not None:
                progress(len(buffer))
    return {"collected": written, "skipped": len(seeds) - len(todo),
            "remaining": len(todo) - written}
