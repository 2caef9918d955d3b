"""`aid plot`: pictures of recorded episodes (the paper's Fig. 1) and of benches (Table 1).

An episode record holds every measurement, so the beliefs are rebuilt here with
belief_service rather than stored: the GP from the measurements, the truth from the seed.
"Team distance" is the sum of the agents' travelled distances, as in `trace_curve`.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np
from matplotlib.patches import Ellipse

from agent_node.intent import Intent, fuse_intents
from agent_node.planners.base import points_at
from belief_service.field import Environment, grid_points, new_belief
from belief_service.gp import GP
from belief_service.metric import covariance_trace, high_interest
from belief_service.raster import FieldError
from belief_service.scenario import Scenario
from belief_service.sources import describe

matplotlib.use("Agg")  # files only, never a window

EPS = 1e-6
FINE = 100  # points per axis for the truth and the intent density (the GP lives on its grid)
EXTENT = (0.0, 1.0, 0.0, 1.0)
COLORS = plt.get_cmap("tab10").colors


class PlotError(ValueError):
    """A record that cannot be plotted; `param` names the argument to blame."""

    def __init__(self, param: str, message: str):
        super().__init__(message)
        self.param = param


# --- reading records -----------------------------------------------------------------------------


def records_file(path: Path) -> Path:
    """A records.jsonl/record.jsonl file, or the one inside a run or bench directory."""
    if path.is_dir():
        for name in ("records.jsonl", "record.jsonl"):
            if (path / name).is_file():
                return path / name
        raise PlotError("RECORD", f"{path} holds no records.jsonl or record.jsonl")
    if not path.is_file():
        raise PlotError("RECORD", f"{path} does not exist")
    return path


def load_records(path: Path) -> list[dict]:
    if path.suffix == ".mcap" and path.is_file():  # a recording: rebuilt from its messages
        from launcher.mcap_io import RecordingError, record_from_mcap

        try:
            return [record_from_mcap(path)]
        except RecordingError as e:
            raise PlotError("RECORD", f"{path}: {e}" if str(path) not in str(e)
                            else str(e)) from None
    file = records_file(path)
    records = []
    for n, line in enumerate(file.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except ValueError as e:
            raise PlotError("RECORD", f"{file}:{n} is not JSON ({e})") from None
    if not records:
        raise PlotError("RECORD", f"{file} holds no records")
    return records


def select(records: list[dict], seed: int | None = None, planner: str | None = None,
           agents: int | None = None) -> dict:
    """The first record matching every given selector."""
    for flag, key, value in (("--planner", "planner", planner), ("--agents", "agents", agents),
                             ("--episode", "seed", seed)):
        if value is None:
            continue
        matching = [r for r in records if r.get(key) == value]
        if not matching:
            have = sorted({str(r.get(key)) for r in records})
            raise PlotError(flag, f"no record with {key} {value} (have: {', '.join(have)})")
        records = matching
    return records[0]


# --- replaying an episode up to a team distance --------------------------------------------------


@dataclass
class Snapshot:
    """The team at one moment: what the six panels draw."""

    at: float  # team distance
    end: float  # team distance at the end of the episode
    distances: np.ndarray  # per agent
    paths: list[np.ndarray]  # executed waypoints up to the moment
    plans: dict[int, dict]  # latest intent record per agent (mean, cov, waypoints, distance)
    belief: GP
    trace: float


def path_length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0


def cut_path(path: np.ndarray, length: float) -> np.ndarray:
    """The polyline up to arc length `length`."""
    if len(path) < 2:
        return path
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    end = points_at(path, cum, np.array([min(length, cum[-1])]))
    return np.vstack([path[cum < length - EPS], end])


def timeline(record: dict) -> list[np.ndarray]:
    """Each agent's distance after every decision (first entry: all zero). A decision
    stores the distance it was made at; the move ends where that agent's next one starts."""
    paths = [np.asarray(p, float).reshape(-1, 2) for p in record["paths"]]
    # Bus records know each agent's distance; a path rebuilt from a recording runs
    # through the measurement points and is a little shorter than the walk.
    finals = record.get("distances") or [path_length(p) for p in paths]
    decisions = record.get("decisions", [])
    posts = []
    for k, d in enumerate(decisions):
        later = (e["distance"] for e in decisions[k + 1:] if e["agent"] == d["agent"])
        posts.append(next(later, finals[d["agent"]]))
    dist = np.zeros(len(paths))
    steps = [dist.copy()]
    for d, post in zip(decisions, posts, strict=True):
        dist[d["agent"]] = post
        steps.append(dist.copy())
    if len(steps) == 1 or abs(steps[-1].sum() - sum(finals)) > 1e-3:
        steps.append(np.array(finals))  # no (or partial) decision log: show the end
    return steps


