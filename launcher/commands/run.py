"""The `aid run` command: its flags checked into a RunConfig (a bad one names itself), and
the exit code of the run (launcher/run.py)."""

from __future__ import annotations

from pathlib import Path

from belief_service.transport import auth, bus
from launcher.run import ORDERS, RunConfig, RunError, TeamBusy, run


def parse_run_options(overrides: dict, agents: int, planner: str, planner_for, seed: int,
                      lockstep: bool, out, port: str, connect, team: str, timeout: float,
                      spawn_agents: str | None = None, order: str = "sequential",
                      order_deadline: float = 2.0, insecure: bool = False,
                      security: Path | None = None, listen=None) -> RunConfig:
    """CLI values -> RunConfig; a bad value is a BadParameter naming its flag."""
    from launcher.commands.options import (
        bad,
        check_connect,
        check_team_option,
        make_scenario,
        planner_list,
        port_option,
    )

    scenario = make_scenario(overrides, agents)
    default = planner_list(planner, "--planner")
    if len(default) != 1:
        raise bad("--planner", "give one planner spec (use --planner-for for others)")
    planners = {i: default[0] for i in range(agents)}
    for item in planner_for or []:
        ident, sep, spec = item.partition("=")
        try:
            i = int(ident)
        except ValueError:
            i = -1
        if not sep or not 0 <= i < agents:
            raise bad("--planner-for", f"{item!r} is not ID=SPEC with 0 <= ID < {agents}")
        planners[i] = planner_list(spec, "--planner-for")[0]
    port_n = port_option(port)
    if connect is not None:
        check_connect(connect)
    check_team_option(team)
    spawn = None
    if spawn_agents is not None:
        from belief_service.core.scenario import parse_seeds

        try:  # the seed grammar, for agent ids: 0-3,7
            spawn = parse_seeds(spawn_agents) if spawn_agents.strip() != "none" else []
        except ValueError as e:
            raise bad("--spawn-agents", str(e)) from None
        if any(i >= agents for i in spawn):
            raise bad("--spawn-agents", f"ids must be below --agents {agents}")
    if order not in ORDERS:
        raise bad("--order", f"{order!r} is not one of {', '.join(ORDERS)}")
    if not 0.0 < order_deadline <= 600.0:
        raise bad("--order-deadline", f"{order_deadline} is not in (0, 600] seconds")
    if insecure and security is not None:
        raise bad("--insecure", "an open bus has no security directory: drop --security")
    if security is not None and not (Path(security) / auth.META).exists():
        raise bad("--security", f"{security} is not a security directory (make one with "
                  "python -m belief_service.transport.auth)")
    for e in listen or []:
        if not e.startswith(("tcp/", "tls/")):
            raise bad("--listen", f"{e!r} is not an endpoint like tls/HOST:PORT")
    if any(e.startswith(("tls/0.0.0.0:", "tls/[::]:")) for e in listen or []):
        raise bad("--listen", "a tls/ endpoint needs this machine's address, not a wildcard "
                  "(the other routers check it against the certificate)")
    if insecure and any(e.startswith("tls/") for e in listen or []):
        raise bad("--listen", "a tls/ endpoint needs the run's certificates: drop --insecure "
                  "(or listen on tcp/)")
    if connect is not None and listen:
        raise bad("--listen", "only the launcher's own router listens: drop --connect")
    check_capacity([planners[i] for i in (range(agents) if spawn is None else spawn)])
    return RunConfig(scenario=scenario, planners=planners, seed=seed, lockstep=lockstep,
                     order=order, order_deadline=order_deadline, out=out, port=port_n,
                     connect=connect, team=team, timeout=timeout,
                     spawn=spawn, insecure=insecure, security=security,
                     listen=list(listen or []))


def check_capacity(specs: list[str]) -> None:
    """A team this machine cannot start is refused, naming why (--agents); one past the
    size measured here is warned about (launcher/capacity.py)."""
    import typer

    from launcher import capacity
    from launcher.commands.options import bad

    try:
        warnings = capacity.check(specs)
    except capacity.TeamTooLarge as e:
        raise bad("--agents", str(e)) from None
    for w in warnings:
        typer.echo(f"aid: warning: {w}", err=True)


def run_command(cfg: RunConfig) -> int:
    """`aid run`: 0 when the episode completed (every agent spent its budget, none dead or
    hung), 1 when it did not; a busy port, an unreachable router or a team name already
    live there is a usage error naming the flag (exit 2)."""
    import typer

    from launcher.commands.options import bad

    try:
        summary = run(cfg)
    except TeamBusy as e:
        raise bad("--team", str(e)) from None
    except auth.AuthError as e:
        raise bad("--security", str(e)) from None
    except bus.BusError as e:
        if cfg.connect:
            raise bad("--connect", str(e)) from None
        raise bad("--port", f"cannot listen on {bus.endpoint(cfg.port)} ({e}); the port is "
                  "busy? choose another with --port, or --port auto") from None
    except RunError as e:
        typer.echo(f"aid: run failed: {e}", err=True)
        return 1
    except KeyboardInterrupt:
        typer.echo("aid: interrupted; every process was stopped", err=True)
        return 130
    return 0 if summary["complete"] else 1
