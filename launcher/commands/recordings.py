"""`aid record`, `aid view` and `aid replay` (launcher/recording/recorder.py,
launcher/recording/replay.py), and the option checks they share with `aid run`."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from launcher.commands.options import bad, check_connect, check_team_option, port_option


def record_path(out: Path, param: str) -> Path:
    if out.suffix != ".mcap":
        raise bad(param, f"{out} does not end in .mcap")
    if out.is_dir():
        raise bad(param, f"{out} is a directory")
    return out


def foxglove_port(value: str, param: str) -> int:
    """A port for the Foxglove server on 127.0.0.1 that is free now (0: any)."""
    from belief_service.transport.bus import port_busy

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


def serve_recorder(connect, team, out, live_port, hz, duration, until_stop=False,
                   credentials=None) -> dict:
    """`aid record` and `aid view`: the recorder in this process, until Ctrl-C."""
    import json as json_mod
    import threading

    from launcher.latest_run import credential
    from launcher.recording.recorder import StartError, serve

    credentials = credential(connect, team, "spy", credentials)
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
                                                                      **info})),
                     credentials=credentials)
    except StartError as e:
        raise bad(e.param, str(e)) from None
    typer.echo(json_mod.dumps({"event": "done", **done}))
    return done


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
    credentials: Optional[Path] = typer.Option(None, help="a credential file (the run's "
                                               "read-only RUN_DIR/security/spy.json)"),
):
    """Record a team from the router to MCAP: every bus message and the derived channels."""
    port = foxglove_port(foxglove, "--foxglove") if foxglove is not None else None
    serve_recorder(check_connect(connect), check_team_option(team), record_path(out, "--out"),
                   port, hz, duration, until_stop, credentials)


def view(
    connect: str = typer.Option("tcp/127.0.0.1:7447", help="router endpoint"),
    team: str = typer.Option("aid", help="team name"),
    port: str = typer.Option("8765", help="Foxglove WebSocket port on 127.0.0.1 (0: any)"),
    duration: Optional[float] = typer.Option(None, help="stop after this many seconds"),
    hz: float = typer.Option(4.0, help="at most this many drawings a second"),
    credentials: Optional[Path] = typer.Option(None, help="a credential file (the run's "
                                               "read-only RUN_DIR/security/spy.json)"),
):
    """Serve a team live to Foxglove (ws://127.0.0.1:PORT): scene, GP grids, score."""
    serve_recorder(check_connect(connect), check_team_option(team), None,
                   foxglove_port(port, "--port"), hz, duration, credentials=credentials)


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
    team: Optional[str] = typer.Option(None, help="publish on aid/TEAM/ [default: the "
                                       "recorded team's name plus '-replay'; with "
                                       "--credentials, the credential's team plus '-replay']"),
    max_gap: float = typer.Option(5.0, help="the longest wait between two messages, in "
                                  "seconds after --rate (longer recorded gaps are cut)"),
    credentials: Optional[Path] = typer.Option(None, help="a credential file (a secured "
                                               "run's RUN_DIR/security/replay.json)"),
):
    """Publish a recording's bus messages again, on their keys, with their timing."""
    from belief_service.transport import auth, bus, supervise
    from launcher.recording.mcap_io import RecordingError
    from launcher.recording.replay import load, replay_until_stopped

    if not rate > 0:
        raise bad("--rate", f"{rate} is not a positive speed")
    if not max_gap >= 0:
        raise bad("--max-gap", f"{max_gap} is not a number of seconds >= 0")
    if connect is not None and port is not None:
        raise bad("--port", "give --connect or --port, not both")
    if credentials is not None and port is not None:
        raise bad("--credentials", "a router of its own (--port) is an open bus: drop one")
    if keys is not None:
        from launcher.recording.spy import check_keyexpr

        try:
            check_keyexpr(keys)
        except ValueError as e:
            raise bad("--keys", str(e)) from None
    if team is not None:
        check_team_option(team)
    elif credentials is not None:
        try:
            team = auth.replay_team(auth.credential_team(credentials))
        except auth.AuthError as e:
            raise bad("--credentials", str(e)) from None
    try:  # a bad file is refused whole, before the bus opens
        plan = load(file, keys, team, rate, max_gap)
    except RecordingError as e:
        typer.echo(f"aid: error: {e}", err=True)
        sys.exit(2)
    n = None if port is None else port_option(port)
    try:
        session, endpoint = supervise.open_bus(
            None if n is not None else check_connect(connect or "tcp/127.0.0.1:7447"), n or 0,
            credentials=credentials)
    except bus.BusError as e:
        raise bad("--port" if port is not None else "--connect", str(e)) from None
    if n is not None:
        typer.echo(f"router listening on {endpoint}")
    typer.echo(plan.describe(max_gap))
    sent = replay_until_stopped(plan, session, loop, delay)
    typer.echo(f"replayed {sent} messages from {file}")
