"""Finding a launcher's child processes through /proc, and killing a trainer mid-iteration,
for the process tests."""

import os
import signal
import time
from pathlib import Path


def children_of(pid: int) -> dict[int, str]:
    """Processes started with `--parent <pid>` (every child of that launcher)."""
    found = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            # split on spaces too: a forked agent's title is one string (setproctitle)
            argv = (d / "cmdline").read_bytes().replace(b"\0", b" ").split()
            state = (d / "stat").read_text().split(") ")[-1].split()[0]
        except OSError:
            continue
        if b"--parent" in argv and argv[argv.index(b"--parent") + 1:][:1] == [str(pid).encode()]:
            if state != "Z":  # a zombie is already dead, its parent just has not reaped it
                found[int(d.name)] = b" ".join(argv).decode()
    return found


def kill_mid_iteration(proc, iteration_dir: Path, rollouts: int = 2,
                       timeout: float = 120.0) -> set[str]:
    """SIGKILL a training process once `rollouts` rollouts of its iteration are on disk and
    make sure none of its workers outlives it; returns the rollout files kept."""
    deadline = time.monotonic() + timeout
    try:
        while not (iteration_dir.exists() and len(list(iteration_dir.glob("*.msg"))) >= rollouts):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    kept = {f.name for f in iteration_dir.glob("*.msg")}
    for _ in range(100):  # the orphaned workers notice their parent is gone
        if not children_of(proc.pid):
            break
        time.sleep(0.1)
    orphans = list(children_of(proc.pid))
    for pid in orphans:
        os.kill(pid, signal.SIGKILL)
    assert not orphans, f"workers {orphans} outlived their trainer"
    return kept


def acknowledged_ids(kept: set[str]) -> set[str]:
    """Rollout ids (`slot:seq`) of the rollout files a killed trainer had written."""
    return {"-".join(n[:-4].split("-")[1:-1]) + ":" + n[:-4].split("-")[-1] for n in kept}
