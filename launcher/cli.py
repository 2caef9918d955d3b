"""The `aid` command."""

from __future__ import annotations

import json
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
    partial = None
    if out is not None:  # records land on disk as they come: a crash keeps what ran
        out.mkdir(parents=True, exist_ok=True)
        partial = open(out / "records.partial.jsonl", "w")
    with Progress(disable=not sys.stdout.isatty()) as prog:
        task = prog.add_task("bench", total=len(jobs))
        for rec in run_jobs(jobs, base_sc, workers, lambda: prog.advance(task)):
            records.append(rec)
            if partial is not None:
                partial.write(json.dumps(rec) + "\n")
                partial.flush()
            if not sys.stdout.isatty() and len(records) % max(1, len(jobs) // 20) == 0:
                typer.echo(f"bench: {len(records)}/{len(jobs)} episodes", err=True)
    summary = summarize(records, baseline)
    print_summary(summary)
    if out is not None:
        partial.close()
        write_outputs(out, records, summary, sys.argv, workers)
        (out / "records.partial.jsonl").unlink()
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
    sc = make_scenario(scenario_overrides, agents)  # names --agents when it is below 1
    with Progress(disable=not sys.stdout.isatty()) as prog:
        task = prog.add_task("collect", total=len(seed_list))
        try:
            result = run_collect(out, expert, sc, seed_list, workers, max_minutes,
                                 shard_size, lambda n: prog.advance(task, n))
        except ValueError as e:
            raise bad("--out", str(e)) from None
    typer.echo(f"collected {result['collected']} episodes, skipped {result['skipped']} "
               f"already present, {result['remaining']} left -> {out}")


train_app = typer.Typer(help="Train the diffusion policy: behaviour cloning, then DPPO.",
                        no_args_is_help=True)
app.add_typer(train_app, name="train")


@train_app.command("bc")
def train_bc_cmd(
    data: Path = typer.Option(..., help="expert data directory from `aid collect`"),
    out: Path = typer.Option(..., help="output directory (best/, last/, train_log.csv)"),
    preset: str = typer.Option("cpu", help="model size: cpu, reference or tiny"),
    steps: int = typer.Option(20000, min=1, help="optimizer steps"),
    batch: int = typer.Option(256, min=1, help="observations per step"),
    n_noise: int = typer.Option(4, min=1, help="noise draws per observation"),
    lr: float = typer.Option(3e-4, help="peak AdamW learning rate"),
    warmup: int = typer.Option(500, min=0, help="linear warm-up steps before the cosine"),
    eval_every: int = typer.Option(1000, min=1, help="steps between evaluations"),
    eval_seeds: str = typer.Option("100-115", help="validation seeds (100-199)"),
    device: str = typer.Option("cpu", help="cpu or cuda"),
    threads: int = typer.Option(2, min=1, help="torch threads"),
    resume: bool = typer.Option(False, help="continue from OUT/train_state.pt"),
    max_minutes: Optional[float] = typer.Option(None, help="stop after this many minutes"),
    planning: Optional[str] = typer.Option(
        None, help="the checkpoint's planning settings, e.g. candidates=16,virtual=mean "
        "(used by its evaluations too) [default: none, the paper's 5 and value 0]"),
    init: Optional[Path] = typer.Option(None, help="start from this checkpoint's weights "
                                        "(same preset)"),
):
    """Behaviour cloning on expert demonstrations; keeps the best validation checkpoint."""
    import torch
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from trainer.bc import PRESETS, BCConfig, train_bc

    if preset not in PRESETS:
        raise bad("--preset", f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise bad("--device", "CUDA is not available on this machine")
    if not (data / "config.json").exists():
        raise bad("--data", f"{data} holds no expert data (run `aid collect` first)")
    seed_list = seeds_option(eval_seeds, "--eval-seeds")
    warn_seed_range(seed_list, range(100, 200), "validation")
    plan_cfg = planning_option(planning, "--planning")
    if init is not None:
        planner_list(f"diffusion:{init}", "--init")  # loadable, or say why not
        from agent_node.policy.checkpoint import load_checkpoint

        if load_checkpoint(init).config != PRESETS[preset]():
            raise bad("--init", f"{init} is not a checkpoint of preset {preset!r}")
    torch.set_num_threads(threads)
    cfg = BCConfig(preset=preset, steps=steps, batch=batch, n_noise=n_noise, lr=lr,
                   warmup=warmup, eval_every=eval_every, eval_seeds=seed_list, device=device,
                   max_minutes=max_minutes, planning=plan_cfg, init=init)
    cols = [TextColumn("bc"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
            TextColumn("loss {task.fields[loss]:.4f}"), TimeRemainingColumn()]
    with Progress(*cols, disable=not sys.stdout.isatty()) as prog:
        task = prog.add_task("bc", total=steps, loss=float("nan"))
        summary = train_bc(data, out, cfg, resume,
                           lambda s, loss: prog.update(task, completed=s, loss=loss))
    typer.echo(f"trained {summary['steps']} steps in {summary['wall_time_s']:.0f} s; best "
               f"validation trace {summary['best_eval_trace']:.2f} -> {out}/best")


from launcher.train_ppo import train_ppo_cmd  # noqa: E402

train_app.command("ppo")(with_scenario_options(train_ppo_cmd))


@train_app.command("dppo")
@with_scenario_options
def train_dppo_cmd(
    init: Optional[Path] = typer.Option(None, help="behaviour-cloned checkpoint to fine-tune"),
    out: Path = typer.Option(..., help="run directory (last/, best/, train_log.csv, "
                             "curves.png, train_state.pt)"),
    workers: int = typer.Option(2, min=0, help="rollout worker processes spawned here "
                                "(0: only workers started by hand with --connect)"),
    resume: bool = typer.Option(False, help="continue the run in OUT after a stop or crash"),
    connect: Optional[str] = typer.Option(None, help="join this router (tcp/HOST:PORT) "
                                          "instead of starting one"),
    port: str = typer.Option("7447", help="router port on 127.0.0.1; 0 or auto: a free one"),
    run_name: Optional[str] = typer.Option(None, "--run", help="run name in the keys "
                                           "aid/train/<run>/ [default: OUT's name]"),
    scale: str = typer.Option("cpu", help="preset: cpu (6 episodes, 4 epochs, 150 iterations, "
                              "actor lr 2e-4, clip 0.005-0.05, shaped reward) or reference "
                              "(50, 10, 500, 1e-5, 0.001-0.01, terminal)"),
    iterations: Optional[int] = typer.Option(None, min=1,
                                             help="total iterations (default: --scale's)"),
    episodes_per_iter: Optional[int] = typer.Option(None, min=1, help="team episodes an "
                                                    "iteration (default: --scale's)"),
    epochs: Optional[int] = typer.Option(None, min=1,
                                         help="PPO epochs an iteration (default: --scale's)"),
    minibatch: Optional[int] = typer.Option(None, min=1,
                                            help="decisions a minibatch (default: --scale's)"),
    agents: int = typer.Option(3, min=1, help="team size"),
    eval_every: int = typer.Option(10, min=0, help="iterations between evaluations"),
    eval_seeds: str = typer.Option("100-129", help="validation seeds (100-199); 'none': skip"),
    max_minutes: Optional[float] = typer.Option(None, help="stop after this many minutes"),
    actor_lr: Optional[float] = typer.Option(None, help="learning rate of the fine-tuned "
                                             "denoiser (default: --scale's)"),
    critic_lr: float = typer.Option(1e-4, help="learning rate of the critic"),
    critic_warmup: int = typer.Option(2, min=0, help="iterations with the actor frozen"),
    std_floor: float = typer.Option(0.1, help="sampling and log-prob std floor"),
    floor_units: str = typer.Option("model", help="model: the floor in normalised action "
                                    "units (DPPO's; 0.1 = 0.01 raw); raw: in world units "
                                    "(0.1 = the reference's, 1.0 in model units)"),
    logprob_elements: str = typer.Option("executed", help="executed (the T_a=2 executed "
                                         "waypoints) or all (8)"),
    train_encoder: bool = typer.Option(False, help="also fine-tune a copy of the encoder"),
    reward: Optional[str] = typer.Option(None, help="terminal (r_f at each agent's last "
                                         "decision, the reference) or shaped (the same sum, "
                                         "paid per decision as the team trace falls) "
                                         "(default: --scale's)"),
    clip_base: Optional[float] = typer.Option(None, help="PPO clip of the noisiest "
                                              "fine-tuned step (default: --scale's)"),
    clip_final: Optional[float] = typer.Option(None, help="PPO clip of the step that outputs "
                                               "the action (default: --scale's)"),
    target_kl: Optional[float] = typer.Option(None, help="skip the rest of an iteration's "
                                              "minibatches once one's approx-KL exceeds this"),
    threads: int = typer.Option(2, min=1, help="torch threads of the trainer"),
    plot_only: bool = typer.Option(False, help="only redraw OUT/curves.png from the log"),
    scenario_overrides: dict = None,
):
    """DPPO fine-tuning of the last denoising steps: a trainer and rollout workers on zenoh."""
    from trainer.dppo import SCALES, TrainConfig, TrainError, plot_curves, train_dppo
    from trainer.dppo_core import DPPOConfig

    if plot_only:
        if not (out / "train_log.csv").exists():
            raise bad("--out", f"{out} has no train_log.csv")
        typer.echo(f"wrote {plot_curves(out)}")
        return
    if scale not in SCALES:
        raise bad("--scale", f"unknown scale {scale!r} (choose from {', '.join(SCALES)})")
    preset = SCALES[scale]
    if init is None:
        raise bad("--init", "give the behaviour-cloned checkpoint to fine-tune")
    planner_list(f"diffusion:{init}", "--init")  # a loadable checkpoint, or say why not
    seed_list = [] if eval_seeds.strip() == "none" else seeds_option(eval_seeds, "--eval-seeds")
    warn_seed_range(seed_list, range(100, 200), "validation")
    if connect is not None and not connect.startswith(("tcp/", "udp/", "quic/", "tls/")):
        raise bad("--connect", f"{connect!r} is not an endpoint like tcp/HOST:PORT")
    try:
        port_n = 0 if port.strip().lower() == "auto" else int(port)
    except ValueError:
        raise bad("--port", f"{port!r} is not a port number or 'auto'") from None
    try:
        dppo = DPPOConfig(actor_lr=preset["actor_lr"] if actor_lr is None else actor_lr,
                          critic_lr=critic_lr, critic_warmup=critic_warmup,
                          std_floor=std_floor, floor_units=floor_units,
                          logprob_elements=logprob_elements, train_encoder=train_encoder,
                          reward=reward or preset["reward"],
                          clip_base=preset["clip_base"] if clip_base is None else clip_base,
                          clip_final=preset["clip_final"] if clip_final is None else clip_final,
                          target_kl=target_kl, epochs=epochs or preset["epochs"],
                          minibatch=minibatch or preset["minibatch"])
    except ValueError as e:
        names = (("std_floor", "--std-floor"), ("floor_units", "--floor-units"),
                 ("reward", "--reward"), ("clip", "--clip-base"), ("target_kl", "--target-kl"),
                 ("logprob", "--logprob-elements"))
        raise bad(next((f for k, f in names if k in str(e)), "--reward"), str(e)) from None
    cfg = TrainConfig(init=init, out=out, scenario=make_scenario(scenario_overrides, agents),
                      dppo=dppo, scale=scale, iterations=iterations or preset["iterations"],
                      episodes_per_iter=episodes_per_iter or preset["episodes_per_iter"],
                      workers=workers, run=run_name, port=port_n, connect=connect,
                      eval_every=eval_every, eval_seeds=seed_list, max_minutes=max_minutes,
                      resume=resume, threads=threads)
    from belief_service.bus import BusError

    try:
        summary = train_dppo(cfg, typer.echo)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: workers are stopped, the state is kept
        typer.echo(f"dppo: stopped; `--resume` continues the run in {out}", err=True)
        raise typer.Exit(130) from None
    except TrainError as e:
        raise bad(e.param, str(e)) from None
    except BusError as e:
        raise bad("--connect" if connect else "--port", str(e)) from None
    best = summary["best_eval_trace"]
    where = (f"best validation trace {best:.2f} -> {out}/best" if best != float("inf")
             else f"not evaluated -> {out}/last")
    typer.echo(f"dppo: {summary['iterations']} iterations in {summary['wall_time_s']:.0f} s; "
               f"{where}; curves {summary['curves']}")


def planning_option(text: Optional[str], param: str):
    """--planning KEY=VALUE,... -> PlanningConfig (None when not given)."""
    if text is None:
        return None
    from agent_node.policy.planning import DEFAULT, PlanningError, parse_options

    try:
        return DEFAULT.with_options(parse_options(text))
    except PlanningError as e:
        raise bad(param, str(e)) from None


def warn_seed_range(seeds: list[int], allowed: range, purpose: str) -> None:
    """Seeds outside their DESIGN.md range are allowed but said out loud."""
    outside = [s for s in seeds if s not in allowed]
    if outside:
        typer.echo(f"warning: {len(outside)} seeds outside the {purpose} range "
                   f"{allowed.start}-{allowed.stop - 1} (e.g. {outside[0]})", err=True)
    if any(s >= 10000 for s in seeds):
        raise bad("--seeds", "seeds from 10000 up are reserved: never train or tune on them")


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
    scenario_overrides: dict = None,
):
    """One episode with every agent a separate process on the zenoh bus."""
    from launcher.run import parse_run_options, run_command

    cfg = parse_run_options(scenario_overrides, agents, planner, planner_for, seed, lockstep,
                            out, port, connect, team, timeout, spawn_agents, order,
                            order_deadline)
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
):
    """Swap one running agent's checkpoint; it validates it or refuses and keeps the old."""
    from intent_proto import keys
    from launcher.swap import request_swap

    try:
        keys.check_team(team)
    except ValueError as e:
        raise bad("--team", str(e)) from None
    try:
        reply = request_swap(connect, team, agent, str(checkpoint.resolve()), timeout)
    except Exception as e:  # zenoh cannot connect: say where
        raise bad("--connect", f"cannot reach {connect}: {e}") from None
    if reply is None:
        typer.echo(f"aid: error: agent {agent} of team {team!r} did not answer", err=True)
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
                                             help="draw a bench: Table 1 and trace curves"),
):
    """Draw an episode (the paper's Fig. 1) or a bench (Table 1 and trace curves)."""
    from launcher.plot import PlotError, plot_bench, plot_record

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
):
    """Watch the bus: per key the type, rate, bandwidth and latest message, and who is alive."""
    import json

    from rich.console import Console

    import intent_proto as ip
    from belief_service.bus import BusError
    from launcher import spy as spy_mod

    if team is not None:
        try:
            ip.keys.check_team(team)
        except ValueError as e:
            raise bad("--team", str(e)) from None
    if duration is not None and duration <= 0:
        raise bad("--duration", f"{duration} is not a positive number of seconds")
    if interval <= 0:
        raise bad("--interval", f"{interval} is not a positive number of seconds")
    if not connect.startswith(("tcp/", "udp/", "quic/", "tls/")):
        raise bad("--connect", f"{connect!r} is not an endpoint like tcp/HOST:PORT")
    try:
        if stats:
            rows = spy_mod.stats(connect, team or "aid")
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
        spy_mod.watch(connect, keyexpr, team, duration, echo, json_out, interval)
    except BusError as e:
        raise bad("--connect", str(e)) from None


