"""`aid plot`: pictures of recorded episodes (the paper's Fig. 1); the bench pictures are in
launcher/recording/plot_bench.py, reading records in launcher/recording/plot_records.py.

An episode record holds every measurement, so the beliefs are rebuilt here with
belief_service rather than stored: the GP from the measurements, the truth from the seed.
"Team distance" is the sum of the agents' travelled distances, as in `trace_curve`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Ellipse

from agent_node.core.intent import Intent, fuse_intents
from agent_node.core.planner import points_at
from belief_service.core.field import Environment, grid_points, new_belief
from belief_service.core.gp import GP
from belief_service.core.metric import covariance_trace, high_interest
from belief_service.core.raster import FieldError
from belief_service.core.scenario import Scenario
from belief_service.core.sources import describe
from launcher.recording.plot_bench import bench_figure, plot_bench  # noqa: F401  (aid plot --bench)
from launcher.recording.plot_records import (  # noqa: F401  (the names `aid plot` and its tests
                                               # use)
    COLORS,
    PlotError,
    load_records,
    records_file,
    select,
)

matplotlib.use("Agg")  # files only, never a window

EPS = 1e-6
FINE = 100  # points per axis for the truth and the intent density (the GP lives on its grid)
EXTENT = (0.0, 1.0, 0.0, 1.0)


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

