"""The result tables of docs/BENCHMARKS.md and README.md, made from the committed per-episode
CSVs in docs/bench/ (one line an episode, exact traces; `aid bench` writes them).

    python docs/make_tables.py            # print every table
    python docs/make_tables.py --write    # rewrite the tables in place, between their markers

A table sits between `<!-- table:NAME -->` and `<!-- /table -->`; tests/test_tables.py
checks that every such table is what this script makes from the CSVs. Paired differences
use the bench's own bootstrap (launcher.benches.bench.paired: 10,000 resamples, seed 0).
"""

from __future__ import annotations

import csv
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from launcher.benches.bench import paired  # noqa: E402

BENCH = ROOT / "docs" / "bench"
ALL = "all_planners_episodes.csv"
ONE_STEP = "one_step_aid_episodes.csv"
SEARCH = "search_validation_episodes.csv"
SEARCH_TEST = "search_test_episodes.csv"
ABLATION = "intent_ablation_episodes.csv"
REFINE = "refine_validation_episodes.csv"
REFINE_TEST = "refine_test_episodes.csv"
SUITE = "suite_validation_episodes.csv"
SUITE_AID = "suite_aid_episodes.csv"  # aid's run of the whole suite, agents=20 included
PROPOSALS = "proposals_validation_episodes.csv"
PROPOSALS_TEST = "proposals_test_episodes.csv"
EQUAL_TIME = "proposals_equal_time_episodes.csv"
TARGETS = "targets_test_episodes.csv"  # every planner of the targets' run, 3 and 5 agents
ONE_CALL = "one_call_test_episodes.csv"  # aid-search-fast's run, 3 and 5 agents
TEAMS = "targets_teams_episodes.csv"  # 10 and 20 agents
SHOOT_MORE = "targets_shoot_episodes.csv"  # shoot with as many paths as aid-search-fast, and 4x
AID_TARGETS = "aid_targets_episodes.csv"  # aid's targets run: 3, 5, 10 agents (0-99), 20 (0-19)
SCORING_TARGETS = "scoring_targets_episodes.csv"  # the targets again after the faster scoring
INPUTS = "input_ablation_episodes.csv"  # aid with one input hidden (planning blind)
SENSITIVITY = "input_sensitivity.csv"  # launcher.benches.sensitivity, a line an episode
REWARD_SUITE = "reward_suite_episodes.csv"  # aid-reward and aid on the suite; greedy's copied
REWARD_TARGETS = "reward_targets_episodes.csv"  # aid-reward's test-seed runs (AVX-512 class)
SOURCES = "chosen_sources.csv"  # launcher.benches.sources, a line a planner, team and source
TEAM_CLONE = "team_clone_validation.csv"  # cloning the search at every team size (validation)
REWARD_TEAMS = "reward_teams_validation.csv"  # trained through the score on larger teams
SCORING_AVX512 = "scoring_targets_avx512_episodes.csv"  # the scoring targets, AVX-512 class
AID_ONE = "aid_one_waypoint_episodes.csv"  # aid walking one waypoint a decision, its targets
AID_ONE_TIME = "aid_one_waypoint_time_episodes.csv"  # the same seeds 0-19: aid's blocks' time
AID_ONE_4X = "aid_one_waypoint_4x_episodes.csv"  # shoot with 4x aid's paths; aid's rows copied
SUITE_ONE = "suite_one_waypoint_episodes.csv"  # aid walking one waypoint on the whole suite
AID_REACH = "aid_reach_episodes.csv"  # aid handing peers only what it can reach; its targets
REACH_VALIDATION = "reach_validation_episodes.csv"  # the same, chosen on validation seeds
SUITE_REACH = "suite_reach_episodes.csv"  # the same on the validation suite
CHEAPER_SEARCH = "cheaper_search_validation_episodes.csv"  # aid's block with fewer paths
SUITE_TEST = "suite_test_episodes.csv"  # the validation suite's settings on test seeds
REWARD_SENSITIVITY = "reward_sensitivity.csv"  # the sensitivity bench, aid and aid-reward
CEM = "shoot@candidates=64,method=cem,iterations=3"
CEM_ONE = "shoot@candidates=32,method=cem,iterations=3,precision=single,execute_waypoints=1"
CEM_REACH = CEM_ONE + ",beyond_budget=cut"  # the same, handing back only what it can reach
SIZES = (3, 5, 10)
DOCS = (ROOT / "docs" / "BENCHMARKS.md", ROOT / "README.md")

