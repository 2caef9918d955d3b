"""`aid bench`: planners x team sizes x seeds, in-process, on spawned workers.

Each worker process sets torch and BLAS threads to 1 before numpy loads, so a bench
episode measures one thread, as docs/DESIGN.md asks; `bench.json` says so.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

from belief_service.transport.supervise import MALLOC_ENV, THREAD_VARS, init_worker, pin_env


def run_one(spec: str, agents: int, seed: int, scenario: dict, member: str = "",
            family: str | None = None) -> dict:
    """One bench episode (runs inside a worker). A suite's or family's episode says which
    `member` (and `family`) it was; the record's scenario is the one it ran."""
    from agent_node.core.episode import run_episode
    from agent_node.planners import make_planner
    from belief_service.core.scenario import Scenario

    sc = Scenario(**{**scenario, "agents": agents})
    planners = [make_planner(spec) for _ in range(agents)]
    record = run_episode(sc, seed, planners, planner_name=spec).record
    record["planner_version"] = planners[0].version  # a checkpoint's sha256 prefix
    if member:
        record["member"] = member
    if family:
        record["family"] = family
    return record


def git_revision() -> str:
    try:
        root = Path(__file__).resolve().parents[2]
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root,
                             capture_output=True, text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=root, capture_output=True, text=True, timeout=5).stdout
        return (rev or "unknown") + ("-dirty" if dirty.strip() else "")
    except Exception:
        return "unknown"


def machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.processor(),
            "cpus": os.cpu_count(), "python": sys.version.split()[0]}


def bench(specs: list[str], sizes: list[int] | None, seeds: list[int], scenario: dict,
          workers: int, baseline: str | None = None, out: Path | None = None, progress=None,
          command: list[str] | None = None, resume: bool = False,
          seeds_for: dict[str, list[int]] | None = None,
          members: list | None = None) -> tuple[list[dict], dict]:
    """`aid bench` without the terminal: every (spec, team size, seed) episode on `workers`
    spawned workers, `progress(done, total)` after each. `seeds_for` gives a planner fewer
    seeds than the others (a slow baseline timed on a few). `members` (a suite's, or one
    of a family: belief_service/core/family.py) run each on every seed, their scenario over
    `scenario`; `sizes` None lets each member (a family's draw) choose the team size. With
    `out`, records land in records.partial.jsonl as they come (a crash keeps what ran),
    then records.jsonl and bench.json. With `resume`, the episodes already in out's
    records are kept and only the rest run (a long bench can span sessions). Returns the
    records and the summary table."""
    jobs, scenarios = member_jobs(specs, sizes, seeds, seeds_for or {}, scenario, members)
    records: list[dict] = []
    partial = None
    if resume and out is None:
        raise ResumeError("resuming a bench needs its output directory")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if resume:
            records = kept_records(out, jobs, scenarios)
        partial = open(out / "records.partial.jsonl", "w")
        for rec in records:  # rewritten whole: a line torn by a crash is gone
            partial.write(json.dumps(rec) + "\n")
        partial.flush()
    kept = len(records)
    done = {job_key(r) for r in records}
    families = {m.name: m.family.name for m in members or [] if m.family is not None}
    for rec in run_jobs([j for j in jobs if j not in done], scenarios, workers,
                        families=families):
        records.append(rec)
        if partial is not None:
            partial.write(json.dumps(rec) + "\n")
            partial.flush()
        if progress is not None:
            progress(len(records), len(jobs))
    drawn = {m.name for m in members or [] if m.family is not None and sizes is None}
    summary = summarize(records, baseline, drawn_sizes=drawn,
                        member_order=[m.name for m in members or []])
    if out is not None:
        partial.close()
        write_outputs(out, records, summary, command or sys.argv, workers, resumed=kept,
                      seeds_for=seeds_for, members=members)
        (out / "records.partial.jsonl").unlink()
    return records, summary


def bench_jobs(specs: list[str], sizes: list[int], seeds: list[int],
               seeds_for: dict[str, list[int]]) -> list[tuple[str, int, int]]:
    """The (spec, team size, seed) episodes of a bench; a planner in `seeds_for` runs only
    its own seeds, which must be among `seeds` so that every pair has its baseline."""
    for spec, own in seeds_for.items():
        if spec not in specs:
            raise ValueError(f"{spec!r} is not among the planners")
        if not set(own) <= set(seeds):
            raise ValueError(f"{spec!r}'s seeds {sorted(set(own) - set(seeds))} are not "
                             "among the bench's seeds")
    return [(s, n, seed) for s in specs for n in sizes for seed in seeds_for.get(s, seeds)]


