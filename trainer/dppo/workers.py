"""The rollout workers this trainer spawns (`python -m trainer.dppo.worker`): started in their own
process groups, replaced when one dies (its seeds go to the others meanwhile), stopped
with the run. Workers started by hand on other hosts join through the router alone."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from belief_service.transport import auth, supervise
from trainer.dppo.config import TrainError


class Workers:
    def __init__(self, out: Path, init: Path | None, count: int,
                 module: str = "trainer.dppo.worker"):
        """module: the worker's entry point (trainer.ppo.run runs PPO's, which needs no --init)."""
        self.logs = out / "logs"
        self.init = None if init is None else Path(init).resolve()
        self.module = module
        self.count = count
        self.children: list[tuple[int, subprocess.Popen]] = []
        self.respawns = 0
        self.endpoint, self.run = "", ""
        self.security: Path | None = None

    def start(self, endpoint: str, run: str, security: Path | None = None) -> None:
        self.endpoint, self.run, self.security = endpoint, run, security
        for slot in range(self.count):
            self.spawn(slot)

    def spawn(self, slot: int) -> None:
        self.logs.mkdir(exist_ok=True)
        init = [] if self.init is None else ["--init", str(self.init)]
        login = []
        if self.security is not None:  # its slot's login, and a name the slot may use
            login = ["--credentials", str(self.security / f"{auth.worker_user(slot)}.json"),
                     "--name", auth.worker_name(slot)]
        proc = supervise.spawn_module(self.module, [
            "--connect", self.endpoint, "--run", self.run, *init,
            "--parent", str(os.getpid()), *login], self.logs / f"worker-{slot}.log", mode="a")
        self.children.append((slot, proc))

    def watch(self) -> None:
        """Replace a worker that died; TrainError when they keep dying."""
        for slot, proc in list(self.children):
            if proc.poll() is not None:
                self.respawns += 1
                if self.respawns > 3 * max(1, self.count):
                    raise TrainError("--workers", f"workers keep dying (see {self.logs})")
                self.children.remove((slot, proc))
                self.spawn(slot)

    def stop(self) -> None:
        """The workers were told to stop (the stop policy message): 3 s, then signals."""
        supervise.stop_all([p for _, p in self.children], grace=3.0)