# The paper's Table 1 (docs/DESIGN.md "Reference facts"): trace mean, std, seconds an episode.
PAPER = {
    "rigtree": ("RIGTreeSGA", [(68.4, 22.0, 47.1), (22.7, 10.5, 86.1), (4.5, 2.6, 177.0)]),
    "diffusion": ("AID (PT RIGTreeSGA)",
                  [(89.7, 27.4, 9.5), (47.6, 23.3, 16.9), (22.5, 12.8, 32.2)]),
    "diffusion-ft": ("AID (PT RIGTreeSGA + FT)",
                     [(56.5, 15.2, 11.0), (20.9, 8.9, 19.6), (5.9, 4.0, 38.2)]),
    "intentmaipp": ("IntentMAIPP", [(28.5, 10.7, 38.6), (8.7, 3.1, 96.0), (3.4, 1.5, 312.2)]),
    "diffusion-im": ("AID (PT IntentMAIPP)",
                     [(33.5, 10.5, 7.8), (12.0, 4.0, 14.8), (5.0, 3.0, 30.9)]),
    "diffusion-im-ft": ("AID (PT IntentMAIPP + FT)",
                        [(27.5, 6.6, 13.0), (8.7, 3.6, 27.3), (2.6, 0.9, 67.3)]),
}


def episodes(name: str, by_member: bool = False) -> dict[tuple, list[dict]]:
    """(planner, agents) -> the episodes of one CSV, each {seed, final_trace, wall_time_s,
    decision_ms_p50}; with by_member, (member, planner) for a suite's CSV."""
    groups: dict[tuple, list[dict]] = {}
    with open(BENCH / name, newline="") as f:
        for row in csv.DictReader(f):
            key = ((row["member"], row["planner"]) if by_member
                   else (row["planner"], int(row["agents"])))
            groups.setdefault(key, []).append({
                "seed": int(row["seed"]), "final_trace": float(row["final_trace"]),
                "wall_time_s": float(row["wall_time_s"]),
                "decision_ms_p50": float(row["decision_ms_p50"])})
    return groups


def mean(xs) -> float:
    return sum(xs) / len(xs)


def std(xs) -> float:  # population std, as the bench's summary
    m = mean(xs)
    return (sum((x - m) ** 2 for x in xs) / len(xs)) ** 0.5


def median(xs) -> float:
    s, n = sorted(xs), len(xs)
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def traces(eps: list[dict]) -> list[float]:
    return [e["final_trace"] for e in eps]


def cell(eps: list[dict]) -> str:
    t = traces(eps)
    return f"{mean(t):.2f} +- {std(t):.2f}, {mean([e['wall_time_s'] for e in eps]):.2f} s"


def seeds_note(eps: list[dict]) -> str:
    s = sorted(e["seed"] for e in eps)
    return "" if s == list(range(100)) else f" (seeds {s[0]}-{s[-1]})"


def diff(base: list[dict], other: list[dict], places: int = 2) -> str:
    p = paired(base, other, 10000)
    lo, hi = p["trace_diff_ci95"]
    return (f"{p['trace_diff_mean']:+.{places}f} [{lo:+.{places}f}, {hi:+.{places}f}], "
            f"{p['wins']}/{p['seeds']}")


