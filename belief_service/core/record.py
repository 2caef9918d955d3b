"""The episode record (docs/DESIGN.md "Records"): one JSON object an episode, the same for
the in-process engine, the monitor of a bus run and a record rebuilt from a recording;
each adds its own fields after these."""

from __future__ import annotations


def planner_label(specs: dict[int, str]) -> str:
    """The record's `planner`: the one spec of the team, or `0=SPEC,1=SPEC,...`."""
    names = sorted(set(specs.values()))
    return names[0] if len(names) == 1 else ",".join(f"{j}={s}" for j, s in specs.items())


def episode_record(*, seed: int, planner: str, agents: int, scenario: dict,
                   trace_curve: list, wall_time_s: float | None, decisions: list,
                   paths: list, intents: list, measurements: list, stuck_agents: list,
                   **extra) -> dict:
    """The common fields, in their order; the final trace is the curve's last point."""
    return {
        "seed": seed,
        "planner": planner,
        "agents": agents,
        "scenario": scenario,
        "final_trace": trace_curve[-1][1] if trace_curve else None,
        "wall_time_s": wall_time_s,
        "decisions": decisions,
        "trace_curve": trace_curve,
        "paths": paths,
        "intents": intents,
        "measurements": measurements,
        "stuck_agents": stuck_agents,
        **extra,
    }