def snapshot(record: dict, at: float | None = None) -> Snapshot:
    """Rebuild the team's belief after the last decision at or before team distance `at`."""
    sc = Scenario(**record["scenario"])
    steps = timeline(record)
    end = float(steps[-1].sum())
    at = end if at is None else min(max(at, 0.0), end)
    distances = next(s for s in reversed(steps) if s.sum() <= at + EPS)
    meas = np.asarray(record.get("measurements", []), float).reshape(-1, 4)
    keep = np.zeros(len(meas), bool)
    for i, d in enumerate(distances):  # an agent measures every `spacing` of its own path
        mine = np.flatnonzero(meas[:, 0] == i)
        keep[mine] = (np.arange(1, len(mine) + 1) * sc.spacing) <= d + EPS
    gp = new_belief(sc)
    gp.add(meas[keep, 1:3], meas[keep, 3])
    plans = {}
    for it in record.get("intents", []):  # made before the agent's current position
        a = it["agent"]
        if it["distance"] < distances[a] - EPS and (a not in plans or
                                                    it["distance"] >= plans[a]["distance"]):
            plans[a] = it
    paths = [cut_path(np.asarray(p, float).reshape(-1, 2), d)
             for p, d in zip(record["paths"], distances, strict=True)]
    return Snapshot(float(distances.sum()), end, distances, paths, plans, gp,
                    covariance_trace(gp, sc.mu_th, sc.beta))


# --- the Fig. 1 picture --------------------------------------------------------------------------


def grid_image(values: np.ndarray) -> np.ndarray:
    """Grid values (grid_points order: x major) as an image, rows along y."""
    n = int(round(np.sqrt(len(values))))
    return np.asarray(values).reshape(n, n).T


def field_panel(ax, values, title: str, cmap: str, fig, smooth: bool = False, **kw):
    # The belief is drawn cell by cell, as the metric sees it; the truth is smooth.
    im = ax.imshow(grid_image(values), origin="lower", extent=EXTENT, cmap=cmap,
                   interpolation="bilinear" if smooth else "nearest", **kw)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
    ax.set_title(title)
    return im


def draw_paths(ax, snap: Snapshot, planned: bool = True) -> None:
    for i, p in enumerate(snap.paths):
        c = COLORS[i % len(COLORS)]
        ax.plot(p[:, 0], p[:, 1], "-", color=c, lw=1.8, label=f"agent {i}")
        ax.plot(*p[-1], "o", color=c, ms=6, mec="k", mew=0.6)
        plan = snap.plans.get(i)
        if planned and plan is not None and plan["waypoints"]:
            start = cut_path(p, plan["distance"])[-1] if len(p) > 1 else p[-1]
            wp = np.vstack([start, np.asarray(plan["waypoints"], float)])
            ax.plot(wp[:, 0], wp[:, 1], "--", color=c, lw=1.0, alpha=0.9)
    if snap.paths:
        ax.plot(*snap.paths[0][0], "*", color="k", ms=11, label="start")


def intent_ellipse(ax, mean, cov, color, sigmas=(1, 2)) -> None:
    vals, vecs = np.linalg.eigh(np.asarray(cov, float))
    angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
    for s in sigmas:
        w, h = 2 * s * np.sqrt(vals[1]), 2 * s * np.sqrt(vals[0])
        ax.add_patch(Ellipse(mean, w, h, angle=angle, fill=False, ec=color, lw=2.0 / s))