Job = tuple  # (spec, team size, seed, member name)


def job_key(record: dict) -> Job:
    return (record["planner"], record["agents"], record["seed"], record.get("member", ""))


def member_jobs(specs, sizes, seeds, seeds_for, base: dict, members=None):
    """The bench's jobs (spec, team size, seed, member) and each one's scenario, by
    (team size, seed, member). Without members: one unnamed member, the base scenario."""
    from belief_service.core.family import Member

    members = members or [Member("")]
    jobs: list[Job] = []
    scenarios: dict[tuple[int, int, str], dict] = {}
    for spec, _, seed in bench_jobs(specs, [0], seeds, seeds_for):
        for m in members:
            for n in sizes or [None]:
                sc = m.scenario(base, seed, n)
                scenarios[(sc["agents"], seed, m.name)] = sc
                jobs.append((spec, sc["agents"], seed, m.name))
    return jobs, scenarios


class ResumeError(ValueError):
    """The directory holds records a resumed bench cannot keep."""


def kept_records(out: Path, jobs: list[Job], scenarios: dict) -> list[dict]:
    """The records a resumed bench keeps: records.partial.jsonl (or a finished run's
    records.jsonl), each one an episode of this bench with the same scenario. A record of
    another bench is refused, so two benches never mix in one table."""
    wanted = set(jobs)
    path = out / "records.partial.jsonl"
    if not path.exists():
        path = out / "records.jsonl"
    if not path.exists():
        return []
    kept: dict[Job, dict] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        try:
            rec = json.loads(line)
            key = job_key(rec)
        except (json.JSONDecodeError, KeyError, TypeError):
            continue  # the last line of a crashed run may be torn: that episode runs again
        if key not in wanted:
            member = f" ({key[3]})" if key[3] else ""
            raise ResumeError(f"{path}:{n} is {key[0]!r} at {key[1]} agents, seed {key[2]}"
                             f"{member}: not an episode of this bench (resume with the same "
                             "--planners, --agents, --seeds and suite or family)")
        if rec.get("scenario") != scenarios[key[1:]]:
            raise ResumeError(f"{path}:{n} was run with scenario {rec.get('scenario')}, not "
                             "this bench's (resume with the same scenario options)")
        kept[key] = rec
    return list(kept.values())


def run_jobs(jobs: list[Job], scenarios: dict, workers: int, progress=None,
             families: dict[str, str] | None = None):
    """Run (spec, agents, seed, member) jobs on spawned single-thread workers, each with its
    scenario (by agents, seed, member); `families` names a family member's family. Yields
    records."""
    families = families or {}
    pin_env()
    ctx = get_context("spawn")
    # Longest first (more agents) so the pool ends together; then seed by seed, every planner
    # on a seed before the next seed, so a drift of the machine's speed during a long bench
    # touches all planners alike and their time ratios stay fair.
    order = sorted(jobs, key=lambda j: (-j[1], j[2]))
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                             initializer=init_worker) as pool:
        futures = [pool.submit(run_one, s, a, seed, scenarios[(a, seed, m)], m,
                               families.get(m)) for s, a, seed, m in order]
        for f in as_completed(futures):
            rec = f.result()
            if progress is not None:
                progress()
            yield rec


def summarize(records: list[dict], baseline: str | None = None, n_boot: int = 10000,
              drawn_sizes: set[str] = frozenset(), member_order: list[str] = ()) -> dict:
    """Table-1 summary per (member, planner, agents), and paired differences against a
    baseline in the same group. A member in `drawn_sizes` draws its team size per seed: it
    is one group, its agents column the range drawn."""
    import numpy as np

    groups: dict[tuple[str, int, str], list[dict]] = {}
    members: list[str] = list(member_order)  # the suite's order, then any other
    for r in records:
        m = r.get("member", "")
        if m not in members:
            members.append(m)
        size = -1 if m in drawn_sizes else r["agents"]
        groups.setdefault((r["planner"], size, m), []).append(r)
    order = {m: i for i, m in enumerate(members)}
    rows = []
    for (spec, n, member), recs in sorted(groups.items(), key=lambda kv: (
            order[kv[0][2]], kv[0][1], kv[0][0])):
        tr = np.array([r["final_trace"] for r in recs])
        wt = np.array([r["wall_time_s"] for r in recs])
        dec = np.array([d["seconds"] for r in recs for d in r["decisions"]])
        parts: dict[str, list[float]] = {}
        for r in recs:
            for d in r["decisions"]:
                for k, v in d["timings"].items():
                    parts.setdefault(k, []).append(v)
        # Network evaluations per decision, by network (0 for planners without one).
        nets = {k for r in recs for d in r["decisions"] for k in d.get("evaluations", {})}
        evals = {k: float(np.mean([d.get("evaluations", {}).get(k, 0)
                                   for r in recs for d in r["decisions"]])) for k in nets}
        sizes = sorted({r["agents"] for r in recs})
        agents = n if n >= 0 else f"{sizes[0]}-{sizes[-1]}"
        row = {"planner": spec, "agents": agents, "episodes": len(recs),
               "evaluations_per_decision": evals,
               "trace_mean": float(tr.mean()), "trace_std": float(tr.std()),
               "time_mean_s": float(wt.mean()), "time_std_s": float(wt.std()),
               "decision_ms_p50": float(np.percentile(dec, 50) * 1e3),
               "decision_ms_p95": float(np.percentile(dec, 95) * 1e3),
               "decision_ms_parts": {k: {"mean": float(np.mean(v) * 1e3),
                                         "p50": float(np.percentile(v, 50) * 1e3),
                                         "p95": float(np.percentile(v, 95) * 1e3)}
                                     for k, v in parts.items()}}
        if member:
            row = {"member": member, **row}
        if baseline is not None and (baseline, n, member) in groups and spec != baseline:
            row["vs_baseline"] = paired(groups[(baseline, n, member)], recs, n_boot)
        rows.append(row)
    return {"baseline": baseline, "rows": rows}


