"""Shared zenoh helpers for the bus processes (world, monitor, agent node, launcher).

Only the bus processes import this module; the science core never imports zenoh.

What we measured with eclipse-zenoh 1.10 and therefore always do here:
- multicast scouting off and explicit tcp/127.0.0.1 endpoints (peer mode would otherwise
  listen on every interface and find strangers on the LAN);
- agents are *clients* of the launcher's router (a router does not relay between peers);
- liveliness lease 2 s instead of 10 s, so a dead process is noticed quickly;
- BLOCK congestion control for measurements, intents and control (DROP lost 14-38% of
  1 KB messages under load on loopback), DROP for odometry and score (a newer one follows);
- sessions are closed explicitly (a declared callback subscriber keeps a process alive).
"""

from __future__ import annotations

import json
import socket
import threading
import time

import zenoh

from belief_service.stream import HANG_S  # noqa: F401  (one value for every process)
from intent_proto import keys

DEFAULT_PORT = 7447
LEASE_MS = 2000
# Odometry heartbeat period (4 Hz): every agent and the monitor decode every peer's, so the
# load grows with the square of the team (10 Hz starved a 20-agent team on 2 cores).
HEARTBEAT_S = 0.25

# Congestion control per key kind (docs/DESIGN.md "Bus").
BLOCK = zenoh.CongestionControl.BLOCK
DROP = zenoh.CongestionControl.DROP
CONGESTION = {"measurements": BLOCK, "intent": BLOCK, "control": BLOCK,
              "odom": DROP, "score": DROP}


class BusError(RuntimeError):
    """A session could not be opened (busy port, no router there, ...)."""


def endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{port}"


def config(mode: str, listen: list[str] | None = None,
           connect: list[str] | None = None) -> zenoh.Config:
    """A zenoh config with scouting off, explicit endpoints and a 2 s lease."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(listen or []))
    c.insert_json5("connect/endpoints", json.dumps(connect or []))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    return c


def open_client(connect: str) -> zenoh.Session:
    """A client session of the router at `connect` (e.g. tcp/127.0.0.1:7447)."""
    try:
        return zenoh.open(config("client", connect=[connect]))
    except zenoh.ZError as e:
        raise BusError(f"cannot connect to a zenoh router at {connect}: {first_line(e)}") from None


def open_router(port: int, host: str = "127.0.0.1") -> zenoh.Session:
    """A router session listening on tcp/host:port; BusError if the port is busy."""
    try:
        return zenoh.open(config("router", listen=[endpoint(port, host)]))
    except zenoh.ZError as e:
        raise BusError(first_line(e)) from None


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def port_busy(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def first_line(error: Exception) -> str:
    return str(error).strip().splitlines()[0][:300] if str(error).strip() else repr(error)


def publisher(session: zenoh.Session, key: str, kind: str) -> zenoh.Publisher:
    """A publisher with the congestion control of its key kind."""
    return session.declare_publisher(key, congestion_control=CONGESTION[kind])


def payload_bytes(sample) -> bytes:
    """The raw payload of a Sample or Query (b'' if a query carries none)."""
    p = sample.payload
    return p.to_bytes() if p is not None else b""


class Liveliness:
    """Tracks the team's liveliness tokens (`aid/<team>/alive/<role>/<id>`).

    `alive` holds (role, id) of the tokens present now; `gone` those that were present and
    disappeared (a dead process, or one whose lease ran out).
    """

    def __init__(self, session: zenoh.Session, team: str, on_change=None):
        self.alive: set[tuple[str, int]] = set()
        self.gone: set[tuple[str, int]] = set()
        self._lock = threading.Lock()
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_wildcard(team), self._event, history=True)

    def _event(self, sample: zenoh.Sample) -> None:
        try:
            _, role, node = keys.parse_alive_key(str(sample.key_expr))
        except ValueError:
            return  # not one of ours: nothing to track
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add((role, node))
                self.gone.discard((role, node))
            else:
                self.alive.discard((role, node))
                self.gone.add((role, node))
        if self._on_change is not None:
            self._on_change()

    def is_alive(self, role: str, node: int) -> bool:
        with self._lock:
            return (role, node) in self.alive

    def died(self, role: str, node: int) -> bool:
        with self._lock:
            return (role, node) in self.gone

    def wait_for(self, expected: set[tuple[str, int]], timeout: float,
                 check=None) -> set[tuple[str, int]]:
        """Wait until every expected token is present; returns the missing ones (empty on
        success). `check()` is called while waiting and may raise to give up early."""
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                missing = expected - self.alive
            if not missing or time.monotonic() > deadline:
                return missing
            if check is not None:
                check()
            time.sleep(0.02)

    def undeclare(self) -> None:
        self._sub.undeclare()


def stop_event(parent: int | None = None) -> threading.Event:
    """An Event set by SIGTERM/SIGINT, or when the parent process `parent` goes away
    (so a child of a launcher that was SIGKILLed does not linger)."""
    import os
    import signal

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if parent:
        def watch():
            while not stop.wait(0.5):
                if os.getppid() != parent:
                    stop.set()
        threading.Thread(target=watch, daemon=True, name="parent-watch").start()
    return stop


def common_args(parser) -> None:
    """The arguments every bus process takes."""
    parser.add_argument("--team", default="aid", help="team name (key prefix aid/<team>/)")
    parser.add_argument("--connect", default=endpoint(DEFAULT_PORT),
                        help="router endpoint, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--parent", type=int, default=None,
                        help="exit when this process (the launcher) is gone")
    parser.add_argument("--episode", default=None,
                        help="the only episode id to accept control for (the launcher "
                             "passes it; by hand: the first start)")


def main(argv=None) -> int:
    """A standalone router, one per machine for multi-machine runs:

        python -m belief_service.bus --listen tcp/0.0.0.0:7447 --connect tcp/OTHER:7447
    """
    import argparse

    parser = argparse.ArgumentParser(prog="python -m belief_service.bus",
                                     description="A zenoh router for the AID bus.")
    parser.add_argument("--listen", action="append", default=None,
                        help=f"endpoint to listen on (repeatable) [default: "
                             f"{endpoint(DEFAULT_PORT)}]")
    parser.add_argument("--connect", action="append", default=[],
                        help="another machine's router to connect to (repeatable)")
    args = parser.parse_args(argv)
    stop = stop_event()
    try:
        session = zenoh.open(config("router", listen=args.listen or [endpoint(DEFAULT_PORT)],
                                    connect=args.connect))
    except zenoh.ZError as e:
        print(f"router: {first_line(e)}")
        return 2
    print(f"router listening on {', '.join(args.listen or [endpoint(DEFAULT_PORT)])}", flush=True)
    while not stop.wait(0.5):
        pass
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
