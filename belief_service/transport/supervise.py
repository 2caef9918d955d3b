"""Process supervision, one way for every command that runs other processes (`aid run`,
`aid train`, the benches): one BLAS/OpenMP/torch thread per process, freed memory kept for
reuse (keep_freed_memory), children spawned in
their own process group, stopped politely then by signal, and the bus opened as a router
or a client. Zenoh is imported only when the bus is opened.

Children are spawned, never forked: a forked child's zenoh session is broken.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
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
# glibc hands freed blocks above these sizes back to the kernel. A decision allocates and
# frees arrays of a few MB (the scoring's 256 x 900 kernels, the U-Net's activations), and
# on a VM that faults fresh pages in slowly, getting them back costs more than the
# arithmetic: np.exp of a new 256 x 900 temporary took 7-9 ms against 1 ms with these
# (measured on a 2-core Firecracker VM). Kept memory is reused, never lost:
# a process stays at its peak, as it would without page reporting.
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": 32 << 20,  # glibc's maximum on 64-bit
              "MALLOC_TRIM_THRESHOLD_": 256 << 20, "MALLOC_TOP_PAD_": 16 << 20}
_MALLOPT = {"MALLOC_TRIM_THRESHOLD_": -1, "MALLOC_TOP_PAD_": -2, "MALLOC_MMAP_THRESHOLD_": -3}


def keep_freed_memory() -> bool:
    """Keep freed memory for reuse (MALLOC_ENV) in this process, and, through the
    environment, in the children it starts. A value already in the environment wins. Returns
    False where the C library has no mallopt (not glibc): nothing to tune there."""
    for name, value in MALLOC_ENV.items():
        os.environ.setdefault(name, str(value))
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    ok = True
    for name, option in _MALLOPT.items():
        try:
            ok &= mallopt(option, int(os.environ[name])) == 1
        except ValueError:  # a user's value glibc would not read either: leave it to glibc
            ok = False
    return ok


def pin_env() -> None:
    """Pin BLAS/OpenMP to one thread in this process's environment (inherited by its
    children); it must run before numpy is first imported to hold here too. Freed memory
    is kept for reuse as well (keep_freed_memory)."""
    for v in THREAD_VARS:
        os.environ[v] = "1"
    keep_freed_memory()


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


def die_with_parent() -> None:
    """Linux: this process gets SIGTERM when its parent dies. A pool worker otherwise
    outlives a killed `aid bench` and keeps computing (one ran an hour, unseen)."""
    if sys.platform.startswith("linux"):
        PR_SET_PDEATHSIG = 1
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        import multiprocessing

        parent = multiprocessing.parent_process()
        if parent is not None and os.getppid() != parent.pid:  # it died before the call
            os._exit(1)


def init_worker() -> None:
    """The initializer of the bench and data-collection pool workers."""
    die_with_parent()
    pin_threads()


def child_env() -> dict[str, str]:
    """A child's environment: ours, one thread, unbuffered output (its log is live)."""
    return {**{k: str(v) for k, v in MALLOC_ENV.items()}, **os.environ,
            "PYTHONUNBUFFERED": "1", **{v: "1" for v in THREAD_VARS}}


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
    `security` (belief_service.transport.auth; None: an open bus); returns the session and the
    endpoint children connect to. BusError if the port is busy or no router answers."""
    from belief_service.transport import bus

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
    from belief_service.transport import bus

    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {label} %(message)s")
    stop = bus.stop_event(args.parent)
    try:
        return stop, bus.open_client(args.connect, args.credentials)
    except bus.BusError as e:
        log.error("%s", e)
        return stop, None