def draw_episode(fig, record: dict, snap: Snapshot, agent: int = 0) -> list:
    """The six panels of Fig. 1 on `fig`; returns the six axes in reading order."""
    sc = Scenario(**record["scenario"])
    try:
        env = Environment.make(sc, int(record["seed"]))
    except FieldError as e:  # a raster moved or changed since the record was made
        raise PlotError("RECORD", f"cannot rebuild the episode's truth: {e}") from None
    gp = snap.belief
    fine = grid_points(FINE)
    axes = fig.subplots(2, 3).ravel()

    ax = axes[0]  # trajectories over the belief, as the team sees the world
    ax.imshow(grid_image(gp.grid_mean), origin="lower", extent=EXTENT, cmap="Greys",
              interpolation="nearest", alpha=0.45)
    draw_paths(ax, snap)
    ax.set_title("trajectories and planned paths")
    ax.legend(loc="best", fontsize=7, framealpha=0.6)

    field_panel(axes[1], gp.grid_mean, "GP mean", "viridis", fig, vmin=0.0, vmax=1.0)
    if gp.n:
        axes[1].plot(gp.X[:, 0], gp.X[:, 1], ".", color="w", ms=2.5)
    field_panel(axes[2], gp.grid_std(), "GP standard deviation", "magma", fig,
                vmin=0.0, vmax=np.sqrt(gp.prior_var))
    field_panel(axes[3], env.measure(fine), f"ground truth: {describe(sc.field)}", "viridis",
                fig, smooth=True,
                vmin=0.0, vmax=1.0)

    ax = axes[4]
    interest = high_interest(gp.grid_mean, gp.grid_var, sc.mu_th, sc.beta)
    ax.imshow(grid_image(interest.astype(float)), origin="lower", extent=EXTENT,
              cmap="Oranges", vmin=0.0, vmax=1.5, interpolation="nearest")
    truth = grid_image(env.measure(fine))
    ax.contour(np.linspace(0, 1, FINE), np.linspace(0, 1, FINE), truth, levels=[sc.mu_th],
               colors="k", linewidths=1.0)
    ax.set_title(f"high-interest area ({int(interest.sum())} cells)\n"
                 f"mu + {sc.beta:g} sigma >= {sc.mu_th:g}; line: true", fontsize=9)

    ax = axes[5]  # what `agent` intends, against what it believes the others intend
    others = [_intent(p) for a, p in sorted(snap.plans.items()) if a != agent]
    density = fuse_intents(fine, others)
    ax.imshow(grid_image(density), origin="lower", extent=EXTENT, cmap="Blues",
              vmin=0.0, vmax=1.0, interpolation="bilinear")
    for a, p in snap.plans.items():
        if a != agent:
            ax.plot(*p["mean"], "x", color=COLORS[a % len(COLORS)], ms=7, mew=2)
    own = snap.plans.get(agent)
    color = COLORS[agent % len(COLORS)]
    if own is not None:
        intent_ellipse(ax, own["mean"], own["cov"], color)
        wp = np.asarray(own["waypoints"], float).reshape(-1, 2)
        ax.plot(wp[:, 0], wp[:, 1], ".", color=color, ms=5)
    ax.plot(*snap.paths[agent][-1], "o", color=color, ms=6, mec="k", mew=0.6)
    ax.set_title(f"agent {agent}'s intent (ellipses: 1, 2 sigma)\n"
                 "and the others' fused intent", fontsize=9)

    for ax in axes:
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    # A scenario in map units says so: the square's side, and team distance in its units.
    u, k = (f" {sc.units}", sc.extent) if sc.units else ("", 1.0)
    side = f" on a {sc.extent:g}{u} square" if sc.units else ""
    fig.suptitle(f"{record['planner']}, {record['agents']} agents, seed {record['seed']}{side}: "
                 f"team distance {snap.at * k:.6g} of {snap.end * k:.6g}{u}, "
                 f"trace {snap.trace:.1f}")
    return list(axes)


def _intent(p: dict) -> Intent:
    return Intent(np.asarray(p["mean"], float), np.asarray(p["cov"], float))


