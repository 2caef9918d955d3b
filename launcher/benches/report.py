"""Printing bench summaries as Table-1-style tables."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table


def net_calls(row: dict) -> str:
    """Network evaluations per decision, e.g. '1 enc + 5 den' ('-' for none)."""
    ev = row.get("evaluations_per_decision") or {}
    short = {"encoder": "enc", "denoiser": "den"}
    return " + ".join(f"{v:.3g} {short.get(k, k)}" for k, v in sorted(ev.items())) or "-"


def print_summary(summary: dict, console: Console | None = None) -> None:
    console = console or Console(width=160)
    table = Table(title="final covariance trace (lower is better) and time per episode")
    named = any("member" in r for r in summary["rows"])  # a suite's: grouped by member
    for col in (["member"] if named else []) + ["planner", "agents", "episodes", "trace",
                                                 "time (s)", "decision p50/p95 (ms)",
                                                 "net calls"]:
        table.add_column(col)
    base = summary.get("baseline")
    if base:
        table.add_column(f"trace - {base} [95% CI]")
        table.add_column("time ratio")
    for r in summary["rows"]:
        cells = ([r.get("member", "")] if named else []) + [
                 r["planner"], str(r["agents"]), str(r["episodes"]),
                 f"{r['trace_mean']:.1f} +- {r['trace_std']:.1f}",
                 f"{r['time_mean_s']:.3f} +- {r['time_std_s']:.3f}",
                 f"{r['decision_ms_p50']:.1f} / {r['decision_ms_p95']:.1f}", net_calls(r)]
        if base:
            v = r.get("vs_baseline")
            if v and v.get("seeds"):
                lo, hi = v["trace_diff_ci95"]
                cells += [f"{v['trace_diff_mean']:+.1f} [{lo:+.1f}, {hi:+.1f}]",
                          f"{v['time_ratio_mean']:.2f}x"]
            else:
                cells += ["", ""]
        table.add_row(*cells)
    console.print(table)


def markdown_table(summary: dict) -> str:
    """The same table as Markdown, for docs/BENCHMARKS.md."""
    base = summary.get("baseline")
    named = any("member" in r for r in summary["rows"])
    head = (("| member " if named else "") + "| planner | agents | episodes | trace | time (s) "
            "| decision p50 / p95 (ms) | net calls |")
    sep = ("|---" if named else "") + "|---|---|---|---|---|---|---|"
    if base:
        head += f" trace - {base} [95% CI] | time ratio |"
        sep += "---|---|"
    lines = [head, sep]
    for r in summary["rows"]:
        line = ((f"| {r.get('member', '')} " if named else "") +
                f"| {r['planner']} | {r['agents']} | {r['episodes']} | "
                f"{r['trace_mean']:.1f} +- {r['trace_std']:.1f} | "
                f"{r['time_mean_s']:.3f} +- {r['time_std_s']:.3f} | "
                f"{r['decision_ms_p50']:.1f} / {r['decision_ms_p95']:.1f} | {net_calls(r)} |")
        if base:
            v = r.get("vs_baseline")
            if v and v.get("seeds"):
                lo, hi = v["trace_diff_ci95"]
                line += (f" {v['trace_diff_mean']:+.1f} [{lo:+.1f}, {hi:+.1f}] |"
                         f" {v['time_ratio_mean']:.2f}x |")
            else:
                line += " | |"
        lines.append(line)
    return "\n".join(lines)


def parts_table(summary: dict) -> str:
    """Per-decision timing parts (mean, p50, p95 in ms) as Markdown."""
    lines = ["| planner | agents | part | mean (ms) | p50 (ms) | p95 (ms) |",
             "|---|---|---|---|---|---|"]
    for r in summary["rows"]:
        for part, v in r["decision_ms_parts"].items():
            lines.append(f"| {r['planner']} | {r['agents']} | {part} | {v['mean']:.2f} | "
                         f"{v['p50']:.2f} | {v['p95']:.2f} |")
    return "\n".join(lines)
