"""Where a sampling planner's chosen paths come from: at every decision, which source of
its scored paths (the network's proposals, its warm ones, random or warm walks, each
cross-entropy round) holds the best, and how far each source's own best is above it. A
source whose best is rarely chosen and far above the chosen one adds paths to score and
little else.

    python -m launcher.benches.sources --planner aid --agents 10 --seeds 110-114
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from agent_node.core.episode import run_episode
from agent_node.planners import make_planner
from belief_service.core.scenario import Scenario, parse_seeds


def tally(decisions: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per source, over decisions ({source: its best trace}): the share of decisions whose
    chosen path it holds (ties go to the first source), and its best's excess over the
    chosen one (relative: median and mean) on the decisions where it drew paths ("present":
    the share of those)."""
    drawn = {name for d in decisions for name in d}
    names = sorted(drawn,  # in the order the planner stacks them
                   key=lambda n: np.mean([list(d).index(n) for d in decisions if n in d]))
    out = {}
    for name in names:
        excess = [d[name] / min(d.values()) - 1.0 for d in decisions if name in d]
        chosen = sum(min(d, key=d.get) == name for d in decisions)
        out[name] = {"chosen": chosen / len(decisions), "present": len(excess) / len(decisions),
                     "excess_median": float(np.median(excess)),
                     "excess_mean": float(np.mean(excess))}
    return out


def sources(spec: str, scenario: Scenario, seeds: list[int]) -> dict:
    decisions: list[dict[str, float]] = []

    def seen(agent: int, obs, plan) -> None:
        if plan.info.get("sources"):  # a held plan scores nothing
            decisions.append(plan.info["sources"])

    for seed in seeds:
        planners = [make_planner(spec) for _ in range(scenario.agents)]
        run_episode(scenario, seed, planners, spec, on_decision=seen)
    if not decisions:
        raise SystemExit(f"--planner {spec!r} reports no sources (a sampling planner: aid, "
                         "shoot, a diffusion checkpoint)")
    return {"planner": spec, "agents": scenario.agents, "seeds": f"{seeds[0]}-{seeds[-1]}",
            "decisions": len(decisions), "sources": tally(decisions)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--planner", default="aid", help="a sampling planner's spec")
    ap.add_argument("--agents", type=int, default=3, help="team size")
    ap.add_argument("--seeds", default="100-104", help="episode seeds (validation: 100-199)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    args = ap.parse_args(argv)
    if args.agents < 1:
        ap.error("--agents must be >= 1")
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        ap.error(f"--seeds: {e}")
    torch.set_num_threads(1)
    result = sources(args.planner, Scenario(agents=args.agents), seeds)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{result['planner']}, {result['agents']} agents, seeds {result['seeds']}: "
          f"{result['decisions']} decisions")
    print(f"{'source':14s} {'drawn at':>9s} {'chosen':>7s} "
          f"{'its best over the chosen: median':>34s} {'mean':>7s}")
    for name, row in result["sources"].items():
        print(f"{name:14s} {row['present']:9.1%} {row['chosen']:7.1%} "
              f"{row['excess_median']:34.4f} {row['excess_mean']:7.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