def episode_figure(record: dict, at: float | None = None, agent: int = 0,
                   dpi: int = 80):
    """(figure, six axes) of the record at team distance `at` (None: the end)."""
    if not 0 <= agent < record["agents"]:
        raise PlotError("--agent", f"agent {agent} is not in this {record['agents']}-agent "
                                   "episode")
    fig = plt.figure(figsize=(12.5, 7.6), dpi=dpi, layout="constrained")
    axes = draw_episode(fig, record, snapshot(record, at), agent)
    return fig, axes


def animate_episode(record: dict, out: Path, agent: int = 0, frames: int = 24,
                    dpi: int = 60, fps: int = 4) -> None:
    """A GIF of the episode over team distance, one frame every end/frames."""
    from matplotlib.animation import PillowWriter

    end = snapshot(record).end
    fig = plt.figure(figsize=(12.5, 7.6), dpi=dpi, layout="constrained")
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, str(out), dpi):
        for at in np.linspace(0.0, end, frames + 1):
            fig.clear()
            draw_episode(fig, record, snapshot(record, float(at)), agent)
            writer.grab_frame()
        for _ in range(fps):  # linger on the last frame
            writer.grab_frame()
    plt.close(fig)


def default_name(record: dict, suffix: str) -> str:
    planner = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(record["planner"]))
    return f"plot-{planner}-{record['agents']}a-s{record['seed']}{suffix}"


