"""How a decision's cost grows: `python -m launcher.benches.costbench`.

Runs whole episodes in this process, on one thread, and reports the median CPU time a
decision takes (the thread's own, robust on a shared machine), its wall time and the wall
time of its parts (observation, encoder, denoise, score, tree) against the team size
(budget fixed) and against the budget (team fixed), per planner and scoring path, with a
power law t = a x^b fitted to each curve (least squares in log-log). Validation seeds only
by default: a cost figure selects nothing, but it need not touch the test seeds either.

    python -m launcher.benches.costbench --planners greedy,rigtree,aid --agents 3,5,10,20,50 \
        --budgets 3,6,9,12 --seeds 100 --out DIR

writes DIR/costbench.json; `aid plot --bench DIR` draws it. `--csv FILE` writes one row
an episode (launcher/benches/growth.py), the form docs/bench keeps; `aid plot --bench FILE` draws
it with each exponent's interval. `--scoring reference,fast` measures the earlier scoring
path beside the current one in the same run (the ratio is the figure that counts on a
loaded machine). Whole episodes, not a few decisions of each: a decision's cost depends on
how far into the episode it is (the belief's size, the peers' unwalked plans).
"""

from __future__ import annotations

from belief_service.transport.supervise import pin_threads

pin_threads()  # one BLAS and torch thread, before numpy loads (docs/DESIGN.md)

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from launcher.benches.growth import all_curves, write_csv  # noqa: E402

FILE = "costbench.json"
SCORINGS = ("fast", "reference")


def episode_cost(spec: str, agents: int, budget: float, seed: int, scoring: str) -> dict:
    """One episode: median seconds a decision, its parts' medians, decisions, final trace."""
    from agent_node.core.episode import run_episode
    from agent_node.planners import make_planner
    from belief_service.core.metric import SCORING_ENV
    from belief_service.core.scenario import Scenario

    if scoring not in SCORINGS:
        raise ValueError(f"--scoring {scoring!r}: choose from {', '.join(SCORINGS)}")
    before = os.environ.get(SCORING_ENV)
    os.environ[SCORING_ENV] = scoring
    try:
        sc = Scenario(agents=agents, budget=budget)
        planners = [make_planner(spec) for _ in range(agents)]
        cpu: list[float] = []
        sizes: list[tuple[int, int]] = []
        for p in planners:
            p.warm_up()
            p.plan = cpu_timed(p.plan, cpu, sizes)
        t0 = time.perf_counter()
        rec = run_episode(sc, seed, planners, planner_name=spec).record
        wall = time.perf_counter() - t0
    finally:
        if before is None:
            os.environ.pop(SCORING_ENV, None)
        else:
            os.environ[SCORING_ENV] = before
    decisions = rec["decisions"]
    parts: dict[str, list[float]] = {}
    for d in decisions:
        for k, v in d["timings"].items():
            parts.setdefault(k, []).append(v)
    return {"planner": spec, "scoring": scoring, "agents": agents, "budget": budget,
            "seed": seed, "decisions": len(decisions), "final_trace": rec["final_trace"],
            "episode_s": wall,
            "decision_ms": 1e3 * statistics.median(d["seconds"] for d in decisions),
            "decision_cpu_ms": 1e3 * statistics.median(cpu),
            "measurements": statistics.median(n for n, _ in sizes),
            "peer_points": statistics.median(p for _, p in sizes),
            "parts_ms": {k: 1e3 * statistics.median(v) for k, v in parts.items()}}


def cpu_timed(plan, into: list[float], sizes: list[tuple[int, int]] | None = None):
    """plan, recording the CPU seconds of this thread each call takes (on a shared machine
    the wall clock also counts the time other processes held the core) and, into `sizes`,
    the belief's measurements and the peers' planned points it decided on."""
    from agent_node.core.planner import peer_virtual_points

    def timed(obs):
        t0 = time.thread_time()
        out = plan(obs)
        into.append(time.thread_time() - t0)
        if sizes is not None:
            sizes.append((obs.belief.n, len(peer_virtual_points(obs.peers))))
        return out

    return timed


