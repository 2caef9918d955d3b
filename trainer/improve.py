"""Policy improvement by search (expert iteration): clone what a search does into the network
that proposes its candidates, and repeat while validation improves.

A round: the search expert (a planner spec; `{policy}` in it stands for the current
policy's checkpoint, so the search can be the network's own proposals, many of them) plays
`episodes` episodes on fresh policy-improvement seeds and its executed paths are recorded as
expert data; the current policy is behaviour-cloned on them, starting from its own weights;
the result is scored on validation seeds. The next round starts from it if it scored better,
else the loop stops and the best round's policy is the result. Every round's data, scale and
scores go in `rounds.jsonl`, one line a round, the training curve of the model card.

Each stage resumes: data shards skip collected seeds, behaviour cloning continues from its
`train_state.pt`, and a round whose line is in `rounds.jsonl` is not run again.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from agent_node.policy.planning import PlanningConfig
from belief_service.core import atomic
from belief_service.core.scenario import DPPO_SEEDS, Scenario

ROUNDS_FILE = "rounds.jsonl"
BASELINE_FILE = "baseline.json"


@dataclass
class ImproveConfig:
    expert: str = "shoot@candidates=256"  # the search; '{policy}': the current checkpoint
    rounds: int = 2
    episodes: int = 200  # expert episodes a round
    elite: int = 0  # the search's best planned paths cloned beside each walked one
    first_seed: int = DPPO_SEEDS.start  # round r collects first_seed + (r - 1) * episodes ...
    workers: int = 2
    preset: str = "cpu"
    bc_steps: int = 1000
    bc_batch: int = 128
    bc_lr: float = 1e-4
    bc_warmup: int = 50
    validation_seeds: list[int] = field(default_factory=lambda: list(range(100, 140)))
    planning: PlanningConfig | None = None  # the checkpoint's planning block (None: init's)
    max_minutes: float | None = None

    def to_dict(self) -> dict:
        return asdict(self) | {"planning": self.planning and self.planning.to_dict()}


def round_seeds(cfg: ImproveConfig, r: int) -> list[int]:
    start = cfg.first_seed + (r - 1) * cfg.episodes
    seeds = list(range(start, start + cfg.episodes))
    if seeds[-1] >= DPPO_SEEDS.stop:
        raise ValueError(f"round {r} would use seeds up to {seeds[-1]}, beyond the "
                         f"policy-improvement range {DPPO_SEEDS.start}-{DPPO_SEEDS.stop - 1}")
    return seeds


def done_rounds(out: Path) -> list[dict]:
    path = out / ROUNDS_FILE
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def imitation_loss(ckpt: Path, data_dir: Path, preset: str, seed: int = 0) -> float:
    """The checkpoint's denoising loss on the held-out episodes of data_dir (the split
    behaviour cloning holds out), with fixed noise: what a round must lower."""
    from agent_node.policy.checkpoint import load_checkpoint
    from trainer.bc import Batches, held_out, val_loss
    from trainer.expert_data import ExpertData

    data = ExpertData.load(data_dir)
    policy = load_checkpoint(ckpt)
    mu_th = float(data.config.get("scenario", {}).get("mu_th", 0.4))
    _, val_idx = held_out(data, seed)
    batches = Batches(data, policy.config, mu_th, "cpu")
    return val_loss(policy.ddpm, policy.encoder, policy.denoiser, batches, val_idx)


def improve(init: Path, out: Path, scenario: Scenario, cfg: ImproveConfig,
            log=print) -> dict:
    """Run the rounds not yet in out/rounds.jsonl; returns the best round's summary."""
    from agent_node.policy.checkpoint import load_checkpoint
    from trainer.bc import BCConfig, train_bc
    from trainer.expert_data import collect

    out.mkdir(parents=True, exist_ok=True)
    config_file = out / "config.json"
    want = {"init": str(init), "scenario": scenario.model_dump(), **cfg.to_dict()}
    if config_file.exists():
        have = json.loads(config_file.read_text())
        for key in ("init", "expert", "scenario", "episodes", "first_seed", "preset"):
            if have.get(key) != want.get(key):
                raise ValueError(f"{out} holds rounds of another {key} ({have.get(key)!r}); "
                                 "use a new --out")
    atomic.write_text(config_file, json.dumps(want, indent=2))
    deadline = time.monotonic() + 60 * cfg.max_minutes if cfg.max_minutes else None
    rows = done_rounds(out)
    planning = cfg.planning or load_checkpoint(init).planning
    policy, best = init, None
    if rows:  # resume: continue from the best round so far
        best = min(rows, key=lambda r: r["validation"]["trace_mean"])
        policy = Path(best["checkpoint"]) if best["accepted"] else init
    baseline_file = out / BASELINE_FILE  # the initial policy's score, kept across resumes
    if baseline_file.exists():
        baseline = json.loads(baseline_file.read_text())
    else:
        baseline = validate(init, planning, scenario, cfg.validation_seeds)
        atomic.write_text(baseline_file, json.dumps(baseline))
        log(f"improve: the initial policy scores {baseline['trace_mean']:.2f} on validation")
    for r in range(len(rows) + 1, cfg.rounds + 1):
        if rows and not rows[-1]["accepted"]:
            break  # the last round did not improve: stop where the best one left off
        if deadline is not None and time.monotonic() > deadline:
            log("improve: out of time")
            break
        started = time.time()
        rdir = out / f"round_{r}"
        expert = cfg.expert.replace("{policy}", str(policy))
        seeds = round_seeds(cfg, r)
        log(f"improve: round {r}: {len(seeds)} episodes of {expert}")
        collect(rdir / "data", expert, scenario, seeds, cfg.workers, elite=cfg.elite)
        before = imitation_loss(policy, rdir / "data", cfg.preset)
        bc = BCConfig(preset=cfg.preset, steps=cfg.bc_steps, batch=cfg.bc_batch, lr=cfg.bc_lr,
                      warmup=cfg.bc_warmup, eval_every=max(1, cfg.bc_steps // 5),
                      eval_seeds=[], planning=planning, init=policy)
        summary = train_bc(rdir / "data", rdir / "bc", bc, resume=True)
        ckpt = rdir / "bc" / "last"
        after = imitation_loss(ckpt, rdir / "data", cfg.preset)
        validation = validate(ckpt, planning, scenario, cfg.validation_seeds)
        prior = best["validation"]["trace_mean"] if best else baseline["trace_mean"]
        accepted = validation["trace_mean"] < prior
        row = {"round": r, "expert": expert, "seeds": f"{seeds[0]}-{seeds[-1]}",
               "episodes": len(seeds), "samples": summary["samples"],
               "expert_trace_mean": expert_trace(rdir / "data"),
               "bc_steps": summary["steps"], "imitation_loss_before": before,
               "imitation_loss_after": after, "validation": validation,
               "baseline": baseline, "accepted": accepted, "checkpoint": str(ckpt),
               "wall_time_s": time.time() - started}
        rows.append(row)
        atomic.write_text(out / ROUNDS_FILE, "".join(json.dumps(x) + "\n" for x in rows))
        log(f"improve: round {r}: imitation loss {before:.4f} -> {after:.4f}, validation "
            f"{validation['trace_mean']:.2f} (before {prior:.2f}), "
            f"{'kept' if accepted else 'not kept'}")
        if accepted:
            best, policy = row, ckpt
    return {"rounds": rows, "best": best, "baseline": baseline,
            "checkpoint": str(policy)}


def validate(ckpt: Path, planning: PlanningConfig, scenario: Scenario,
             seeds: list[int]) -> dict:
    """Mean final trace of the checkpoint's team, planning with `planning`, on seeds."""
    from agent_node.core.episode import run_episode
    from agent_node.planners.diffusion import DiffusionPlanner
    from agent_node.policy.checkpoint import load_checkpoint

    policy = replace(load_checkpoint(ckpt), planning=planning)
    traces = []
    for s in seeds:
        planners = [DiffusionPlanner(policy, "diffusion") for _ in range(scenario.agents)]
        traces.append(run_episode(scenario, s, planners, "diffusion").record["final_trace"])
    return {"seeds": f"{seeds[0]}-{seeds[-1]}" if seeds else "", "agents": scenario.agents,
            "trace_mean": float(np.mean(traces)), "trace_std": float(np.std(traces)),
            "traces": traces}


def expert_trace(data_dir: Path) -> float:
    """Mean final trace of the expert's own episodes in a data directory."""
    traces = []
    for f in sorted(Path(data_dir).glob("shard_*.npz")):
        if not f.name.endswith(".tmp.npz"):
            with np.load(f, allow_pickle=False) as z:
                traces.extend(float(t) for t in z["final_trace"])
    return float(np.mean(traces)) if traces else float("nan")
