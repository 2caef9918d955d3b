"""Two machines in one (issue 15): two network namespaces made here, joined by a veth pair
with link-local addresses that exist only inside them, a router in each joined over mutual
TLS with the run's CA. Host A runs `aid run` (its router, the world, the monitor, agents
0-1), host B a standalone router and agents 2-3 started by hand, as the README's recipe.

- lockstep: the final trace equals `aid bench` exactly;
- a 3 s partition (the veth link down, then up) during a free-running run: the team still
  finishes, and the record says what host A saw of host B.

Skipped, saying why, where namespaces cannot be made (no root, no `ip`). The namespaces
are removed whatever happens.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_bus import ROOT, engine_record

from belief_service import auth

pytestmark = pytest.mark.slow

ADDR = {"a": "169.254.77.1", "b": "169.254.77.2"}  # link-local, inside the namespaces only
TLS_PORT = 7448
TEAM = "mh"


class Hosts:
    """Two namespaces and the veth between them; `exec(host, cmd)` runs a command there."""

    def __init__(self):
        tag = os.getpid() % 100000
        self.ns = {"a": f"aidA{tag}", "b": f"aidB{tag}"}
        self.veth = {"a": f"aida{tag}", "b": f"aidb{tag}"}
        self.procs: list[subprocess.Popen] = []

    def ip(self, *args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)

    def make(self) -> None:
        for h in "ab":
            self.ip("netns", "add", self.ns[h])
        self.ip("link", "add", self.veth["a"], "type", "veth", "peer", "name", self.veth["b"])
        for h in "ab":
            self.ip("link", "set", self.veth[h], "netns", self.ns[h])
            self.ip("-n", self.ns[h], "addr", "add", f"{ADDR[h]}/30", "dev", self.veth[h])
            self.ip("-n", self.ns[h], "link", "set", self.veth[h], "up")
            self.ip("-n", self.ns[h], "link", "set", "lo", "up")

    def link(self, up: bool) -> None:
        self.ip("-n", self.ns["a"], "link", "set", self.veth["a"], "up" if up else "down")

    def start(self, host: str, *cmd: str, log: Path) -> subprocess.Popen:
        f = open(log, "w")
        p = subprocess.Popen(["ip", "netns", "exec", self.ns[host], sys.executable, *cmd],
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
        for h in "ab":  # removing a namespace removes its end of the veth, and so the pair
            subprocess.run(["ip", "netns", "del", self.ns[h]], capture_output=True)


@pytest.fixture
def hosts():
    if os.geteuid() != 0:
        pytest.skip("making network namespaces needs root")
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2) to make network namespaces")
    h = Hosts()
    try:
        h.make()
    except subprocess.CalledProcessError as e:
        h.cleanup()
        pytest.skip(f"cannot make network namespaces here: {e.stderr.strip()}")
    try:
        yield h
    finally:
        h.cleanup()


def two_host_run(hosts: Hosts, sec: Path, out: Path, *args: str, tls: bool = True,
                 partition_s: float = 0.0) -> tuple[int, dict, str]:
    """One episode across the two hosts; returns (aid run's exit code, record, its log)."""
    out.mkdir(parents=True)
    if tls:
        link = f"tls/{ADDR['a']}:{TLS_PORT}"
        secure_b, secure_a = ["--security", str(sec)], ["--security", str(sec)]
        cred = lambda i: ["--credentials", str(sec / f"agent-{i}.json")]  # noqa: E731
    else:
        link = f"tcp/{ADDR['a']}:{TLS_PORT}"
        secure_b, secure_a, cred = ["--insecure"], ["--insecure"], lambda i: []
    router = hosts.start("b", "-m", "belief_service.bus", *secure_b, "--listen",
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
            while not ((tracks / "agent-0.json").exists() and (tracks / "agent-2.json").exists()):
                assert time.monotonic() < deadline and launcher.poll() is None, \
                    (out / "launcher.log").read_text()[-2000:]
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


def test_lockstep_across_two_hosts_over_tls_equals_the_bench(hosts, tmp_path):
    sec = auth.make(tmp_path / "sec", TEAM, 4, hosts=list(ADDR.values()))
    rc, rec, log = two_host_run(hosts, sec, tmp_path / "lockstep", "--lockstep", "--seed", "3",
                                "--budget", "0.6")
    assert rc == 0, log[-3000:]
    engine = engine_record(3, 4, 0.6)
    assert rec["final_trace"] == engine["final_trace"]
    assert rec["trace_curve"] == engine["trace_curve"]
    assert rec["complete"] and rec["outcome"] == []


def test_a_partition_between_the_hosts_during_a_free_running_run(hosts, tmp_path):
    sec = auth.make(tmp_path / "sec", TEAM, 4, hosts=list(ADDR.values()))
    rc, rec, log = two_host_run(hosts, sec, tmp_path / "partition", "--seed", "5",
                                "--budget", "3.0", partition_s=3.0)
    assert rec, log[-3000:]
    # The team finished: every agent, on either side, spent its budget.
    assert rec["distances"] == pytest.approx([3.0] * 4), (rec["outcome"], log[-2000:])
    assert rec["dead_agents"] == [] and rec["hung_agents"] == []
    # What host A saw: agents 2-3 silent for the partition (or, had their odometry come
    # back within HANG_S, decisions taken without their plans), and then back.
    silent = {a for a, _, s in rec["silences"] if s >= 2.5}
    missed = {j for d in rec["decisions"] for j in d.get("order_missed") or []}
    assert silent == {2, 3} or missed & {0, 1, 2, 3}, (rec["silences"], missed)
    assert rc == 0 and rec["complete"], rec["outcome"]