# --- recordings: `aid record`, `aid replay`, `aid view` (launcher/recorder.py, replay.py) -------


def record_path(out: Path, param: str) -> Path:
    if out.suffix != ".mcap":
        raise bad(param, f"{out} does not end in .mcap")
    if out.is_dir():
        raise bad(param, f"{out} is a directory")
    return out


def foxglove_port(value: str, param: str) -> int:
    """A port for the Foxglove server on 127.0.0.1 that is free now (0: any)."""
    from belief_service.bus import port_busy

    if value.strip().lower() == "auto":
        return 0
    try:
        port = int(value)
    except ValueError:
        raise bad(param, f"{value!r} is not a port number or 'auto'") from None
    if not 0 <= port <= 65535:
        raise bad(param, f"{port} is not in 0-65535")
    if port and port_busy(port):
        raise bad(param, f"127.0.0.1:{port} is busy; choose another port, or 0")
    return port


def check_connect(connect: str) -> str:
    if not connect.startswith(("tcp/", "udp/", "quic/", "tls/")):
        raise bad("--connect", f"{connect!r} is not an endpoint like tcp/HOST:PORT")
    return connect


def check_team_option(team: str) -> str:
    import intent_proto as ip

    try:
        return ip.keys.check_team(team)
    except ValueError as e:
        raise bad("--team", str(e)) from None


