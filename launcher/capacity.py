"""How large a team `aid run` takes on this machine: refused where it cannot start (file
handles, memory), warned about past the size it was measured at (docs/SCALE.md), with the
reason, before anything is spawned, so that a team too large fails at once instead of
hanging while its processes fight for the machine.
"""

from __future__ import annotations

import os
import resource
from pathlib import Path

# The largest team run on this project's 2-core machine class, exact against the engine
# (docs/SCALE.md); more agents a core than that is warned about.
SUPPORTED_AGENTS = 50
SUPPORTED_CORES = 2
# The launcher holds about this many file handles an agent (its router's link, the child's
# log and pipes, zenoh's own), measured at 50 agents with margin; plus its own.
FDS_PER_AGENT = 8
FDS_BASE = 256
# Memory an agent adds to the team (its PSS: the pages it shares with the fork server it
# was forked from counted once; docs/SCALE.md "Memory"), with margin: a built-in planner's
# (46 MB measured at 50 agents), a learned one's (its belief and the network's buffers;
# torch, the checkpoint and the traces are the fork server's: 64 MB measured at 20
# agents, and its belief grows with the team as a built-in's does).
MB_PER_AGENT = {"builtin": 100, "learned": 150}
# The fork server, once: the agents' imports (77 MB peak), and torch, a checkpoint and the
# traces when a planner is learned (349 MB peak).
MB_FORK_SERVER = {"builtin": 100, "learned": 400}
MB_OTHERS = 400  # the launcher, the world and the monitor


class TeamTooLarge(ValueError):
    """The team cannot run here; the message says why."""


def is_learned(spec: str) -> bool:
    from agent_node.planners import LEARNED, parse_spec

    if spec.startswith("py:"):
        return True  # a planner of the user's own: assume the worst
    name, checkpoint = parse_spec(spec)
    return checkpoint is not None or name in LEARNED


def available_mb() -> float | None:
    """MemAvailable from /proc/meminfo, in MiB (None where there is none)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


def check(specs: list[str], cores: int | None = None, free_mb: float | None = None,
          fd_limit: int | None = None) -> list[str]:
    """Warnings for a team of these spawned planners (one spec an agent); TeamTooLarge
    where it cannot run. The defaults read the machine (cores, MemAvailable, the soft
    RLIMIT_NOFILE)."""
    n = len(specs)
    cores = cores or os.cpu_count() or 1
    free_mb = available_mb() if free_mb is None else free_mb
    fd_limit = resource.getrlimit(resource.RLIMIT_NOFILE)[0] if fd_limit is None else fd_limit
    need_fds = FDS_BASE + FDS_PER_AGENT * n
    if fd_limit != resource.RLIM_INFINITY and need_fds > fd_limit:
        raise TeamTooLarge(
            f"{n} agents need about {need_fds} open files in the launcher, over this "
            f"shell's limit of {fd_limit} (raise it with `ulimit -n {need_fds}`)")
    learned = sum(is_learned(s) for s in specs)
    need_mb = MB_OTHERS + MB_FORK_SERVER["learned" if learned else "builtin"] + \
        learned * MB_PER_AGENT["learned"] + (n - learned) * MB_PER_AGENT["builtin"]
    if free_mb is not None and need_mb > free_mb:
        raise TeamTooLarge(
            f"{n} agents ({learned} learned) need about {need_mb:.0f} MB, and {free_mb:.0f} "
            "MB are available: spawn fewer here (--spawn-agents) and the rest on another "
            "machine (docs/BUS.md, \"Several machines\")")
    warnings = []
    supported = SUPPORTED_AGENTS * cores // SUPPORTED_CORES
    if n > supported:
        warnings.append(
            f"{n} agents on {cores} cores: the largest team measured is {SUPPORTED_AGENTS} "
            f"on {SUPPORTED_CORES} cores (docs/SCALE.md); past it the decisions slow down "
            "and the sequential order's deadline may run out (the trace is then no longer "
            "the engine's)")
    return warnings
