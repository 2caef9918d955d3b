"""The `aid` command."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer
from typer.exceptions import TyperException

from launcher.commands import fit as fit_command
from launcher.commands import recordings as cli_recordings
from launcher.commands.options import (
    bad,
    check_connect,
    check_team_option,
    int_list,
    make_scenario,
    members_option,
    planner_list,
    seeds_for_option,
    seeds_option,
    warn_seed_range,
    with_scenario_options,
)
from launcher.commands.recordings import foxglove_port, record_path
from launcher.commands.train import train_app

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
    seeds: Optional[str] = typer.Option(None, help="seeds, e.g. 0-99 or 0-9,42 [default: "
                                        "0-99; a suite's 100-199]"),
    workers: int = typer.Option(2, min=1, help="spawned worker processes"),
    baseline: Optional[str] = typer.Option(None, help="planner for paired differences"),
    out: Optional[Path] = typer.Option(None, help="write records.jsonl and bench.json here"),
    family: Optional[str] = typer.Option(None, help="draw each seed's scenario from this "
                                         "family, a name or a .toml file of ranges (team "
                                         "size too, unless --agents)"),
    suite: Optional[str] = typer.Option(None, help="a validation suite (NAME, or "
                                        "NAME:MEMBER,... for some members): its members on "
                                        "every seed, a table row each (docs/FIELDS.md)"),
    resume: bool = typer.Option(False, "--resume", help="keep the episodes already in --out "
                                "(records.partial.jsonl of a stopped run) and run the rest"),
    seeds_for: list[str] = typer.Option([], "--seeds-for", help="PLANNER=SEEDS: fewer seeds "
                                        "for one planner (repeatable), e.g. rigtree-naive=0-9"),
    scenario_overrides: dict = None,
):
    """Benchmark planners in-process: a Table-1-style table of final trace and time."""
    from rich.progress import Progress

    from launcher.benches.bench import ResumeError
    from launcher.benches.bench import bench as run_bench
    from launcher.benches.report import print_summary

    specs = planner_list(planners)
    members, default_seeds = members_option(family, suite, scenario_overrides)
    sizes = int_list(agents, "--agents") if agents is not None else None
    seed_list = seeds_option(seeds or default_seeds)
    if baseline is not None and baseline not in specs:
        raise bad("--baseline", f"{baseline!r} is not among --planners ({planners})")
    if resume and out is None:
        raise bad("--resume", "needs --out, the directory of the bench to continue")
    own_seeds = seeds_for_option(seeds_for, specs, seed_list)
    base_sc = make_scenario(scenario_overrides, (sizes or [3])[0]).model_dump()
    for n in sizes or []:
        make_scenario(scenario_overrides, n)
    total = len(sizes or [0]) * len(members or [0]) * sum(len(own_seeds.get(s, seed_list))
                                                          for s in specs)
    with Progress(disable=not sys.stdout.isatty()) as prog:
        task = prog.add_task("bench", total=total)

        def progress(done: int, total: int) -> None:
            prog.update(task, completed=done)
            if not sys.stdout.isatty() and done % max(1, total // 20) == 0:
                typer.echo(f"bench: {done}/{total} episodes", err=True)

        try:
            _, summary = run_bench(specs, sizes, seed_list, base_sc, workers, baseline, out,
                                   progress, resume=resume, seeds_for=own_seeds,
                                   members=members)
        except ResumeError as e:
            raise bad("--resume", str(e)) from None
    print_summary(summary)
    if out is not None:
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
    family: Optional[str] = typer.Option(None, help="draw each seed's scenario from this "
                                         "family, a name or a .toml file of ranges (team "
                                         "size too, unless --agents)"),
    elite: int = typer.Option(0, min=0, help="also clone the search expert's E best planned "
                              "paths of each decision (shoot's), beside the walked one"),
    belief_seen: str = typer.Option("own", help="the belief the frames store: own, or peers "
                                    "(after the peers' planned waypoints), for a policy "
                                    "planning with belief_seen=peers"),
    scenario_overrides: dict = None,
):
    """Record expert demonstrations for behaviour cloning."""
    from rich.progress import Progress

    from agent_node.policy.planning import BELIEFS_SEEN
    from trainer.expert_data import collect as run_collect

    planner_list(expert, "--expert")
    if belief_seen not in BELIEFS_SEEN:
        raise bad("--belief-seen", f"expected one of {', '.join(BELIEFS_SEEN)}, got "
                  f"{belief_seen!r}")
    seed_list = seeds_option(seeds)
    warn_seed_range(seed_list, range(1000, 5000), "behaviour-cloning")
    members, _ = members_option(family, None, scenario_overrides)
    fam = members[0].family if members else None
    sc = make_scenario(scenario_overrides, agents if agents is not None else 3)  # --agents < 1
    with Progress(disable=not sys.stdout.isatty()) as prog:
        task = prog.add_task("collect", total=len(seed_list))
        written = 0

        def advance(n: int) -> None:  # a log line per shard where no bar is drawn
            nonlocal written
            written += n
            prog.advance(task, n)
            if not sys.stdout.isatty():
                typer.echo(f"collect: {written} episodes written to {out}", err=True)

        try:
            result = run_collect(out, expert, sc, seed_list, workers, max_minutes,
                                 shard_size, advance, family=fam, agents=agents,
                                 elite=elite, belief_seen=belief_seen)
        except ValueError as e:
            raise bad("--out", str(e)) from None
    typer.echo(f"collected {result['collected']} episodes, skipped {result['skipped']} "
               f"already present, {result['remaining']} left -> {out}")


app.add_typer(train_app, name="train")


@app.command()
@with_scenario_options
def run(
    agents: int = typer.Option(3, min=1, help="team size"),
    planner: str = typer.Option("rigtree", help="planner spec NAME[:CHECKPOINT_DIR]"),
    planner_for: Optional[list[str]] = typer.Option(
        None, "--planner-for", help="ID=SPEC: another planner for one agent (repeatable)"),
    seed: int = typer.Option(0, min=0, help="episode seed"),
    lockstep: bool = typer.Option(False, help="reproduce the in-process event order exactly"),
    order: str = typer.Option("sequential", help="free-running decision order: sequential "
                              "(wait, up to --order-deadline, for the plans of the peers "
                              "that come before, as the engine's sequential assignment) or "
                              "async (the old order: only wait while ahead of a peer)"),
    order_deadline: float = typer.Option(2.0, help="seconds an agent waits for the plans of "
                                         "the peers before it (sequential order)"),
    out: Optional[Path] = typer.Option(None, help="run directory [default: runs/run-...]"),
    port: str = typer.Option("7447", help="router port on 127.0.0.1; 0 or auto: a free one"),
    connect: Optional[str] = typer.Option(None, help="join this router (tcp/HOST:PORT) "
                                          "instead of starting one"),
    team: str = typer.Option("aid", help="team name (keys aid/<team>/...)"),
    timeout: float = typer.Option(600.0, min=1.0, help="give up after this many seconds"),
    spawn_agents: Optional[str] = typer.Option(
        None, help="agent ids to spawn here, e.g. 0-4 or none [default: all]; the others "
        "are started by hand (python -m agent_node), e.g. on other machines"),
    record: Optional[Path] = typer.Option(None, help="record every bus message of the team "
                                          "(and the derived Foxglove channels) to this MCAP "
                                          "file"),
    foxglove: Optional[str] = typer.Option(None, help="serve the team live to Foxglove on "
                                           "ws://127.0.0.1:PORT (0 or auto: a free port)"),
    insecure: bool = typer.Option(False, help="an open bus for debugging: no identities, "
                                  "no access control (anyone may publish as any agent)"),
    security: Optional[Path] = typer.Option(None, help="the security directory to use "
                                            "(python -m belief_service.transport.auth) [default: a "
                                            "new one in the run directory]"),
    listen: Optional[list[str]] = typer.Option(None, help="another endpoint for the "
                                               "router, e.g. tls/10.0.0.1:7448 for the "
                                               "other machines' routers (repeatable)"),
    scenario_overrides: dict = None,
):
    """One episode with every agent a separate process on the zenoh bus."""
    from launcher.commands.run import parse_run_options, run_command

    cfg = parse_run_options(scenario_overrides, agents, planner, planner_for, seed, lockstep,
                            out, port, connect, team, timeout, spawn_agents, order,
                            order_deadline, insecure, security, listen)
    cfg.record = record_path(record, "--record") if record is not None else None
    cfg.foxglove = foxglove_port(foxglove, "--foxglove") if foxglove is not None else None
    code = run_command(cfg)
    if code:  # sys.exit, not typer.Exit: main() drops the code typer returns for an Exit
        sys.exit(code)


@app.command()
def swap(
    agent: int = typer.Option(..., min=0, help="agent id"),
    checkpoint: Path = typer.Option(..., help="checkpoint directory to load"),
    team: str = typer.Option("aid", help="team name"),
    connect: str = typer.Option("tcp/127.0.0.1:7447", help="router to connect to"),
    timeout: float = typer.Option(30.0, min=0.1, help="seconds to wait for the agent"),
    credentials: Optional[Path] = typer.Option(
        None, help="the operator credential (RUN_DIR/security/operator.json)"),
):
    """Swap one running agent's checkpoint; it validates it or refuses and keeps the old."""
    from launcher.commands.swap import request_swap

    check_team_option(team)
    try:
        reply = request_swap(connect, team, agent, str(checkpoint.resolve()), timeout,
                             credentials)
    except Exception as e:  # zenoh cannot connect: say where
        raise bad("--connect", f"cannot reach {connect}: {e}") from None
    if reply is None:
        typer.echo(f"aid: error: agent {agent} of team {team!r} did not answer"
                   + ("" if credentials else " (a secure run answers only its operator "
                      "credential: --credentials RUN_DIR/security/operator.json)"), err=True)
        sys.exit(1)
    if not reply.ok:
        typer.echo(f"refused: {reply.reason} (agent {agent} keeps version {reply.version})")
        sys.exit(1)
    typer.echo(f"agent {agent} now runs version {reply.version}")