def serve_recorder(connect, team, out, live_port, hz, duration, until_stop=False) -> dict:
    """`aid record` and `aid view`: the recorder in this process, until Ctrl-C."""
    import json as json_mod
    import threading

    from launcher.recorder import StartError, serve

    stop = threading.Event()
    if duration is not None and duration <= 0:
        raise bad("--duration", f"{duration} is not a positive number of seconds")
    if hz <= 0:
        raise bad("--hz", f"{hz} is not a positive rate")
    try:
        import signal

        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        done = serve(connect, team, out, live_port, hz, duration, until_stop, stop=stop,
                     on_ready=lambda info: typer.echo(json_mod.dumps({"event": "ready",
                                                                      **info})))
    except StartError as e:
        raise bad(e.param, str(e)) from None
    typer.echo(json_mod.dumps({"event": "done", **done}))
    return done


@app.command()
def record(
    out: Path = typer.Option(..., help="the MCAP file to write"),
    connect: str = typer.Option("tcp/127.0.0.1:7447", help="router endpoint"),
    team: str = typer.Option("aid", help="team name (records aid/<team>/**)"),
    duration: Optional[float] = typer.Option(None, help="stop after this many seconds "
                                             "[default: Ctrl-C]"),
    until_stop: bool = typer.Option(False, help="end after the team's stop message"),
    foxglove: Optional[str] = typer.Option(None, help="also serve the team live to Foxglove "
                                           "on ws://127.0.0.1:PORT"),
    hz: float = typer.Option(4.0, help="at most this many drawings of the derived channels "
                             "a second"),
):
    """Record a team from the router to MCAP: every bus message and the derived channels."""
    port = foxglove_port(foxglove, "--foxglove") if foxglove is not None else None
    serve_recorder(check_connect(connect), check_team_option(team), record_path(out, "--out"),
                   port, hz, duration, until_stop)