def run(specs, agents, budgets, seeds, scorings, fixed_agents=3, fixed_budget=3.0,
        progress=print, on_rows=None) -> dict:
    """The whole measurement: team-size curves at fixed_budget, budget curves at
    fixed_agents. Jobs run seed by seed and size by size across planners and scorings, so a
    drift of the machine's speed touches every curve alike. `on_rows(result)` after each
    episode (a stopped run keeps what it measured)."""
    jobs = [("agents", n, fixed_budget) for n in agents]
    jobs += [("budget", fixed_agents, float(b)) for b in budgets]
    for spec in specs:  # imports, tracing and first-call costs, outside the figures
        for scoring in scorings:
            episode_cost(spec, fixed_agents, min(0.5, fixed_budget), seeds[0], scoring)
    rows = []
    for seed in seeds:
        for axis, n, budget in jobs:
            for spec in specs:
                for scoring in scorings:
                    r = episode_cost(spec, n, budget, seed, scoring)
                    r["axis"] = axis
                    rows.append(r)
                    if on_rows is not None:
                        on_rows(summary(rows, fixed_agents, fixed_budget))
                    progress(f"{spec:>22s} {scoring:9s} agents {n:3d} budget {budget:4.1f} "
                             f"seed {seed}: {r['decision_ms']:8.2f} ms a decision "
                             f"({r['decision_cpu_ms']:.2f} CPU) "
                             f"({r['decisions']} decisions, {r['episode_s']:.1f} s)")
    return summary(rows, fixed_agents, fixed_budget)


def summary(rows: list[dict], fixed_agents: int, fixed_budget: float) -> dict:
    return {"rows": rows, "curves": all_curves(rows),
            "fixed": {"agents": fixed_agents, "budget": fixed_budget}}


def main(argv=None) -> None:
    from belief_service.core.atomic import write_text as atomic_write_text
    from belief_service.core.scenario import parse_seeds
    from launcher.benches.bench import git_revision, machine

    ap = argparse.ArgumentParser(prog="python -m launcher.benches.costbench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--planners", default="greedy,rigtree,aid", help="comma-separated specs")
    ap.add_argument("--agents", default="3,5,10,20,50", help="team sizes (budget fixed)")
    ap.add_argument("--budgets", default="3,6,9,12", help="budgets (team fixed; '' none)")
    ap.add_argument("--fixed-agents", type=int, default=3, help="team of the budget curve")
    ap.add_argument("--fixed-budget", type=float, default=3.0, help="budget of the team curve")
    ap.add_argument("--seeds", default="100", help="seeds (default: one validation seed)")
    ap.add_argument("--scoring", default="fast", help="scoring paths: fast, reference or both")
    ap.add_argument("--out", type=Path, help="directory for costbench.json")
    ap.add_argument("--csv", type=Path, help="also (or only) one row an episode, in this CSV")
    a = ap.parse_args(argv)
    if a.out is None and a.csv is None:
        ap.error("give --out DIR (costbench.json), --csv FILE, or both")
    from agent_node.planners import split_specs

    def ints(text: str, flag: str, kind=int) -> list:
        if not text.strip():
            return []  # that curve is not measured
        try:
            vals = [kind(v) for v in text.split(",") if v.strip()]
        except ValueError:
            ap.error(f"{flag} {text!r}: a comma-separated list of numbers")
        if min(vals) <= 0:
            ap.error(f"{flag} {text!r}: give positive values")
        return vals

    try:
        seeds = parse_seeds(a.seeds)
    except ValueError as e:
        ap.error(f"--seeds: {e}")
    scorings = [s.strip() for s in a.scoring.split(",") if s.strip()]
    bad = [s for s in scorings if s not in SCORINGS]
    if bad or not scorings:
        ap.error(f"--scoring {a.scoring!r}: choose from {', '.join(SCORINGS)}")
    specs = split_specs(a.planners)
    from agent_node.planners import parse_spec

    for s in specs:
        try:
            parse_spec(s)
        except ValueError as e:
            ap.error(f"--planners: {e}")
    meta = {"command": ["python", "-m", "launcher.benches.costbench",
                        *(sys.argv[1:] if argv is None else argv)],
            "git_revision": git_revision(), "machine": machine(),
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "threads": 1}
    for d in (a.out, a.csv.parent if a.csv else None):
        if d is not None:
            d.mkdir(parents=True, exist_ok=True)

    def write(result: dict) -> None:
        if a.out is not None:
            atomic_write_text(a.out / FILE, json.dumps({**result, **meta}, indent=1) + "\n")
        if a.csv is not None:
            write_csv(a.csv, result["rows"])

    result = run(specs, ints(a.agents, "--agents"), ints(a.budgets, "--budgets", float),
                 seeds, scorings, a.fixed_agents, a.fixed_budget, on_rows=write)
    write(result)
    for c in result["curves"]:
        f = c["fit"]
        print(f"{c['planner']:>22s} {c['scoring']:9s} vs {c['axis']:6s}: "
              + "  ".join(f"{x:g}:{t:.1f}" for x, t in zip(c["x"], c["decision_cpu_ms"],
                                                          strict=True))
              + f"  CPU ms  ~ x^{f['b']:.2f} [{f['lo']:.2f}, {f['hi']:.2f}]")
    for path in (a.out / FILE if a.out else None, a.csv):
        if path is not None:
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