@app.command()
def plot(
    record: Optional[Path] = typer.Argument(
        None, help="run directory, bench output, or a records.jsonl/record.jsonl file"),
    episode: Optional[int] = typer.Option(None, help="the seed of the episode to draw"),
    at: Optional[float] = typer.Option(None, help="team distance to draw (default: the end)"),
    out: Optional[Path] = typer.Option(None, help="output file (default: beside the record)"),
    animate: bool = typer.Option(False, help="write a GIF of the episode over distance"),
    planner: Optional[str] = typer.Option(None, help="pick the record of this planner"),
    agents: Optional[int] = typer.Option(None, help="pick the record of this team size"),
    agent: int = typer.Option(0, help="the agent whose own intent is drawn"),
    dpi: int = typer.Option(80, min=20, max=600, help="pixels per inch of the picture"),
    bench_dir: Optional[Path] = typer.Option(None, "--bench",
                                             help="draw a bench (Table 1, trace curves), or a "
                                             "costbench DIR or cost-growth CSV"),
):
    """Draw an episode (the paper's Fig. 1) or a bench (Table 1 and trace curves)."""
    from launcher.recording.plot import PlotError, plot_bench, plot_record

    if (record is None) == (bench_dir is None):
        raise bad("RECORD", "give a RECORD to draw an episode, or --bench DIR (not both)")
    try:
        if bench_dir is not None:
            path = plot_bench(bench_dir, out, dpi)
        else:
            path = plot_record(record, episode, at, out, animate, planner, agents, agent, dpi)
    except PlotError as e:
        raise bad(e.param, str(e)) from None
    typer.echo(f"wrote {path}")


