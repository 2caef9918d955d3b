"""`aid plot --bench`: the pictures of benches. A bench's records give Table 1 and the
trace curves; a costbench (launcher/benches/costbench.py: its costbench.json, or the per-episode CSV
of `--csv`) gives decision time against team size and against budget, with the fitted
growth (launcher/benches/growth.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np

from launcher.recording.plot_records import COLORS, PlotError, load_records, records_file

matplotlib.use("Agg")  # files only, never a window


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
    """`aid plot --bench DIR`: Table 1 and the trace curves as one PNG; returns its path. A
    costbench's directory, costbench.json or per-episode CSV draws the cost growth."""
    if path.suffix == ".csv":
        return plot_growth(path, out, dpi)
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
    """A costbench's costbench.json (launcher/benches/costbench.py), drawn as plot_growth."""
    file = path / "costbench.json" if path.is_dir() else path
    try:
        rows = json.loads(file.read_text())["rows"]
        fig, _ = growth_figure(rows, dpi)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise PlotError("--bench", f"{file}: not a costbench result ({e})") from None
    return save(fig, out or file.parent / "costbench.png", dpi)


def plot_growth(path: Path, out: Path | None = None, dpi: int = 80) -> Path:
    """A cost-growth CSV (`python -m launcher.benches.costbench --csv FILE`): decision time against
    team size and against budget, with each fitted exponent and its interval."""
    from launcher.benches.growth import read_csv

    try:
        rows = read_csv(path)
    except ValueError as e:
        raise PlotError("--bench", str(e)) from None
    fig, _ = growth_figure(rows, dpi)
    return save(fig, out or path.with_suffix(".png"), dpi)


def save(fig, out: Path, dpi: int) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def growth_figure(rows: list[dict], dpi: int = 80):
    """Two log-log panels (team size, budget): every episode's median CPU ms a decision as
    a dot, the median over seeds as a line, the fitted power law dashed, one colour a
    planner (the earlier scoring path, if measured, in dotted lines)."""
    from launcher.benches.growth import AXES, curves

    fig, axes = plt.subplots(1, 2, figsize=(11.5, 4.4), dpi=dpi, layout="constrained")
    planners = list(dict.fromkeys(r["planner"] for r in rows))  # one colour a planner
    fixed = {axis: sorted({r["budget" if axis == "agents" else "agents"] for r in rows
                           if r["axis"] == axis}) for axis in AXES}
    for ax, axis in zip(axes, AXES, strict=True):
        mine = curves(rows, axis)
        for c in mine:
            color = COLORS[planners.index(c["planner"]) % len(COLORS)]
            own = [r for r in rows if r["axis"] == axis and r["planner"] == c["planner"]
                   and r["scoring"] == c["scoring"]]
            ax.loglog([r[axis] for r in own], [r["decision_cpu_ms"] for r in own], ".",
                      color=color, alpha=0.35, ms=5)
            f = c["fit"]
            interval = "" if math.isnan(f["lo"]) else f" [{f['lo']:.2f}, {f['hi']:.2f}]"
            name = c["planner"] + ("" if c["scoring"] == "fast" else f" ({c['scoring']})")
            ax.loglog(c["x"], c["decision_cpu_ms"], "o-" if c["scoring"] == "fast" else "o:",
                      color=color, label=f"{name}: x^{f['b']:.2f}{interval}")
            if not math.isnan(f["b"]):
                xs = np.geomspace(min(c["x"]), max(c["x"]), 50)
                ax.loglog(xs, f["a"] * xs ** f["b"], "--", color=color, lw=0.9, alpha=0.7)
        xs = sorted({x for c in mine for x in c["x"]})
        ns = {}  # the belief's median size at a decision, per budget (any planner's)
        for c in mine:
            ns.update(zip(c["x"], c["measurements"], strict=False))
        labels = [f"{x:g}" + (f"\n(n {ns[x]:.0f})" if axis == "budget" and x in ns else "")
                  for x in xs]
        ax.set_xticks(xs, labels)  # the measured sizes, not powers of ten
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.FuncFormatter(  # 2 and 5 a decade
            lambda v, _: f"{v:g}" if f"{v:.0e}"[0] in "25" else ""))
        held = ", ".join(f"{v:g}" for v in fixed[axis])
        ax.set_title(f"decision time against team size (budget {held})" if axis == "agents"
                     else f"decision time against budget ({held} agents)", fontsize=10)
        ax.set_xlabel("agents" if axis == "agents" else
                      "budget (n: median measurements at a decision)")
        ax.set_ylabel("median CPU ms a decision")
        ax.grid(True, which="both", alpha=0.3)
        if mine:
            ax.legend(fontsize=7, title="fit t = a x^b, b [95% CI]", title_fontsize=7)
    return fig, list(axes)