@app.command()
def view(
    connect: str = typer.Option("tcp/127.0.0.1:7447", help="router endpoint"),
    team: str = typer.Option("aid", help="team name"),
    port: str = typer.Option("8765", help="Foxglove WebSocket port on 127.0.0.1 (0: any)"),
    duration: Optional[float] = typer.Option(None, help="stop after this many seconds"),
    hz: float = typer.Option(4.0, help="at most this many drawings a second"),
):
    """Serve a team live to Foxglove (ws://127.0.0.1:PORT): scene, GP grids, score."""
    serve_recorder(check_connect(connect), check_team_option(team), None,
                   foxglove_port(port, "--port"), hz, duration)


@app.command()
def replay(
    file: Path = typer.Argument(..., help="an MCAP recording (aid record, aid run --record)"),
    connect: Optional[str] = typer.Option(None, help="publish through this router "
                                          "[default: tcp/127.0.0.1:7447]"),
    port: Optional[str] = typer.Option(None, help="start a router on 127.0.0.1:PORT "
                                       "instead (auto: a free one)"),
    rate: float = typer.Option(1.0, help="speed: 2 plays twice as fast"),
    loop: bool = typer.Option(False, help="start again at the end, until Ctrl-C"),
    keys: Optional[str] = typer.Option(None, help="only the keys matching this key "
                                       "expression, e.g. 'aid/*/agent/**'"),
    delay: float = typer.Option(0.0, min=0.0, help="seconds to wait before the first message "
                                "(time for subscribers to join a --port router)"),
):
    """Publish a recording's bus messages again, on their keys, with their timing."""
    import signal
    import threading

    from belief_service import bus
    from launcher.mcap_io import RecordingError
    from launcher.replay import load
    from launcher.replay import replay as do_replay

    if not rate > 0:
        raise bad("--rate", f"{rate} is not a positive speed")
    if connect is not None and port is not None:
        raise bad("--port", "give --connect or --port, not both")
    if keys is not None:
        from launcher.spy import check_keyexpr

        try:
            check_keyexpr(keys)
        except ValueError as e:
            raise bad("--keys", str(e)) from None
    try:
        messages = load(file, keys)  # a bad file is refused before anything goes out
    except RecordingError as e:
        typer.echo(f"aid: error: {e}", err=True)
        sys.exit(2)
    try:
        if port is not None:
            n = int(port) if port.strip().lower() != "auto" else 0
            n = n or bus.free_port()
            session = bus.open_router(n)
            typer.echo(f"router listening on {bus.endpoint(n)}")
        else:
            session = bus.open_client(check_connect(connect or "tcp/127.0.0.1:7447"))
    except ValueError:
        raise bad("--port", f"{port!r} is not a port number or 'auto'") from None
    except bus.BusError as e:
        raise bad("--port" if port is not None else "--connect", str(e)) from None
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        sent = 0 if stop.wait(delay) else do_replay(messages, session, rate, loop, stop)
    finally:
        session.close()
    typer.echo(f"replayed {sent} messages from {file}")


def main() -> None:
    """Entry point: usage errors become one line naming the argument, exit code 2."""
    if sys.argv[1:2] != ["train"]:  # one BLAS thread: measured faster here, and fair
        from launcher.bench import single_thread_env

        single_thread_env()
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