def table_all_planners() -> str:
    """Table 1 with the paper's rows, and every other planner of the same run."""
    g = episodes(ALL)
    lines = ["| planner | 3 agents | 5 agents | 10 agents |", "|---|---|---|---|"]
    order = ["rigtree", "diffusion", "diffusion-ft", "intentmaipp", "diffusion-im",
             "diffusion-im-ft", "rigtree-naive", "rigtree-pm", "greedy", "aid-ddim"]
    for p in order:
        if p in PAPER:
            label, cells = PAPER[p]
            lines.append(f"| paper: {label} | "
                         + " | ".join(f"{m} +- {s}, {t} s" for m, s, t in cells) + " |")
        eps = [g[(p, n)] for n in SIZES]
        lines.append(f"| `{p}`{seeds_note(eps[0])} | " + " | ".join(cell(e) for e in eps)
                     + " |")
    return "\n".join(lines)


def table_all_planners_paired() -> str:
    g = episodes(ALL)
    pairs = [("diffusion-im-ft", "intentmaipp"), ("diffusion-ft", "diffusion"),
             ("diffusion-im-ft", "diffusion-im"), ("intentmaipp", "greedy"),
             ("diffusion-im-ft", "greedy"), ("rigtree-pm", "greedy"), ("aid-ddim", "greedy")]
    lines = ["| A minus B | 3 agents | 5 agents | 10 agents |", "|---|---|---|---|"]
    for a, b in pairs:
        lines.append(f"| `{a}` - `{b}` | "
                     + " | ".join(diff(g[(b, n)], g[(a, n)]) for n in SIZES) + " |")
    return "\n".join(lines)


def table_one_step() -> str:
    """The one-step students against their teacher and the baselines, one run."""
    g = episodes(ONE_STEP)
    order = ["aid-onestep", "aid-fast", "aid-ddim", "aid-ddim@candidates=32,warm_candidates=16",
             "greedy", "rigtree", "rigtree-naive"]
    lines = ["| planner | 3 agents | 5 agents | 10 agents | decision p50 (ms), 3 / 5 / 10 |",
             "|---|---|---|---|---|"]
    for p in order:
        eps = [g[(p, n)] for n in SIZES]
        p50 = " / ".join(f"{median([e['decision_ms_p50'] for e in x]):.1f}" for x in eps)
        lines.append(f"| `{p}`{seeds_note(eps[0])} | " + " | ".join(cell(e) for e in eps)
                     + f" | {p50} |")
    return "\n".join(lines)


def table_one_step_paired() -> str:
    g, teacher = episodes(ONE_STEP), episodes(ALL)
    rows = [("aid-onestep", "greedy", g), ("aid-fast", "greedy", g),
            ("aid-fast", "aid-ddim@candidates=32,warm_candidates=16", g),
            ("aid-onestep", "aid-ddim", teacher), ("aid-fast", "aid-ddim", teacher)]
    lines = ["| A minus B | 3 agents | 5 agents | 10 agents |", "|---|---|---|---|"]
    for a, b, src in rows:
        where = " (B from all_planners_episodes.csv)" if src is teacher else ""
        lines.append(f"| `{a}` - `{b}`{where} | "
                     + " | ".join(diff(src[(b, n)], g[(a, n)]) for n in SIZES) + " |")
    return "\n".join(lines)


def table_readme() -> str:
    """README's one table: the current planners, mean trace and time per episode."""
    g, one = episodes(ALL), episodes(ONE_STEP)
    rows = [(p, g) for p in ("rigtree", "rigtree-pm", "diffusion", "diffusion-ft",
                             "intentmaipp", "diffusion-im", "diffusion-im-ft", "greedy",
                             "aid-ddim")] + [(p, one) for p in ("aid-onestep", "aid-fast")]
    lines = ["| planner | 3 agents | 5 agents | 10 agents | time per episode | the paper's row |",
             "|---|---|---|---|---|---|"]
    for p, src in rows:
        eps = [src[(p, n)] for n in SIZES]
        paper = (f"{PAPER[p][0]}: " + " / ".join(str(c[0]) for c in PAPER[p][1])
                 if p in PAPER else "")
        lines.append(f"| `{p}` | " + " | ".join(f"{mean(traces(e)):.2f}" for e in eps) + " | "
                     + " / ".join(f"{mean([x['wall_time_s'] for x in e]):.2f}" for e in eps)
                     + f" s | {paper} |")
    return "\n".join(lines)


