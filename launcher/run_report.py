"""What `aid run` says at the end: summary.json and the table printed from it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from launcher.run import Team


def summarize(team: Team, record: dict, stats: dict[int, dict]) -> dict:
    """summary.json: the record's outcome and every agent's line of the table."""
    agents = []
    for i in range(team.n):
        c = stats.get(i, {})
        agents.append({"agent": i, "planner": team.cfg.planners[i],
                       "distance": record["distances"][i],
                       "decisions": sum(1 for d in record["decisions"] if d["agent"] == i),
                       "fused": c.get("fused"), "rejected": c.get("rejected", 0 if c else None),
                       "gaps": c.get("gaps", 0 if c else None),
                       "status": ("dead" if i in record["dead_agents"] else
                                  "hung" if i in record["hung_agents"] else
                                  "done" if record["complete"] or not any(
                                      f"agent {i} " in w for w in record.get("outcome", []))
                                  else "unfinished")})
    summary = {"run_dir": str(team.run_dir), "seed": record["seed"],
               "planner": record["planner"], "lockstep": record["lockstep"],
               "order": record.get("order", "lockstep" if record["lockstep"] else "async"),
               "final_trace": record["final_trace"], "wall_time_s": record["wall_time_s"],
               "complete": record["complete"], "outcome": record.get("outcome", []),
               "dead_agents": record["dead_agents"],
               "hung_agents": record["hung_agents"], "agents": agents,
               # the map's units: distances above are in unit-square terms, as in records
               "units": record["scenario"].get("units", ""),
               "extent": record["scenario"].get("extent", 1.0)}
    (team.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def print_summary(summary: dict, console) -> None:
    from rich.table import Table

    mode = ("lockstep" if summary["lockstep"]
            else f"free-running, {summary['order']} order")
    table = Table(title=f"final trace {summary['final_trace']:.6f}  "
                        f"({summary['wall_time_s']:.2f} s, seed {summary['seed']}, {mode})",
                  title_justify="left")
    units, extent = summary.get("units", ""), summary.get("extent", 1.0)
    for col in ("agent", "planner", f"distance ({units})" if units else "distance",
                "decisions", "fused", "rejected", "gaps", "status"):
        table.add_column(col)
    for a in summary["agents"]:
        row = {**a, "distance": a["distance"] * extent if units else a["distance"]}
        table.add_row(*[str(row[k]) if row[k] is not None else "-" for k in
                        ("agent", "planner", "distance", "decisions", "fused", "rejected",
                         "gaps", "status")])
    console.print(table)
    if not summary["complete"]:
        console.print("[bold red]incomplete:[/] " + "; ".join(summary["outcome"]
                                                              or ["no reason recorded"]))
    console.print(f"run directory: {summary['run_dir']}")


def recorder_ready(log: Path) -> str:
    """The recorder's ready line (its Foxglove address), from its log."""
    for line in log.read_text().splitlines():
        if line.startswith('{"event": "ready"'):
            url = json.loads(line).get("foxglove")
            return f"foxglove: {url} (layout: docs/foxglove_layout.json)"
    return f"foxglove: see {log}"
