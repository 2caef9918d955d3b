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

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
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


@app.command()
@with_scenario_options
def collect(
    expert: str = typer.Option("rigtree", help="planner spec whose decisions are recorded"),
    seeds: str = typer.Option("1000-1999", help="behaviour-cloning seeds (1000-4999)"),
    agents: int = typer.Option(3, help="team size"),
    workers: int = typer.Option(2, min=1, help="spawned worker processes"),
    out: Path = typer.Option(..., help="data directory (resumable; never committed)"),
    max_minutes: Optional[float] = typer.Option(None, help="stop after this many minutes"),
    shard_size: int = typer.Option(50, min=1, help="episodes per shard file"),
    scenario_overrides: dict = None,
):
    """Record expert demonstrations for behaviour cloning."""
    from rich.progress import Progress

    from trainer.expert_data import collect as run_collect

    planner_list(expert, "--expert")
    seed_list = seeds_option(seeds)
    warn_seed_range(seed_list, range(1000, 5000), "behaviour-cloning")
    sc = make_scenario(scenario_overrides, agents) if agents >= 1 else None
    if sc is None:
        raise bad("--agents", f"{agents} is below the minimum 1")
    with Progress(disable=not sys.stdout.isatty()) as prog:
        task = prog.add_task("collect", total=len(seed_list))
        try:
            result = run_collect(out, expert, sc, seed_list, workers, max_minutes,
                                 shard_size, lambda n: prog.advance(task, n))
        except ValueError as e:
            raise bad("--out", str(e)) from None
    typer.echo(f"collected {result['collected']} episodes, skipped {result['skipped']} "
               f"already present, {result['remaining']} left -> {out}")


def warn_seed_range(seeds: list[int], allowed: range, purpose: str) -> None:
    """Seeds outside their DESIGN.md range are allowed but said out loud."""
    outside = [s for s in seeds if s not in allowed]
    if outside:
        typer.echo(f"warning: {len(outside)} seeds outside the {purpose} range "
                   f"{allowed.start}-{allowed.stop - 1} (e.g. {outside[0]})", err=True)
    if any(s >= 10000 for s in seeds):
        raise bad("--seeds", "seeds from 10000 up are reserved: never train or tune on them")


def main() -> None:
    """Entry point: usage errors become one line naming the argument, exit code 2."""
    if sys.argv[1:2] != ["train"]:  # one BLAS thread: measured faster here, and fair
        from launcher.bench import single_thread_env

        single_thread_env()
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