def table_search(name: str = SEARCH, bases: tuple[str, ...] = ("greedy", "shoot")) -> str:
    """Learning-free search beside the learned planners, 3 agents: every planner in the CSV,
    in its order, paired with each of `bases` (by default `greedy` and `shoot`, 64 paths)."""
    g = episodes(name)
    order = list(dict.fromkeys(p for p, _ in g))
    short = {CEM: "`cem` 64x3"}
    lines = ["| planner | trace | time per episode | decision p50 (ms) | " + " | ".join(
        f"minus {short.get(b, f'`{b}`')}" for b in bases) + " |",
        "|---|---|---|---|" + "---|" * len(bases)]
    for p in order:
        eps = g[(p, 3)]
        vs = [diff(g[(b, 3)], eps) if b != p else "" for b in bases]
        lines.append(f"| `{p}` | {mean(traces(eps)):.2f} +- {std(traces(eps)):.2f} | "
                     f"{mean([e['wall_time_s'] for e in eps]):.2f} s | "
                     f"{median([e['decision_ms_p50'] for e in eps]):.1f} | "
                     + " | ".join(vs) + " |")
    return "\n".join(lines)


def table_refine(name: str = REFINE) -> str:
    """The network's proposals searched on (`refine`) against the search alone with as many
    paths scored a decision (cem draws of 64): each row paired with `aid-onestep` and with
    its twin."""
    g = episodes(name)
    twin = {"aid-onestep@refine=1": "shoot@candidates=64,method=cem,iterations=2",
            "aid-onestep@refine=2": "shoot@candidates=64,method=cem,iterations=3"}
    lines = ["| planner | paths scored | trace | time per episode | decision p50 (ms) "
             "| minus `aid-onestep` | minus the search alone |", "|---|---|---|---|---|---|---|"]
    for p in dict.fromkeys(p for p, _ in g):
        eps = g[(p, 3)]
        scored = (64 * (1 + int(p.rpartition("=")[2]) - ("shoot" in p)) if "=" in p
                  else 64 if p == "aid-onestep" else "")
        vs_aid = diff(g[("aid-onestep", 3)], eps) if p != "aid-onestep" else ""
        vs_twin = diff(g[(twin[p], 3)], eps) if p in twin else ""
        lines.append(f"| `{p}` | {scored} | {mean(traces(eps)):.2f} +- {std(traces(eps)):.2f} | "
                     f"{mean([e['wall_time_s'] for e in eps]):.2f} s | "
                     f"{median([e['decision_ms_p50'] for e in eps]):.1f} | {vs_aid} | {vs_twin} |")
    return "\n".join(lines)