def plot_record(path: Path, seed=None, at=None, out=None, animate=False, planner=None,
                agents=None, agent: int = 0, dpi: int = 80) -> Path:
    """`aid plot RECORD`: writes one PNG (or a GIF with animate); returns its path."""
    record = select(load_records(path), seed, planner, agents)
    if at is not None and at < 0:
        raise PlotError("--at", f"{at} is negative")
    if out is None:
        out = records_file(path).parent / default_name(record, ".gif" if animate else ".png")
    out.parent.mkdir(parents=True, exist_ok=True)
    if animate:
        if not 0 <= agent < record["agents"]:
            raise PlotError("--agent", f"agent {agent} is not in this episode")
        animate_episode(record, out, agent, dpi=max(20, dpi * 3 // 4))
    else:
        fig, _ = episode_figure(record, at, agent, dpi)
        fig.savefig(out, dpi=dpi)
        plt.close(fig)
    return out


# --- the bench picture ---------------------------------------------------------------------------


def bench_groups(records: list[dict]) -> tuple[list[str], list[int], dict]:
    planners = list(dict.fromkeys(r["planner"] for r in records))
    sizes = sorted({int(r["agents"]) for r in records})
    groups: dict[tuple[str, int], list[dict]] = {}
    for r in records:
        groups.setdefault((r["planner"], int(r["agents"])), []).append(r)
    return planners, sizes, groups


def mean_curve(recs: list[dict], xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std over episodes of trace against team distance, held after each end."""
    ys = []
    for r in recs:
        c = np.asarray(r["trace_curve"], float).reshape(-1, 2)
        ys.append(np.interp(xs, np.maximum.accumulate(c[:, 0]), c[:, 1]))
    ys = np.array(ys)
    return ys.mean(axis=0), ys.std(axis=0)


def bars(ax, planners, sizes, groups, key: str, ylabel: str) -> None:
    width = 0.8 / len(planners)
    for k, p in enumerate(planners):
        xs, means, stds = [], [], []
        for j, n in enumerate(sizes):
            if (p, n) in groups:
                v = np.array([r[key] for r in groups[(p, n)]], float)
                xs.append(j + (k - (len(planners) - 1) / 2) * width)
                means.append(v.mean())
                stds.append(v.std())
        ax.bar(xs, means, width, yerr=stds, capsize=3, color=COLORS[k % len(COLORS)],
               label=p)
    ax.set_xticks(range(len(sizes)), [f"{n} agents" for n in sizes])
    ax.set_ylabel(ylabel)


def bench_figure(records: list[dict], dpi: int = 80):
    planners, sizes, groups = bench_groups(records)
    ncols = 2 + len(sizes)
    fig, axes = plt.subplots(1, ncols, figsize=(4.2 * ncols, 3.8), dpi=dpi,
                             layout="constrained")
    bars(axes[0], planners, sizes, groups, "final_trace", "final covariance trace")
    axes[0].set_title("final trace (mean +- std)")
    axes[0].legend(fontsize=8)
    bars(axes[1], planners, sizes, groups, "wall_time_s", "seconds per episode")
    axes[1].set_title("time per episode (mean +- std)")
    times = [r["wall_time_s"] for r in records if r["wall_time_s"] > 0]
    if times and max(times) / min(times) > 50:  # planners differ by orders of magnitude
        axes[1].set_yscale("log")
    for ax, n in zip(axes[2:], sizes, strict=True):
        for k, p in enumerate(planners):
            recs = groups.get((p, n))
            if not recs:
                continue
            end = max(r["trace_curve"][-1][0] for r in recs)
            xs = np.linspace(0.0, end, 101)
            m, s = mean_curve(recs, xs)
            c = COLORS[k % len(COLORS)]
            ax.plot(xs, m, color=c, label=f"{p} ({len(recs)} ep.)")
            ax.fill_between(xs, m - s, m + s, color=c, alpha=0.2, lw=0)
        ax.set_title(f"trace against team distance, {n} agents")
        ax.set_xlabel("team distance")
        ax.set_ylabel("covariance trace")
        ax.legend(fontsize=8)
    return fig, list(axes)


def plot_bench(path: Path, out: Path | None = None, dpi: int = 80) -> Path:
    """`aid plot --bench DIR`: Table 1 and the trace curves as one PNG; returns its path."""
    if (path / "costbench.json").exists() or path.name == "costbench.json":
        return plot_costbench(path, out, dpi)  # a costbench's directory or file
    try:
        records = load_records(path)
    except PlotError as e:
        raise PlotError("--bench", str(e)) from None
    missing = [k for k in ("planner", "agents", "final_trace", "wall_time_s", "trace_curve")
               if any(k not in r for r in records)]
    if missing:
        raise PlotError("--bench", f"records lack {', '.join(missing)}")
    out = out or records_file(path).parent / "bench.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, _ = bench_figure(records, dpi)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def plot_costbench(path: Path, out: Path | None = None, dpi: int = 80) -> Path:
    """A costbench (launcher/costbench.py): decision time against team size and against
    budget, log-log, one line per planner and scoring path, with its fitted exponent."""
    file = path / "costbench.json" if path.is_dir() else path
    try:
        data = json.loads(file.read_text())
        curves = data["curves"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise PlotError("--bench", f"{file}: not a costbench result ({e})") from None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), dpi=dpi)
    fixed = data.get("fixed", {})
    titles = {"agents": f"decision time against team size (budget {fixed.get('budget')})",
              "budget": f"decision time against budget ({fixed.get('agents')} agents)"}
    for ax, axis in zip(axes, ("agents", "budget"), strict=True):
        mine = [c for c in curves if c["axis"] == axis]
        planners = sorted({c["planner"] for c in curves})  # one colour a planner
        for c in mine:
            label = c["planner"] + ("" if c["scoring"] == "fast" else f" ({c['scoring']})")
            ax.loglog(c["x"], c.get("decision_cpu_ms", c["decision_ms"]),
                      "o-" if c["scoring"] == "fast" else "o--",
                      color=COLORS[planners.index(c["planner"]) % len(COLORS)],
                      label=f"{label}: x^{c['fit']['b']:.2f}")
        xs = sorted({x for c in mine for x in c["x"]})
        ax.set_xticks(xs, [f"{x:g}" for x in xs])  # the measured sizes, not powers of ten
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        for fmt in (ax.yaxis.set_major_formatter, ax.yaxis.set_minor_formatter):
            fmt(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.set_title(titles[axis], fontsize=10)
        ax.set_xlabel("agents" if axis == "agents" else "budget")
        ax.set_ylabel("median CPU ms a decision")
        ax.grid(True, which="both", alpha=0.3)
        if mine:
            ax.legend(fontsize=7)
    fig.tight_layout()
    out = out or file.parent / "costbench.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
