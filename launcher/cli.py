"""The `aid` command."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer
from typer.exceptions import TyperException

from launcher.options import (
    bad,
    int_list,
    make_scenario,
    planner_list,
    seeds_option,
    with_scenario_options,
)

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="AID: multi-agent informative path planning with diffusion intent.")


@app.callback()
def root() -> None:
    """AID: multi-agent informative path planning with diffusion intent."""


@app.command()
@with_scenario_options
def bench(
    planners: str = typer.Option("rigtree,greedy", help="comma-separated planner specs"),
    agents: str = typer.Option("3", help="team sizes, e.g. 3,5,10"),
    seeds: str = typer.Option("0-99", help="seeds, e.g. 0-99 or 0-9,42"),
    workers: int = typer.Option(2, min=1, help="spawned worker processes"),
    baseline: Optional[str] = typer.Option(None, help="planner for paired differences"),
    out: Optional[Path] = typer.Option(None, help="write records.jsonl and bench.json here"),
    scenario_overrides: dict = None,
):
    """Benchmark planners in-process: a Table-1-style table of final trace and time."""
    from rich.progress import Progress

    from launcher.bench import run_jobs, summarize, write_outputs
    from launcher.report import print_summary

    specs = planner_list(planners)
    sizes = int_list(agents, "--agents")
    seed_list = seeds_option(seeds)
    if baseline is not None and baseline not in specs:
        raise bad("--baseline", f"{baseline!r} is not among --planners ({planners})")
    base_sc = make_scenario(scenario_overrides, sizes[0]).model_dump()
    for n in sizes:
        make_scenario(scenario_overrides, n)
    jobs = [(s, n, seed) for s in specs for n in sizes for seed in seed_list]
    records = []
    with Progress(transient=False) as prog:
        task = prog.add_task("bench", total=len(jobs))
        for rec in run_jobs(jobs, base_sc, workers, lambda: prog.advance(task)):
            records.append(rec)
    summary = summarize(records, baseline)
    print_summary(summary)
    if out is not None:
        write_outputs(out, records, summary, sys.argv, workers)
        typer.echo(f"wrote {out}/records.jsonl and {out}/bench.json")


def main() -> None:
    """Entry point: usage errors become one line naming the argument, exit code 2."""
    try:
        app(standalone_mode=False)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except typer.Abort:
        typer.echo("aid: aborted", err=True)
        sys.exit(130)
    except TyperException as e:  # click-style usage errors (bad option or value)
        message = e.format_message() if hasattr(e, "format_message") else str(e)
        typer.echo(f"aid: error: {message}", err=True)
        sys.exit(getattr(e, "exit_code", 2))


if __name__ == "__main__":
    main()
