"""Process supervision, one way for every command that runs other processes (`aid run`,
`aid train`, the benches): one BLAS/OpenMP/torch thread per process, children spawned in
their own process group, stopped politely then by signal, and the bus opened as a router
or a client. Zenoh is imported only when the bus is opened.

Children are spawned, never forked: a forked child's zenoh session is broken.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
               "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")
KILL_WAIT_S = 2.0  # after each signal, how long the children get to exit


def pin_env() -> None:
    """Pin BLAS/OpenMP to one thread in this process's environment (inherited by its
    children); it must run before numpy is first imported to hold here too."""
    for v in THREAD_VARS:
        os.environ[v] = "1"


def pin_threads() -> None:
    """pin_env, and torch's pools too when torch is installed: the initializer of the
    bench and data-collection workers."""
    pin_env()
    try:
        import torch

        torch.set_num_threads(1)
        torch.set_num_interop_threads(1)
    except Exception:  # torch absent or interop threads already fixed: nothing to pin
        pass


def child_env() -> dict[str, str]:
    """A child's environment: ours, one thread, unbuffered output (its log is live)."""
    return {**os.environ, "PYTHONUNBUFFERED": "1", **{v: "1" for v in THREAD_VARS}}


def spawn_module(module: str, args: list[str], log: Path, mode: str = "w") -> subprocess.Popen:
    """`python -m module args...`, output to `log`, in a new session: its own process
    group, killed as one; Ctrl-C on the terminal reaches only the parent, which stops its
    children in order."""
    with open(log, mode) as f:
        return subprocess.Popen([sys.executable, "-m", module, *args], stdout=f,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=child_env(), start_new_session=True)


def wait(proc: subprocess.Popen, timeout: float) -> None:
    """Wait up to `timeout` seconds for proc to exit (at least a moment)."""
    try:
        proc.wait(timeout=max(timeout, 0.01))
    except subprocess.TimeoutExpired:
        pass


def killpg(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def stop_all(procs: Iterable[subprocess.Popen], grace: float) -> None:
    """Give the children `grace` seconds to exit on their own (they were told to stop),
    then SIGTERM, then SIGKILL their groups; none is left behind."""
    procs = list(procs)
    deadline = time.monotonic() + grace
    for p in procs:
        wait(p, deadline - time.monotonic())
    for sig in (signal.SIGTERM, signal.SIGKILL):
        left = [p for p in procs if p.poll() is None]
        for p in left:
            killpg(p, signal.SIGCONT)  # a stopped process cannot handle SIGTERM
            killpg(p, sig)
        deadline = time.monotonic() + KILL_WAIT_S
        for p in left:
            wait(p, deadline - time.monotonic())
    for p in procs:  # the groups too, in case a child left grandchildren behind
        killpg(p, signal.SIGKILL)


def open_bus(connect: str | None, port: int, credentials: Path | None = None,
             security: Path | None = None, listen: Iterable[str] = (),
             max_message: int | None = None) -> tuple[zenoh.Session, str]:
    """Join the router at `connect` (as the user of `credentials`), or become one on
    tcp/127.0.0.1:port (0: a free port) and `listen`, enforcing the security directory
    `security` (belief_service.auth; None: an open bus); returns the session and the
    endpoint children connect to. BusError if the port is busy or no router answers."""
    from belief_service import bus

    cap = {} if max_message is None else {"max_message": max_message}
    if connect:
        return bus.open_client(connect, credentials, **cap), connect
    port = port or bus.free_port()
    return (bus.open_router(port, security=security, listen=list(listen), **cap),
            bus.endpoint(port))


def start_bus_process(args: argparse.Namespace, label: str, log: logging.Logger
                      ) -> tuple[threading.Event, zenoh.Session | None]:
    """The child's side, the start of every bus process's main() (bus.common_args): log
    lines that name the process, the stop event (SIGTERM, SIGINT, or the launcher gone:
    --parent) and the client session of --connect; the session is None, the reason
    logged, when no router answers there."""
    from belief_service import bus

    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {label} %(message)s")
    stop = bus.stop_event(args.parent)
    try:
        return stop, bus.open_client(args.connect, args.credentials)
    except bus.BusError as e:
        log.error("%s", e)
        return stop, None
