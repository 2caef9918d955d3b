"""Process supervision, one way for every command that runs other processes (`aid run`,
`aid train`, the benches): one BLAS/OpenMP/torch thread per process, freed memory kept for
reuse (keep_freed_memory), children spawned in
their own process group, stopped politely then by signal, and the bus opened as a router
or a client. Zenoh is imported only when the bus is opened.

Children are spawned, or forked from a fork server that has opened no zenoh session (a
forked child's session is broken, a forked import is not): `aid run` forks its agents from
one process that imported and warmed up their planners once (serve_forks, ForkServer).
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


# --- Agents forked from one warmed-up process -------------------------------------------
# An agent process spends most of its memory and start-up on imports and its planner's
# warm-up (torch, a checkpoint, traced networks: 350 MB and seconds of CPU each, the same
# in every agent). A fork server does that once; each agent is forked from it before any
# zenoh session exists (a forked session is broken, a forked import is not), so they share
# those pages until one writes them. The protocol is one JSON line each way on the
# server's stdin and stdout.


def serve_forks(main, title: str) -> int:
    """The server's loop: for each request line on stdin ({"args": [...], "log": PATH,
    "mode": "w"|"a"}) fork a child that runs main(args) in its own session with its
    output to PATH, titled `title args...` (what ps and /proc/PID/cmdline show), and
    answer {"pid": P}; when a child ends, {"exit": P, "rc": R}.
    Ends when stdin closes (the launcher is done, or gone): a child still running then
    sees its parent change and stops (bus.stop_event)."""
    import gc
    import json
    import select

    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)  # SIGCHLD wakes the select below
    signal.signal(signal.SIGCHLD, lambda *_: None)
    gc.freeze()  # what was built so far stays shared: the collector would touch it

    def say(reply: dict) -> None:
        os.write(1, (json.dumps(reply) + "\n").encode())

    buf, live = b"", set()
    while True:
        ready, _, _ = select.select([0, wake_r], [], [])
        if wake_r in ready:
            os.read(wake_r, 4096)
        while live:
            pid, status = os.waitpid(-1, os.WNOHANG)
            if pid == 0:
                break
            live.discard(pid)
            say({"exit": pid, "rc": os.waitstatus_to_exitcode(status)})
        if 0 in ready:
            chunk = os.read(0, 65536)
            if not chunk:
                return 0
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for line in lines:
                try:
                    req = json.loads(line)
                    args, log, mode = list(map(str, req["args"])), str(req["log"]), \
                        req.get("mode", "w")
                except (ValueError, KeyError, TypeError) as e:
                    say({"error": f"bad request: {e}"})
                    continue
                pid = os.fork()
                if pid == 0:
                    os._exit(_forked_child(main, [title, *args], log, mode,
                                           (0, 1, wake_r, wake_w)))
                live.add(pid)
                say({"pid": pid})


def _forked_child(main, argv: list[str], log: str, mode: str, server_fds) -> int:
    """In the child: its own session and title (argv), the server's signals and pipes
    undone, output to `log`; main(argv[1:])'s exit status."""
    import setproctitle

    rc = 1
    try:
        os.setsid()
        setproctitle.setproctitle(" ".join(argv))
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        out = os.open(log, os.O_WRONLY | os.O_CREAT | (os.O_APPEND if mode == "a"
                                                       else os.O_TRUNC), 0o644)
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.dup2(out, 1)
        os.dup2(out, 2)
        for fd in (out, devnull, *server_fds[2:]):
            os.close(fd)
        logging.root.handlers.clear()  # the server's: main sets up its own
        rc = main(argv[1:])
    except SystemExit as e:  # argparse's errors, and main's own exits
        rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        import traceback

        traceback.print_exc()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:
                pass
    return rc if isinstance(rc, int) else 1


class ForkedProcess:
    """A child of the fork server, with the part of subprocess.Popen that supervision
    uses: pid, poll(), wait(timeout), returncode."""

    def __init__(self, pid: int):
        self.pid, self.returncode = pid, None
        self._ended = threading.Event()

    def _exited(self, rc: int) -> None:
        self.returncode = rc
        self._ended.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._ended.wait(timeout):
            raise subprocess.TimeoutExpired(f"forked pid {self.pid}", timeout)
        return self.returncode


class ForkServerError(RuntimeError):
    pass


class ForkServer:
    """The launcher's side: `python -m module args...` as the server (its log: `log`),
    then spawn(args, log) forks one child of it. A child whose server ended before it
    did gets returncode FORK_SERVER_GONE once it is gone too."""

    FORK_SERVER_GONE = 255
    REPLY_S = 300.0  # the first answer waits for the server's imports and warm-up

    def __init__(self, module: str, args: list[str], log: Path):
        with open(log, "w") as f:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", module, *args], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, stderr=f, env=child_env(), start_new_session=True)
        self.children: dict[int, ForkedProcess] = {}
        self._early: dict[int, int] = {}  # exits heard before spawn() took the pid
        self._replies: list[dict] = []
        self._cv = threading.Condition()
        self._closed = False
        threading.Thread(target=self._read, daemon=True, name="fork-server").start()

    def _read(self) -> None:
        import json

        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            with self._cv:
                if "exit" in msg:
                    child = self.children.get(msg["exit"])
                    if child is None:
                        self._early[msg["exit"]] = int(msg["rc"])
                    else:
                        child._exited(int(msg["rc"]))
                else:
                    self._replies.append(msg)
                    self._cv.notify_all()
        with self._cv:  # the server is gone: its children can no longer be reaped by us
            self._closed = True
            self._cv.notify_all()
        threading.Thread(target=self._orphans, daemon=True, name="fork-orphans").start()

    def _orphans(self) -> None:
        """After the server: a child is over once its pid is gone (init reaps it)."""
        while True:
            live = [c for c in self.children.values() if c.returncode is None]
            if not live:
                return
            for c in live:
                try:
                    os.kill(c.pid, 0)
                except ProcessLookupError:
                    c._exited(self.FORK_SERVER_GONE)
                except PermissionError:
                    pass
            time.sleep(0.1)

    def spawn(self, args: list[str], log: Path, mode: str = "w") -> ForkedProcess:
        import json

        with self._cv:
            if self._closed or self.proc.poll() is not None:
                raise ForkServerError(f"the fork server exited with {self.proc.poll()}")
            self.proc.stdin.write((json.dumps({"args": args, "log": str(log),
                                               "mode": mode}) + "\n").encode())
            self.proc.stdin.flush()
            deadline = time.monotonic() + self.REPLY_S
            while not self._replies:  # (a wait past the deadline returns False at once)
                if self._closed or not self._cv.wait(deadline - time.monotonic()):
                    raise ForkServerError("the fork server did not answer (exit "
                                          f"{self.proc.poll()})")
            reply = self._replies.pop(0)
            if "pid" not in reply:
                raise ForkServerError(reply.get("error", f"unexpected reply {reply}"))
            child = ForkedProcess(int(reply["pid"]))
            self.children[child.pid] = child
            if child.pid in self._early:
                child._exited(self._early.pop(child.pid))
            return child

    def close(self, timeout: float = KILL_WAIT_S) -> None:
        """Close its stdin (it then exits); killed if it has not within `timeout`."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        wait(self.proc, timeout)
        if self.proc.poll() is None:
            killpg(self.proc, signal.SIGKILL)
            wait(self.proc, timeout)
