"""The team users run against the engine we measure: `python -m launcher.benches.busbench`.

For every planner, team size and seed it plays the episode in-process (one thread, as
`aid bench` does) and on the bus in each of `--orders`: `lockstep` (must equal the engine
exactly), `sequential` (the free-running default) and `async` (the old free-running order),
and reports per (planner, agents, order):

- the final trace against the engine's on the same seeds: paired mean difference with a
  bootstrap 95% CI, also relative to the engine's mean; lockstep: how many were exact;
- what the order costs: seconds each decision waited for the peers before it (mean, p95,
  and per agent per episode), and how often the deadline ran out;
- messages and bytes each agent sent per episode (stats queryables), intent latency
  publish -> fused (p50/p95), episode and launcher wall time, peak memory per process;

and, with `--repeat R`, R more runs of one seed (`--repeat-seed`) per planner and team
size and free-running order: the spread of what one user would see run after run.

Rows are appended to OUT/rows.jsonl as they finish (a rerun skips the rows already there,
so `--max-minutes` and a restart lose nothing); OUT/busbench.json and OUT/busbench.md hold
the summary. Examples:

    python -m launcher.benches.busbench --planners greedy,rigtree,diffusion-ft --agents 3,5,10 \\
        --seeds 0-19 --orders sequential,lockstep --repeat 5 --out runs/busbench
    python -m launcher.benches.busbench --planners greedy --agents 20,50 --seeds 0-2 \\
        --orders sequential --out runs/busbench-scale
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from belief_service.transport.supervise import pin_env

pin_env()  # before numpy: the in-process episodes run on one thread, like the bench

import numpy as np  # noqa: E402

from agent_node.core.episode import run_episode  # noqa: E402
from agent_node.planners import make_planner, parse_spec  # noqa: E402
from belief_service.core.scenario import Scenario, parse_seeds  # noqa: E402
from launcher.benches.bench import git_revision, machine  # noqa: E402
from launcher.run import RunConfig, run  # noqa: E402

ORDERS = ("lockstep", "sequential", "async")


def bus_episode(sc: Scenario, spec: str, seed: int, order: str, out: Path,
                deadline: float = 2.0) -> dict:
    """One `aid run` of the team; the record, counters and costs that the bench reports."""
    cfg = RunConfig(scenario=sc, planners={i: spec for i in range(sc.agents)}, seed=seed,
                    lockstep=order == "lockstep",
                    order="sequential" if order == "lockstep" else order,
                    order_deadline=deadline, out=out, port=0, team=f"bb{seed}",
                    timeout=max(900.0, 40.0 * sc.agents),  # 50 agents took 11.5 min here
                    live=False, command=sys.argv)
    t0 = time.perf_counter()
    summary = run(cfg, console=_quiet())
    total = time.perf_counter() - t0
    record = json.loads((out / "record.jsonl").read_text().splitlines()[0])
    stats = json.loads((out / "stats.json").read_text())
    latencies = []
    for f in sorted((out / "agents").glob("agent-*.json")):
        latencies += json.loads(f.read_text()).get("fusion_latency_s", [])
    waits = [d["wait_s"] for d in record["decisions"] if d.get("wait_s") is not None]
    mem = summary.get("peak_memory_mb", {})
    agent_mem = [v for k, v in mem.items() if k.startswith("agent-")]
    shared = summary.get("shared_memory_mb", {})
    agent_pss = [v["pss"] for k, v in shared.items() if k.startswith("agent-")]
    agent_uss = [v["uss"] for k, v in shared.items() if k.startswith("agent-")]
    return {"trace": record["final_trace"], "complete": record["complete"],
            "episode_s": record["wall_time_s"], "launcher_s": total,
            "decisions": len(record["decisions"]),
            "wait_s": waits,
            "deadline_missed": sum(1 for d in record["decisions"] if d.get("order_missed")),
            "sent_per_agent": sent(stats), "costs": costs(stats),
            "latency_ms": [x * 1e3 for x in latencies],
            "agent_peak_mb": float(np.mean(agent_mem)) if agent_mem else None,
            "agent_pss_mb": float(np.mean(agent_pss)) if agent_pss else None,
            "agent_uss_mb": float(np.mean(agent_uss)) if agent_uss else None,
            "team_pss_mb": sum(v["pss"] for v in shared.values()) if shared else None,
            "peak_mb": mem, "shared_mb": shared, "paths": record["paths"]}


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


COST_PREFIXES = ("cpu_us.", "wall_us.", "cpu_ms.", "recv_bytes.", "sent_bytes.", "order.",
                 "stream.", "fuse.", "decisions", "rss_peak_kb")


def costs(stats: dict) -> dict:
    """Where an agent process's time went (its always-on cost counters), averaged over
    the agents: CPU per part, wall time waiting and moving, wake-ups, bytes in and out."""
    per: dict[str, list] = {}
    for c in stats.values():
        for k, v in c.items():
            if k.startswith(COST_PREFIXES):
                per.setdefault(k, []).append(v)
    return {k: float(np.mean(v)) for k, v in sorted(per.items())}


SPLIT = ("decode", "verify", "apply", "wait", "fuse", "plan", "move", "publish")


def split_markdown(rows: list[dict]) -> str:
    """Per (planner, agents, order): an agent's CPU seconds an episode by part, its wall
    time waiting, wake-ups per decision, bytes in and out, peak memory."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r["repeat"] is None and r.get("costs"):
            groups.setdefault((r["planner"], r["agents"], r["order"]), []).append(r)
    head = ["planner", "agents", "order", "episode (s)", "process CPU (s)", "startup CPU (s)",
            *[f"{p} CPU (s)" for p in SPLIT], "wait wall (s)", "wake-ups/decision",
            "notifies/decision", "MB in", "MB out", "peak MB"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (planner, agents, order), rs in sorted(groups.items()):
        def m(key, scale=1.0, rs=rs):
            return float(np.mean([r["costs"].get(key, 0.0) for r in rs])) * scale

        dec = max(m("decisions"), 1.0)
        recv = sum(m(k) for k in {k for r in rs for k in r["costs"] if k.startswith("recv_b")})
        out = sum(m(k) for k in {k for r in rs for k in r["costs"] if k.startswith("sent_b")})
        cells = [planner, agents, order, f"{np.mean([r['episode_s'] for r in rs]):.2f}",
                 f"{m('cpu_ms.process', 1e-3):.2f}", f"{m('cpu_ms.startup', 1e-3):.2f}",
                 *[f"{m(f'cpu_us.{p}', 1e-6):.2f}" for p in SPLIT],
                 f"{m('wall_us.wait', 1e-6):.2f}", f"{m('order.wakeups') / dec:.1f}",
                 f"{m('stream.notifies') / dec:.1f}", f"{recv / 2**20:.2f}",
                 f"{out / 2**20:.3f}", f"{m('rss_peak_kb', 1 / 1024):.0f}"]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def identical_paths(paths: list) -> bool:
    """Whether every agent walked the same vertices (a collapsed team)."""
    return all(p == paths[0] for p in paths[1:])


def bootstrap_ci(x: np.ndarray, n_boot: int = 10000) -> list[float]:
    rng = np.random.default_rng(0)
    boots = x[rng.integers(0, len(x), size=(n_boot, len(x)))].mean(axis=1)
    return [float(v) for v in np.percentile(boots, [2.5, 97.5])]


def summarize(rows: list[dict]) -> list[dict]:
    """One line per (planner, agents, order) over the seed rows (repeats excluded)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r["repeat"] is None:
            groups.setdefault((r["planner"], r["agents"], r["order"]), []).append(r)
    out = []
    for (planner, agents, order), rs in sorted(groups.items()):
        eng = np.array([r["engine_trace"] for r in rs])
        bus = np.array([r["trace"] for r in rs])
        diff = bus - eng
        waits = np.concatenate([r["wait_s"] for r in rs]) if rs else np.zeros(0)
        lat = np.concatenate([r["latency_ms"] for r in rs])
        line = {"planner": planner, "agents": agents, "order": order, "seeds": len(rs),
                "engine_mean": float(eng.mean()), "bus_mean": float(bus.mean()),
                "diff_mean": float(diff.mean()), "diff_ci95": bootstrap_ci(diff),
                "complete": sum(r["complete"] for r in rs),
                "exact": sum(r["trace"] == r["engine_trace"] for r in rs),
                "identical_paths": sum(r["identical_paths"] for r in rs),
                "wait_ms_mean": float(waits.mean() * 1e3) if len(waits) else 0.0,
                "wait_ms_p95": float(np.percentile(waits, 95) * 1e3) if len(waits) else 0.0,
                "wait_s_per_agent": float(np.mean([sum(r["wait_s"]) / agents for r in rs])),
                "deadline_missed": sum(r["deadline_missed"] for r in rs),
                "decisions": sum(r["decisions"] for r in rs),
                "engine_s": float(np.mean([r["engine_s"] for r in rs])),
                "engine_cpu_s": _mean([r.get("engine_cpu_s") for r in rs]),
                "episode_s": float(np.mean([r["episode_s"] for r in rs])),
                "launcher_s": float(np.mean([r["launcher_s"] for r in rs])),
                "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else None,
                "latency_ms_p95": float(np.percentile(lat, 95)) if len(lat) else None,
                "sent_per_agent": {k: float(np.mean([r["sent_per_agent"].get(k, 0)
                                                     for r in rs]))
                                   for k in sorted({k for r in rs for k in r["sent_per_agent"]})},
                "agent_peak_mb": _mean([r["agent_peak_mb"] for r in rs]),
                **{k: _mean([r.get(k) for r in rs])
                   for k in ("agent_pss_mb", "agent_uss_mb", "team_pss_mb")}}
        line["diff_rel"] = line["diff_mean"] / line["engine_mean"]
        line["diff_rel_ci95"] = [v / line["engine_mean"] for v in line["diff_ci95"]]
        out.append(line)
    return out


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def spread(rows: list[dict]) -> list[dict]:
    """Repeated runs of one seed: what a user sees run after run."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r["repeat"] is not None:
            groups.setdefault((r["planner"], r["agents"], r["order"], r["seed"]), []).append(r)
    out = []
    for (planner, agents, order, seed), rs in sorted(groups.items()):
        t = np.array([r["trace"] for r in rs])
        out.append({"planner": planner, "agents": agents, "order": order, "seed": seed,
                    "runs": len(rs), "engine": rs[0]["engine_trace"], "mean": float(t.mean()),
                    "std": float(t.std()), "min": float(t.min()), "max": float(t.max())})
    return out


def markdown(summary: list[dict], spreads: list[dict]) -> str:
    lines = ["| planner | agents | order | seeds | in-process | bus | bus - in-process "
             "[95% CI] | relative | exact | identical paths | wait/decision mean, p95 (ms) "
             "| deadline missed | episode (s) | msgs/agent | peak MB/agent | PSS, USS MB/agent "
             "| team PSS MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lo, hi = s["diff_ci95"]
        rlo, rhi = s["diff_rel_ci95"]
        msgs = sum(v for k, v in s["sent_per_agent"].items() if k.startswith("sent."))
        mb = f"{s['agent_peak_mb']:.0f}" if s["agent_peak_mb"] else "-"
        pss = (f"{s['agent_pss_mb']:.0f}, {s['agent_uss_mb']:.0f}"
               if s.get("agent_pss_mb") else "-")
        team = f"{s['team_pss_mb']:.0f}" if s.get("team_pss_mb") else "-"
        lines.append(
            f"| {s['planner']} | {s['agents']} | {s['order']} | {s['seeds']} | "
            f"{s['engine_mean']:.1f} | {s['bus_mean']:.1f} | {s['diff_mean']:+.1f} "
            f"[{lo:+.1f}, {hi:+.1f}] | {s['diff_rel']:+.0%} [{rlo:+.0%}, {rhi:+.0%}] | "
            f"{s['exact']}/{s['seeds']} | {s['identical_paths']}/{s['seeds']} | "
            f"{s['wait_ms_mean']:.0f}, {s['wait_ms_p95']:.0f} | "
            f"{s['deadline_missed']}/{s['decisions']} | {s['episode_s']:.2f} "
            f"(engine {s['engine_s']:.2f}) | {msgs:.0f} | {mb} | {pss} | {team} |")
    if spreads:
        lines += ["", "| planner | agents | order | seed | runs | in-process | bus mean +- sd "
                  "| min | max |", "|---|---|---|---|---|---|---|---|---|"]
        for s in spreads:
            lines.append(f"| {s['planner']} | {s['agents']} | {s['order']} | {s['seed']} | "
                         f"{s['runs']} | {s['engine']:.1f} | {s['mean']:.1f} +- {s['std']:.1f}"
                         f" | {s['min']:.1f} | {s['max']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m launcher.benches.busbench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--planners", default="rigtree", help="planner specs, comma-separated")
    ap.add_argument("--agents", default="3", help="team sizes, comma-separated")
    ap.add_argument("--seeds", default="0-19")
    ap.add_argument("--orders", default="lockstep,sequential",
                    help=f"bus orders to run, from {', '.join(ORDERS)}")
    ap.add_argument("--deadline", type=float, default=2.0, help="sequential order deadline (s)")
    ap.add_argument("--repeat", type=int, default=0,
                    help="extra runs of --repeat-seed per planner, size and free-running order")
    ap.add_argument("--repeat-seed", type=int, default=0)
    ap.add_argument("--budget", type=float, default=3.0)
    ap.add_argument("--max-minutes", type=float, default=None)
    ap.add_argument("--keep-runs", action="store_true", help="keep every run directory")
    ap.add_argument("--out", type=Path, default=Path("runs/busbench"))
    args = ap.parse_args(argv)
    try:
        planners = [s.strip() for s in args.planners.split(",") if s.strip()]
        for spec in planners:
            parse_spec(spec)
        sizes = [int(a) for a in args.agents.split(",")]
        if any(a < 1 for a in sizes):
            raise ValueError("team sizes must be at least 1")
        seeds = parse_seeds(args.seeds)
        orders = [o.strip() for o in args.orders.split(",")]
        bad = [o for o in orders if o not in ORDERS]
        if bad:
            raise ValueError(f"unknown order {bad[0]!r} (choose from {', '.join(ORDERS)})")
    except ValueError as e:
        ap.error(str(e))
    args.out.mkdir(parents=True, exist_ok=True)
    rows_path = args.out / "rows.jsonl"
    rows = [json.loads(x) for x in rows_path.read_text().splitlines()] if rows_path.exists() \
        else []
    done = {(r["planner"], r["agents"], r["order"], r["seed"], r["repeat"]) for r in rows}
    t_end = None if args.max_minutes is None else time.monotonic() + 60 * args.max_minutes
    jobs = [(p, n, s, o, None) for p in planners for n in sizes for s in seeds for o in orders]
    jobs += [(p, n, args.repeat_seed, o, k) for p in planners for n in sizes
             for o in orders if o != "lockstep" for k in range(args.repeat)]
    engine: dict[tuple, dict] = {}
    for planner, n, seed, order, rep in jobs:
        if (planner, n, order, seed, rep) in done:
            continue
        if t_end is not None and time.monotonic() > t_end:
            print("--max-minutes reached; rerun the same command to continue", flush=True)
            break
        sc = Scenario(agents=n, budget=args.budget)
        if (planner, n, seed) not in engine:
            cpu = time.process_time()
            rec = run_episode(sc, seed, [make_planner(planner) for _ in range(n)],
                              planner_name=planner).record
            # Its CPU too: on a shared machine the wall time moves with the load (a 50-agent
            # episode took 5.5 s and 11.7 s minutes apart), the CPU much less.
            engine[(planner, n, seed)] = {"trace": rec["final_trace"], "s": rec["wall_time_s"],
                                          "cpu_s": time.process_time() - cpu}
        e = engine[(planner, n, seed)]
        name = f"{planner.replace(':', '_').replace('/', '_')}-{n}-{order}-{seed}" + (
            "" if rep is None else f"-r{rep}")
        run_dir = args.out / "runs" / name
        b = bus_episode(sc, planner, seed, order, run_dir, args.deadline)
        row = {"planner": planner, "agents": n, "seed": seed, "order": order, "repeat": rep,
               "engine_trace": e["trace"], "engine_s": e["s"], "engine_cpu_s": e["cpu_s"],
               "identical_paths": identical_paths(b.pop("paths")), **b}
        rows.append(row)
        with open(rows_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        if not args.keep_runs:
            shutil.rmtree(run_dir, ignore_errors=True)
        print(f"{planner} n={n} seed {seed} {order}{'' if rep is None else f' r{rep}'}: "
              f"engine {e['trace']:.3f}  bus {b['trace']:.3f}  "
              f"{'complete' if b['complete'] else 'INCOMPLETE'}  episode {b['episode_s']:.2f} s"
              f"  waits {sum(b['wait_s']):.2f} s  missed {b['deadline_missed']}", flush=True)
    summary, spreads = summarize(rows), spread(rows)
    report = {"command": sys.argv, "git_revision": git_revision(),
              "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "machine": machine(), "deadline_s": args.deadline, "summary": summary,
              "spread": spreads}
    (args.out / "busbench.json").write_text(json.dumps(report, indent=2))
    md = markdown(summary, spreads) + "\n\n" + split_markdown(rows)
    (args.out / "busbench.md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
