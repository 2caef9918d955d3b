"""The processes of an `aid run`: spawning the world, the monitor, the agents (and a
recorder), what they expect of the bus, their peak memory, and stopping them all. A mixin
of launcher.run.Team, whose configuration and run directory it reads.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from belief_service.transport import supervise

STOP_GRACE_S = 3.0  # children get this long to exit after the stop message


@dataclass
class Child:
    name: str
    proc: subprocess.Popen | supervise.ForkedProcess
    log: Path



class TeamChildren:
    """Spawn, list and stop the run's children (every one in its own process group). On
    Linux the agents are forked from one fork server (agent_node/forkserver.py) that
    imported them and warmed up their planners once, started first so that it does so
    while the world and the monitor start: a learned agent's torch, checkpoint and traced
    networks are then paid once a team and shared, not once an agent (docs/SCALE.md,
    "Memory"). Elsewhere each agent is spawned."""

    forks: supervise.ForkServer | None = None

    def spawn(self) -> None:
        cfg, d = self.cfg, self.run_dir
        for sub in ("logs", "agents"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        ids = list(range(self.n)) if cfg.spawn is None else list(cfg.spawn)
        if ids and sys.platform.startswith("linux"):  # macOS: not fork-safe; Windows: no fork
            preload = [a for spec in dict.fromkeys(cfg.planners[i] for i in ids)
                       for a in ("--planner", spec)]
            self.forks = supervise.ForkServer("agent_node.forkserver", preload,
                                              d / "logs" / "forkserver.log")
        (d / "scenario.json").write_text(json.dumps({
            "scenario": cfg.scenario.model_dump(), "seed": cfg.seed, "lockstep": cfg.lockstep,
            "order": "lockstep" if cfg.lockstep else cfg.order,
            "order_deadline": cfg.order_deadline,
            "planners": cfg.planners, "team": cfg.team, "endpoint": self.endpoint,
            "episode": self.episode, "command": cfg.command,
            "security": "insecure" if self.security is None else str(self.security)},
            indent=2))
        if cfg.record is not None or cfg.foxglove is not None:  # first: it hears everything
            self._spawn("recorder", "launcher.recording.recorder", [
                "--exit-on-stop",
                *(["--out", str(cfg.record)] if cfg.record is not None else []),
                *(["--foxglove", str(cfg.foxglove)] if cfg.foxglove is not None else [])])
        key = self.signer.save(d / "world-signing.key")  # 0600, read by the world only
        self._spawn("world", "belief_service.world", ["--signing-key", str(key)])
        self._spawn("monitor", "belief_service.monitor", ["--out", str(d)])
        for i in ids:
            self._spawn(f"agent-{i}", "agent_node", ["--id", str(i), "--planner",
                                                     cfg.planners[i], "--out", str(d / "agents")])

    def _spawn(self, name: str, module: str, args: list[str]) -> None:
        log = self.run_dir / "logs" / f"{name}.log"
        forked = module == "agent_node" and self.forks is not None
        # --episode: the children accept control for this episode only.
        cred = self.credential(name)  # each child gets its own identity, by file
        args = ["--team", self.cfg.team, "--connect", self.endpoint, "--parent", str(os.getpid()),
                "--episode", self.episode,
                *(["--credentials", str(cred)] if cred is not None else []), *args]
        proc = self.forks.spawn(args, log) if forked else \
            supervise.spawn_module(module, args, log)
        self.children.append(Child(name, proc, log))

    def child(self, name: str) -> Child:
        return next(c for c in self.children if c.name == name)

    def expected(self) -> set[tuple[str, int]]:
        rec = {("recorder", c.proc.pid) for c in self.children if c.name == "recorder"}
        return {("world", 0), ("monitor", 0)} | {("agent", i) for i in range(self.n)} | rec

    def peak_memory_mb(self) -> dict[str, float]:
        """Each live child's peak resident memory (VmHWM), in MiB; Linux only."""
        out = {}
        for c in self.children:
            try:
                for line in Path(f"/proc/{c.proc.pid}/status").read_text().splitlines():
                    if line.startswith("VmHWM:"):
                        out[c.name] = int(line.split()[1]) / 1024.0
            except OSError:
                pass
        return out

    def shared_memory_mb(self) -> dict[str, dict[str, float]]:
        """Each live child's (and the fork server's) resident memory now, in MiB, with the
        shared pages counted fairly: `pss` (each shared page divided among the processes
        that map it; summed over processes, the team's real footprint) and `uss` (the
        process's private pages alone). VmHWM counts a forked agent's shared pages whole;
        Linux only (/proc/PID/smaps_rollup)."""
        procs = [(c.name, c.proc.pid) for c in self.children]
        if self.forks is not None:
            procs.append(("forkserver", self.forks.proc.pid))
        out = {}
        for name, pid in procs:
            try:
                fields = dict(line.split()[:2] for line in
                              Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:])
                kb = {k.rstrip(":"): int(v) for k, v in fields.items()}
                out[name] = {"pss": kb["Pss"] / 1024.0,
                             "uss": (kb["Private_Clean"] + kb["Private_Dirty"]) / 1024.0}
            except (OSError, KeyError, ValueError):
                pass
        return out

    def stop(self) -> None:
        """Stop every child, politely first; no process is left behind."""
        self.send_stop()
        supervise.stop_all([c.proc for c in self.children], STOP_GRACE_S)
        if self.forks is not None:
            self.forks.close()