def table_suite(name: str = SUITE, against: tuple[tuple[str, str], ...] = ()) -> str:
    """Each member of the validation suite: `greedy`'s trace, and each other planner's
    paired with it (the CSV's `member` column names the member); then each pair (a, b) of
    `against`, a minus b."""
    groups = episodes(name, by_member=True)
    members = list(dict.fromkeys(m for m, _ in groups))
    others = [p for p in dict.fromkeys(p for _, p in groups) if p != "greedy"]
    pairs = [(p, "greedy") for p in others] + list(against)
    lines = ["| member | `greedy` | " + " | ".join(f"`{a}` minus `{b}`" for a, b in pairs)
             + " |", "|---|---|" + "---|" * len(pairs)]
    for m in members:
        base = groups[(m, "greedy")]
        cells = []
        for p, b in pairs:
            d = paired(groups[(m, b)], groups[(m, p)], 10000)
            lo, hi = d["trace_diff_ci95"]
            pct = 100 * d["trace_diff_mean"] / mean(traces(groups[(m, b)]))
            k = 2 if mean(traces(base)) >= 1 else 3  # a 20-agent member's traces are small
            cells.append(f"{d['trace_diff_mean']:+.{k}f} [{lo:+.{k}f}, {hi:+.{k}f}] "
                         f"({pct:+.0f}%), {d['wins']}/{d['seeds']}")
        lines.append(f"| {m} | {num(mean(traces(base)))} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table_intent_ablation() -> str:
    """`aid-onestep` with its intent changed, paired with `aid-onestep` per team size (test
    seeds)."""
    g = episodes(ABLATION)
    sizes = sorted({n for _, n in g})
    order = list(dict.fromkeys(p for p, _ in g if p != "aid-onestep"))
    lines = ["| planner | " + " | ".join(f"{n} agents" for n in sizes) + " |",
             "|---|" + "---|" * len(sizes)]
    base = "aid-onestep"
    lines.append(f"| `{base}` | " + " | ".join(
        f"{mean(traces(g[(base, n)])):.2f}{seeds_note(g[(base, n)])}" for n in sizes) + " |")
    for p in order:
        lines.append(f"| `{p}` minus `aid-onestep` | " + " | ".join(
            diff(g[("aid-onestep", n)], g[(p, n)]) if (p, n) in g else "" for n in sizes) + " |")
    return "\n".join(lines)


def table_inputs() -> str:
    """`aid` with one input hidden from the network, in its block and with its proposals
    alone (refine=0, keep_plan=0), each paired with the same block seeing everything."""
    g = episodes(INPUTS)
    sizes = sorted({n for _, n in g})
    blocks = (("aid@", "`aid`"), ("aid@refine=0,keep_plan=0,", "proposals alone"))
    cols = [(pre, label, n) for pre, label in blocks for n in sizes]
    lines = ["| hidden | " + " | ".join(f"{label}, {n} agents" for _, label, n in cols) + " |",
             "|---|" + "---|" * len(cols),
             "| nothing (trace) | " + " | ".join(
                 num(mean(traces(g[(pre + "blind=none", n)]))) for pre, _, n in cols) + " |"]
    hidden = (("blind=mean", "GP mean"), ("blind=std", "GP standard deviation"),
              ("blind=budget", "remaining budget"), ("blind=position", "position"),
              ("blind=previous", "frame t-1"), ("peer_intents=ignored", "peers' intents"))
    for option, label in hidden:
        lines.append(f"| {label} | " + " | ".join(
            diff(g[(pre + "blind=none", n)], g[(pre + option, n)], 2 if n < 10 else 3)
            for pre, _, n in cols) + " |")
    lines.append("| everything: `shoot`, 32 walks | " + " | ".join(
        diff(g[("aid@refine=0,keep_plan=0,blind=none", n)], g[("shoot@candidates=32", n)],
             2 if n < 10 else 3) if pre != "aid@" else "" for pre, _, n in cols) + " |")
    return "\n".join(lines)


def table_sensitivity(name: str = SENSITIVITY) -> str:
    """How far the U-Net's output moves when one input is hidden, over each column's seeds
    (least-most), beside its variance across the noise."""
    with open(BENCH / name, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = list(dict.fromkeys((r["planner"], int(r["agents"])) for r in rows))

    def cell(key: str, col: tuple) -> str:
        xs = sorted(float(r[key]) for r in rows if (r["planner"], int(r["agents"])) == col)
        fmt = [f"{x:.3f}" if x >= 0.01 else f"{x:.4f}" for x in (xs[0], xs[-1])]
        return fmt[0] if fmt[0] == fmt[1] else f"{fmt[0]}-{fmt[1]}"

    lines = ["| hidden | " + " | ".join(f"`{p}`, {n} agents" for p, n in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for key, label in (("mean", "GP mean"), ("std", "GP standard deviation"),
                       ("budget", "remaining budget"), ("position", "position"),
                       ("intent", "peers' intents"), ("noise", "(variance across the noise)")):
        lines.append(f"| {label} | " + " | ".join(cell(key, c) for c in cols) + " |")
    return "\n".join(lines)


def table_sources(name: str = SOURCES) -> str:
    """Where each planner's chosen paths come from, per team size: for every source of its
    scored paths, the share of decisions it drew at and whose chosen path it holds, and how
    far its own best is above the chosen one (median, mean; 0 where it holds it)."""
    with open(BENCH / name, newline="") as f:
        rows = list(csv.DictReader(f))
    lines = ["| planner | agents | seeds (decisions) | source | drawn at | chosen | "
             "its best over the chosen: median | mean |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| `{r['planner']}` | {r['agents']} | {r['seeds']} ({r['decisions']}) | "
                     f"{r['source']} | {100 * float(r['drawn']):.0f}% | "
                     f"{100 * float(r['chosen']):.1f}% | "
                     f"{100 * float(r['excess_median']):.2f}% | "
                     f"{100 * float(r['excess_mean']):.2f}% |")
    return "\n".join(lines)


def table_proposals(name: str = PROPOSALS) -> str:
    """The network's proposals as drawn and walked at the spacing, alone and searched on:
    each row's trace paired with `shoot` (64 walks) and with `cem` 64x3 (192 paths scored,
    as many as `refine=2`). Traces only: the rows come from runs on differently loaded
    machines, so their times do not compare."""
    g = episodes(name)
    lines = ["| planner | paths scored | trace | minus `shoot` | minus `cem` 64x3 |",
             "|---|---|---|---|---|"]
    for p, n in dict.fromkeys(g):
        eps = g[(p, n)]
        scored = 192 if "refine=2" in p or p in (CEM, "aid-search") else 64
        vs = [diff(g[(b, n)], eps) if b != p else "" for b in ("shoot", CEM)]
        lines.append(f"| `{p}` | {scored} | {mean(traces(eps)):.2f} +- {std(traces(eps)):.2f} "
                     f"| {vs[0]} | {vs[1]} |")
    return "\n".join(lines)


def num(x: float) -> str:
    return f"{x:.2f}" if abs(x) >= 1 else f"{x:.3f}"


def pct_diff(base: list[dict], other: list[dict]) -> str:
    """other minus base per seed: mean [95% CI] (percent of base's mean), wins/seeds."""
    p = paired(base, other, 10000)
    lo, hi = p["trace_diff_ci95"]
    m = mean(traces(base))
    d = 2 if m >= 1 else 3
    return (f"{p['trace_diff_mean']:+.{d}f} [{lo:+.{d}f}, {hi:+.{d}f}] "
            f"({100 * p['trace_diff_mean'] / m:+.0f}%), {p['wins']}/{p['seeds']}")


def table_teams(name: str, bases: tuple[str, ...]) -> str:
    """A row per planner and team size of one run: trace, time per episode and decision
    p50, paired with each of `bases` on the same seeds."""
    g = episodes(name)
    lines = ["| planner | agents | seeds | trace | time per episode | decision p50 (ms) | "
             + " | ".join(f"minus `{b}`" for b in bases) + " |",
             "|---|---|---|---|---|---|" + "---|" * len(bases)]
    for n in sorted({n for _, n in g}):
        for p in dict.fromkeys(p for p, m in g if m == n):
            eps = g[(p, n)]
            s = sorted(e["seed"] for e in eps)
            vs = [pct_diff(g[(b, n)], eps) if b != p and (b, n) in g else "" for b in bases]
            lines.append(f"| `{p}` | {n} | {s[0]}-{s[-1]} | {num(mean(traces(eps)))} | "
                         f"{mean([e['wall_time_s'] for e in eps]):.2f} s | "
                         f"{median([e['decision_ms_p50'] for e in eps]):.1f} | "
                         + " | ".join(vs) + " |")
    return "\n".join(lines)


def table_readme_aid() -> str:
    """README's second table: `aid` and what it is set beside, mean trace at each team size
    of its targets run and time per episode."""
    g = episodes(AID_REACH)
    sizes = sorted({n for _, n in g})
    order = [p for p in ("rigtree", "greedy", "shoot", "shoot@candidates=256", CEM_REACH,
                         "cem@candidates=64", "aid")
             if all((p, n) in g for n in sizes)]
    lines = ["| planner | " + " | ".join(f"{n} agents" for n in sizes) + " | time per episode |",
             "|---|" + "---|" * len(sizes) + "---|"]
    label = {CEM_REACH: "`cem`"}  # the same settings, named since (shoot.CEM)
    for p in order:
        lines.append(f"| {label.get(p, f'`{p}`')} | "
                     + " | ".join(num(mean(traces(g[(p, n)]))) for n in sizes)
                     + " | " + " / ".join(f"{mean([e['wall_time_s'] for e in g[(p, n)]]):.2f}"
                                          for n in sizes) + " s |")
    return "\n".join(lines)


TABLES = {"all-planners": table_all_planners, "all-planners-paired": table_all_planners_paired,
          "one-step": table_one_step, "one-step-paired": table_one_step_paired,
          "readme": table_readme, "search": table_search,
          "search-test": lambda: table_search(SEARCH_TEST),
          "intent-ablation": table_intent_ablation, "refine": table_refine,
          "refine-test": lambda: table_refine(REFINE_TEST), "suite": table_suite,
          "proposals": table_proposals,
          "proposals-test": lambda: table_search(PROPOSALS_TEST, ("greedy", "shoot", CEM)),
          "equal-time": lambda: table_search(EQUAL_TIME, ("aid-search",)),
          "targets": lambda: table_teams(TARGETS, ("greedy", "aid-search")),
          "one-call": lambda: table_teams(ONE_CALL, ("greedy", "aid-search-fast")),
          "targets-teams": lambda: table_teams(TEAMS, ("greedy", "aid-search-fast")),
          "targets-shoot": lambda: table_teams(SHOOT_MORE, ("greedy", "aid-search-fast")),
          "aid-targets": lambda: table_teams(AID_TARGETS, ("greedy", "aid")),
          "scoring-targets": lambda: table_teams(SCORING_TARGETS, ("greedy", "aid")),
          "readme-aid": table_readme_aid,
          "suite-aid": lambda: table_suite(SUITE_AID), "inputs": table_inputs,
          "reward-suite": lambda: table_suite(REWARD_SUITE, (("aid-reward", "aid"),)),
          "reward-targets": lambda: table_teams(REWARD_TARGETS, ("greedy", "aid")),
          "reward-sensitivity": lambda: table_sensitivity(REWARD_SENSITIVITY),
          "sensitivity": table_sensitivity, "sources": table_sources,
          "team-clone": lambda: table_teams(TEAM_CLONE, ("aid", CEM + ",precision=single")),
          "reward-teams": lambda: table_teams(REWARD_TEAMS, ("aid", "aid-reward")),
          "scoring-avx": lambda: table_teams(SCORING_AVX512, ("rigtree", "aid")),
          "aid-one": lambda: table_teams(AID_ONE, ("greedy", "aid")),
          "aid-one-time": lambda: table_teams(AID_ONE_TIME, ("aid-onestep", "aid")),
          "aid-one-shoot": lambda: table_teams(AID_ONE_4X, ("aid",)),
          "suite-one": lambda: table_suite(SUITE_ONE),
          "aid-reach": lambda: table_teams(AID_REACH, ("greedy", "aid")),
          "reach-validation": lambda: table_teams(REACH_VALIDATION, ("aid@beyond_budget=kept",)),
          "suite-reach": lambda: table_suite(SUITE_REACH, (("aid", "aid@beyond_budget=kept"),)),
          "cheaper-search": lambda: table_teams(CHEAPER_SEARCH, ("aid",)),
          "suite-test": lambda: table_suite(SUITE_TEST, (("aid", "shoot@candidates=256"),
                                                         ("aid", CEM_REACH)))}
BLOCK = re.compile(r"(<!-- table:([a-z-]+) -->\n)(?:(.*?)\n)??(<!-- /table -->)", re.S)


def render(text: str) -> str:
    """`text` with every marked table made again from the CSVs (an empty block is filled)."""
    return BLOCK.sub(lambda m: m.group(1) + TABLES[m.group(2)]() + "\n" + m.group(4), text)


def main(argv: list[str]) -> int:
    if argv == ["--write"]:
        for doc in DOCS:
            doc.write_text(render(doc.read_text()))
            print(f"wrote {doc.relative_to(ROOT)}")
        return 0
    if argv:
        print(__doc__, file=sys.stderr)
        return 2
    for name, make in TABLES.items():
        print(f"<!-- table:{name} -->\n{make()}\n<!-- /table -->\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