@app.command()
def spy(
    keyexpr: Optional[str] = typer.Argument(
        None, help="key expression to watch (default: aid/**, or aid/<team>/** with --team)"),
    connect: str = typer.Option("tcp/127.0.0.1:7447", help="router endpoint"),
    team: Optional[str] = typer.Option(None, help="only this team (--stats: default aid)"),
    echo: bool = typer.Option(False, help="print every message"),
    json_out: bool = typer.Option(False, "--json", help="JSON lines: a summary every "
                                  "--interval (with --echo: every message)"),
    duration: Optional[float] = typer.Option(None, help="stop after this many seconds"),
    interval: float = typer.Option(1.0, help="seconds between summaries and refreshes"),
    stats: bool = typer.Option(False, "--stats", help="read every agent's stats queryable"),
    credentials: Optional[Path] = typer.Option(
        None, help="a credential file: the run's read-only RUN_DIR/security/spy.json"),
):
    """Watch the bus: per key the type, rate, bandwidth and latest message, and who is alive."""
    import json

    from rich.console import Console

    from belief_service.transport.bus import BusError
    from launcher.recording import spy as spy_mod

    if team is not None:
        check_team_option(team)
    if duration is not None and duration <= 0:
        raise bad("--duration", f"{duration} is not a positive number of seconds")
    if interval <= 0:
        raise bad("--interval", f"{interval} is not a positive number of seconds")
    check_connect(connect)
    try:
        if stats:
            rows = spy_mod.stats(connect, team or "aid", credentials=credentials)
            if json_out:
                for r in rows:
                    typer.echo(json.dumps(r))
            else:
                Console().print(spy_mod.stats_table(rows, team or "aid"))
            if not any("counters" in r for r in rows):
                typer.echo(f"aid: no agent answered on aid/{team or 'aid'}/agent/*/stats",
                           err=True)
                sys.exit(1)
            return
        keyexpr = keyexpr or (f"aid/{team}/**" if team else "aid/**")
        try:
            spy_mod.check_keyexpr(keyexpr)
        except ValueError as e:
            raise bad("KEYEXPR", str(e)) from None
        spy_mod.watch(connect, keyexpr, team, duration, echo, json_out, interval,
                      credentials=credentials)
    except BusError as e:
        raise bad("--connect", str(e)) from None


for command in (cli_recordings.record, cli_recordings.view, cli_recordings.replay):
    app.command()(command)
app.command()(fit_command.fit)


def main() -> None:
    """Entry point: usage errors become one line naming the argument, exit code 2."""
    from belief_service.transport.supervise import keep_freed_memory, pin_env

    if sys.argv[1:2] != ["train"]:  # one BLAS thread: measured faster here, and fair
        pin_env()
    else:
        keep_freed_memory()
    try:
        sys.exit(app(standalone_mode=False) or 0)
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
