"""Two machines in one: two Linux network namespaces joined by a veth pair, with
link-local addresses that exist only inside them (nothing is routed out). For the
multi-host test and `python -m launcher.benches.hostbench`; needs root and iproute2.

    hosts = Hosts(); hosts.make()          # NetnsError (with why) where it cannot
    hosts.start("a", "-m", "launcher.cli", "run", ..., log=path)   # python in host a
    hosts.link(up=False)                   # a partition, until link(up=True)
    hosts.cleanup()                        # stops what it started, removes both
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ADDR = {"a": "169.254.77.1", "b": "169.254.77.2"}  # link-local, inside the namespaces only
ROOT = Path(__file__).resolve().parents[2]
TLS_PORT = 7448  # the routers' link (host a listens)
TEAM = "mh"


class NetnsError(RuntimeError):
    """Namespaces cannot be made here (the message says why)."""


class Hosts:
    def __init__(self):
        tag = os.getpid() % 100000
        self.ns = {"a": f"aidA{tag}", "b": f"aidB{tag}"}
        self.veth = {"a": f"aida{tag}", "b": f"aidb{tag}"}  # 15 characters at most
        self.procs: list[subprocess.Popen] = []

    @staticmethod
    def ip(*args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)

    def make(self) -> None:
        if os.geteuid() != 0:
            raise NetnsError("making network namespaces needs root")
        if shutil.which("ip") is None:
            raise NetnsError("no `ip` command (iproute2) to make network namespaces")
        try:
            for h in "ab":
                self.ip("netns", "add", self.ns[h])
            self.ip("link", "add", self.veth["a"], "type", "veth", "peer", "name",
                    self.veth["b"])
            for h in "ab":
                self.ip("link", "set", self.veth[h], "netns", self.ns[h])
                self.ip("-n", self.ns[h], "addr", "add", f"{ADDR[h]}/30", "dev", self.veth[h])
                self.ip("-n", self.ns[h], "link", "set", self.veth[h], "up")
                self.ip("-n", self.ns[h], "link", "set", "lo", "up")
        except subprocess.CalledProcessError as e:
            self.cleanup()
            raise NetnsError(f"cannot make network namespaces here: "
                             f"{(e.stderr or '').strip()}") from None

    def link(self, up: bool) -> None:
        """Host a's end of the veth up or down: down, neither side reaches the other."""
        self.ip("-n", self.ns["a"], "link", "set", self.veth["a"], "up" if up else "down")

    def start(self, host: str, *args: str, log: Path) -> subprocess.Popen:
        """`python ARGS` in host's namespace (the working tree's code, our environment)."""
        with open(log, "w") as f:
            p = subprocess.Popen(["ip", "netns", "exec", self.ns[host], sys.executable, *args],
                                 cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        self.procs.append(p)
        return p

    def cleanup(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.procs.clear()
        for h in "ab":  # removing a namespace removes its end of the veth, and so the pair
            subprocess.run(["ip", "netns", "del", self.ns[h]], capture_output=True)


def two_host_run(hosts: Hosts, sec: Path, out: Path, *args: str, tls: bool = True,
                 partition_s: float = 0.0) -> tuple[int, dict, str]:
    """One episode across the two hosts: host a runs `aid run` (router, world, monitor,
    agents 0-1), host b a standalone router joined to it (over mutual TLS, or plain TCP and
    --insecure) and agents 2-3 by hand; with `partition_s`, the link goes down for that
    long once agents of both hosts have moved. Returns (aid run's exit code, the record,
    aid run's log)."""
    out.mkdir(parents=True)
    if tls:
        link = f"tls/{ADDR['a']}:{TLS_PORT}"
        secure_b, secure_a = ["--security", str(sec)], ["--security", str(sec)]
        cred = lambda i: ["--credentials", str(sec / f"agent-{i}.json")]  # noqa: E731
    else:
        link = f"tcp/{ADDR['a']}:{TLS_PORT}"
        secure_b, secure_a, cred = ["--insecure"], ["--insecure"], lambda i: []
    router = hosts.start("b", "-m", "belief_service.transport.bus", *secure_b, "--listen",
                         "tcp/127.0.0.1:7447", "--connect", link, log=out / "router-b.log")
    launcher = hosts.start("a", "-m", "launcher.cli", "run", "--agents", "4", "--team", TEAM,
                           "--spawn-agents", "0-1", "--port", "7447", "--listen", link,
                           "--out", str(out / "run"), "--timeout", "300", *secure_a, *args,
                           log=out / "launcher.log")
    agents = [hosts.start("b", "-m", "agent_node", "--id", str(i), "--team", TEAM,
                          "--connect", "tcp/127.0.0.1:7447", "--out",
                          str(out / "run" / "agents"), *cred(i), log=out / f"agent-{i}.log")
              for i in (2, 3)]
    try:
        if partition_s:
            deadline = time.monotonic() + 240
            tracks = out / "run" / "agents"
            # The episode has started (and agents on both hosts have moved) once a track
            # file of each side is there.
            while not ((tracks / "agent-0.json").exists()
                       and (tracks / "agent-2.json").exists()):
                if time.monotonic() > deadline or launcher.poll() is not None:
                    raise NetnsError("the episode never started: "
                                     + (out / "launcher.log").read_text()[-2000:])
                time.sleep(0.05)
            hosts.link(up=False)
            time.sleep(partition_s)  # the partition itself: a duration, not a wait for luck
            hosts.link(up=True)
        rc = launcher.wait(timeout=400)
        for a in agents:
            a.wait(timeout=60)
    finally:
        router.terminate()
        router.wait(timeout=30)
    log = (out / "launcher.log").read_text()
    path = out / "run" / "record.jsonl"
    record = json.loads(path.read_text().splitlines()[0]) if path.exists() else {}
    return rc, record, log