def paired(base: list[dict], other: list[dict], n_boot: int) -> dict:
    """Per-seed differences (other - base) with a bootstrap 95% CI of the mean."""
    import numpy as np

    b = {r["seed"]: r for r in base}
    seeds = sorted(s for s in (r["seed"] for r in other) if s in b)
    o = {r["seed"]: r for r in other}
    dt = np.array([o[s]["final_trace"] - b[s]["final_trace"] for s in seeds])
    ratio = np.array([o[s]["wall_time_s"] / b[s]["wall_time_s"] for s in seeds])
    if len(seeds) == 0:
        return {"seeds": 0}
    rng = np.random.default_rng(0)
    boots = dt[rng.integers(0, len(dt), size=(n_boot, len(dt)))].mean(axis=1)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return {"seeds": len(seeds), "trace_diff_mean": float(dt.mean()),
            "trace_diff_ci95": [float(lo), float(hi)],
            "wins": int((dt < 0).sum()), "time_ratio_mean": float(ratio.mean())}


EPISODE_COLUMNS = ["planner", "agents", "seed", "final_trace", "wall_time_s", "decisions",
                   "decision_ms_p50", "planner_version"]


def write_episodes_csv(path: Path, records: list[dict]) -> None:
    """One line an episode, small enough to keep beside a table (records.jsonl holds the
    paths and measurements too, about 200 kB an episode at 10 agents): enough to pair a
    later bench with this one seed by seed."""
    import csv

    import numpy as np

    named = any(r.get("member") for r in records)  # a suite's: which member, too
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(EPISODE_COLUMNS + (["member"] if named else []))
        for r in sorted(records, key=record_order):
            secs = [d["seconds"] for d in r["decisions"]]
            p50 = float(np.percentile(secs, 50) * 1e3) if secs else float("nan")
            w.writerow([r["planner"], r["agents"], r["seed"], repr(r["final_trace"]),
                        f"{r['wall_time_s']:.4f}", len(secs), f"{p50:.3f}",
                        r.get("planner_version", "")] + ([r.get("member", "")] if named else []))


def record_order(r: dict) -> tuple:
    return (r.get("member", ""), r["planner"], r["agents"], r["seed"])


def write_outputs(out: Path, records: list[dict], summary: dict, command: list[str],
                  workers: int, resumed: int = 0,
                  seeds_for: dict[str, list[int]] | None = None, members=None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "records.jsonl", "w") as f:
        for r in sorted(records, key=record_order):
            f.write(json.dumps(r) + "\n")
    meta = {"command": command, "git_revision": git_revision(),
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "threads": {"per_worker": 1, "vars": list(THREAD_VARS), "torch": 1},
            "allocator": {k: os.environ.get(k) for k in MALLOC_ENV},
            "workers": workers, "machine": machine(), "summary": summary}
    write_episodes_csv(out / "episodes.csv", records)
    if seeds_for:
        meta["seeds_for"] = seeds_for
    if members and any(m.name for m in members):  # what each group changed
        meta["members"] = {m.name: {"changes": m.overrides,
                                    "family": m.family.name if m.family else None}
                           for m in members}
    if resumed:  # their times were measured in an earlier run, perhaps on another day
        meta["resumed_records"] = resumed
    (out / "bench.json").write_text(json.dumps(meta, indent=2))
