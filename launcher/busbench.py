"""Bus vs in-process, measured: `python -m launcher.busbench [--seeds 0-19] [--out DIR]`.

For each seed (rigtree, 3 agents, the full budget unless --budget says otherwise) it plays
the episode in-process (one thread, as `aid bench` does), on the bus in lockstep and on the
bus free-running, and reports:

- lockstep: whether the final trace equals the in-process one exactly;
- free-running: the final trace difference to in-process (mean, |mean|, range);
- messages and bytes each agent sent per episode, by key kind (from the stats queryables);
- intent latency, publish -> fused into a peer's table, p50/p95 (the Intent stamp);
- wall time: the monitor's episode time (start message -> last batch) and the launcher's
  whole run (router, spawning, tokens, episode, stopping) against the in-process episode;

and, once, that a 10-agent free-running run completes. Writes busbench.json to --out.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from launcher.bench import single_thread_env

single_thread_env()  # before numpy: the in-process episodes run on one thread, like the bench

import numpy as np  # noqa: E402

from agent_node.planners import make_planner  # noqa: E402
from belief_service.episode import run_episode  # noqa: E402
from belief_service.scenario import Scenario, parse_seeds  # noqa: E402
from launcher.run import RunConfig, run  # noqa: E402


def bus_episode(sc: Scenario, spec: str, seed: int, lockstep: bool, out: Path) -> dict:
    cfg = RunConfig(scenario=sc, planners={i: spec for i in range(sc.agents)}, seed=seed,
                    lockstep=lockstep, out=out, port=0, team=f"bb{seed}", timeout=600,
                    live=False)
    t0 = time.perf_counter()
    summary = run(cfg, console=_quiet())
    total = time.perf_counter() - t0
    record = json.loads((out / "record.jsonl").read_text().splitlines()[0])
    stats = json.loads((out / "stats.json").read_text())
    latencies = []
    for f in sorted((out / "agents").glob("agent-*.json")):
        latencies += json.loads(f.read_text()).get("fusion_latency_s", [])
    return {"summary": summary, "record": record, "stats": stats, "latencies": latencies,
            "launcher_s": total}


def _quiet():
    from rich.console import Console

    return Console(quiet=True)


def sent(stats: dict) -> dict:
    """Messages and bytes per agent per episode, by kind, averaged over the agents."""
    per = {}
    for c in stats.values():
        for k, v in c.items():
            if k.startswith(("sent.", "sent_bytes.")):
                per.setdefault(k, []).append(v)
    return {k: float(np.mean(v)) for k, v in sorted(per.items())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m launcher.busbench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0-19")
    ap.add_argument("--planner", default="rigtree")
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--budget", type=float, default=3.0)
    ap.add_argument("--big", type=int, default=10, help="team size of the one large run (0: skip)")
    ap.add_argument("--out", type=Path, default=Path("runs/busbench"))
    args = ap.parse_args(argv)
    sc = Scenario(agents=args.agents, budget=args.budget)
    rows = []
    for seed in parse_seeds(args.seeds):
        engine = run_episode(sc, seed, [make_planner(args.planner) for _ in range(sc.agents)],
                             planner_name=args.planner).record
        lock = bus_episode(sc, args.planner, seed, True, args.out / f"lockstep-{seed}")
        free = bus_episode(sc, args.planner, seed, False, args.out / f"free-{seed}")
        row = {"seed": seed, "engine_trace": engine["final_trace"],
               "engine_s": engine["wall_time_s"],
               "lockstep_trace": lock["record"]["final_trace"],
               "lockstep_exact": lock["record"]["final_trace"] == engine["final_trace"],
               "lockstep_episode_s": lock["record"]["wall_time_s"],
               "lockstep_launcher_s": lock["launcher_s"],
               "free_trace": free["record"]["final_trace"],
               "free_episode_s": free["record"]["wall_time_s"],
               "free_launcher_s": free["launcher_s"],
               "free_complete": free["record"]["complete"],
               "sent_per_agent": sent(free["stats"]), "latencies": free["latencies"]}
        rows.append(row)
        print(f"seed {seed}: engine {row['engine_trace']:.4f} ({row['engine_s']:.2f} s)  "
              f"lockstep {'exact' if row['lockstep_exact'] else row['lockstep_trace']} "
              f"({row['lockstep_episode_s']:.2f} s)  free {row['free_trace']:.4f} "
              f"({row['free_episode_s']:.2f} s)", flush=True)
    diff = np.array([r["free_trace"] - r["engine_trace"] for r in rows])
    lat = np.concatenate([r["latencies"] for r in rows]) * 1e3
    kinds = sorted({k for r in rows for k in r["sent_per_agent"]})
    report = {
        "planner": args.planner, "agents": args.agents, "budget": args.budget,
        "seeds": args.seeds,
        "lockstep_exact": f"{sum(r['lockstep_exact'] for r in rows)}/{len(rows)}",
        "free_minus_engine_trace": {"mean": float(diff.mean()),
                                    "mean_abs": float(np.abs(diff).mean()),
                                    "min": float(diff.min()), "max": float(diff.max()),
                                    "engine_mean": float(np.mean([r["engine_trace"]
                                                                  for r in rows])),
                                    "free_mean": float(np.mean([r["free_trace"]
                                                                for r in rows]))},
        "sent_per_agent_per_episode": {k: float(np.mean([r["sent_per_agent"].get(k, 0)
                                                         for r in rows])) for k in kinds},
        "intent_latency_ms": {"p50": float(np.percentile(lat, 50)),
                              "p95": float(np.percentile(lat, 95)), "n": int(len(lat))},
        "wall_s_mean": {k: float(np.mean([r[k] for r in rows])) for k in
                        ("engine_s", "lockstep_episode_s", "lockstep_launcher_s",
                         "free_episode_s", "free_launcher_s")},
        "rows": rows,
    }
    if args.big:
        big = Scenario(agents=args.big, budget=args.budget)
        b = bus_episode(big, args.planner, 0, False, args.out / f"free-{args.big}-agents")
        report["big_run"] = {"agents": args.big, "complete": b["record"]["complete"],
                             "final_trace": b["record"]["final_trace"],
                             "episode_s": b["record"]["wall_time_s"],
                             "launcher_s": b["launcher_s"],
                             "dead": b["record"]["dead_agents"],
                             "hung": b["record"]["hung_agents"]}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "busbench.json").write_text(json.dumps(report, indent=2))
    print(json.dumps({k: v for k, v in report.items() if k != "rows"}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
