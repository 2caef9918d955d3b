"""Hostile traffic against a real team: real processes, loopback zenoh, free ports.

The attacker is another client of the launcher's router (launcher/hostile.py), on an
--insecure bus: under the default access control most of these messages never reach the team
(tests/test_security.py); the defences tested here are the layer below it. Every
case is here: floods of another episode, forged sequence numbers, oversize payloads,
stray control, a second launch on a live team, a killed launcher.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from procs import children_of
from test_bus import ROOT, aid_run, engine_record, finish, record_of, when_moved

from belief_service import bus
from launcher.hostile import COUNTER, attacked_run

pytestmark = pytest.mark.slow


def test_soak_20000_hostile_messages_during_a_lockstep_run(tmp_path):
    """Wrong episodes, forged seqs, oversize payloads and stray control, flat out, from
    the first move on: the episode is still exactly the bench's, and every hostile
    message is counted, by reason, at every agent that hears it."""
    r = attacked_run(tmp_path / "run", seed=0, messages=20_000, team="soak")
    assert r["exit_code"] == 0, r.get("error") or r["record"]["outcome"]
    assert r["sent"] == 20_000
    rec = r["record"]
    engine = engine_record(0, 3, 3.0)
    assert rec["final_trace"] == engine["final_trace"]  # 64.398..., exactly
    assert rec["trace_curve"] == engine["trace_curve"]
    assert rec["complete"] and rec["outcome"] == []
    for j in range(3):
        # An agent of a lockstep run stops following odometry once it starts, so the
        # odometry attacks reach it only until then: between the two expectations.
        got, most, least = r["stats"][str(j)], r["expected"][j], r["expected_without_odom"][j]
        # Each message ends in its own reason, or as dropped where a queue overflowed.
        dropped = sum(v for k, v in got.items() if k.startswith("dropped."))
        counted = {name: got.get(name, 0) for name in most}
        assert all(counted[n] <= most[n] for n in most), (j, counted, most)
        assert sum(counted.values()) + dropped >= sum(least.values()), (j, counted, least)
        assert sum(counted.values()) >= sum(least.values()) // 2, (j, counted, least)
        assert got.get("gaps", 0) == 0 and got.get("duplicates", 0) == 0
        assert got["decisions"] == 15
    assert set(COUNTER.values()) <= set(rec["monitor_counters"])  # the monitor too


def test_killed_launcher_leaves_an_incomplete_record(tmp_path):
    """The launcher hosts the router: killing it must not leave a record that says the
    episode completed."""
    proc, port, out = aid_run(tmp_path, "--agents", "3", "--seed", "1", "--budget", "30")
    mover = when_moved(port, f"t{port}", 1, lambda: os.kill(proc.pid, signal.SIGKILL),
                       credentials=out / "security" / "spy.json")
    mover.join(timeout=90)
    proc.wait(timeout=30)
    deadline = time.monotonic() + 30
    while children_of(proc.pid) and time.monotonic() < deadline:  # they notice and exit
        time.sleep(0.1)
    assert children_of(proc.pid) == {}
    rec = record_of(out)
    assert not rec["complete"] and rec["outcome"], rec["outcome"]


def test_second_launch_on_a_live_team_is_refused(tmp_path):
    """A second `aid run` with a team name that is live on the router is refused before
    it starts anything, naming --team; the first run is untouched (exactly the engine)."""
    proc, port, out = aid_run(tmp_path, "--agents", "3", "--seed", "2", "--lockstep",
                              "--budget", "0.6", "--spawn-agents", "0-1")
    team = f"t{port}"
    try:
        deadline = time.monotonic() + 60
        while not (out / "logs" / "agent-1.log").exists():  # the first launch has spawned
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        second = subprocess.run(
            [sys.executable, "-m", "launcher.cli", "run", "--connect", bus.endpoint(port),
             "--team", team, "--budget", "0.6", "--out", str(tmp_path / "second"),
             "--security", str(out / "security")],  # the router's users: it may log in
            cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert second.returncode == 2, second.stderr
        assert "--team" in second.stderr and len(second.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "second" / "logs").exists()  # nothing was spawned
        hand = subprocess.Popen([sys.executable, "-m", "agent_node", "--id", "2", "--team",
                                 team, "--connect", bus.endpoint(port), "--credentials",
                                 str(out / "security" / "agent-2.json")], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        rc, _, err = finish(proc, timeout=120)
        assert rc == 0, err
        assert hand.wait(timeout=30) == 0
    finally:
        proc.kill()
    assert record_of(out)["final_trace"] == engine_record(2, 3, 0.6)["final_trace"]
