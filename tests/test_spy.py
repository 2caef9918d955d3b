"""`aid spy`: the bookkeeping fed by hand, then beside a real 3-agent bus run with garbage
injected on the agents' keys."""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

import intent_proto as ip
from launcher.recording import spy as spy_mod

ROOT = Path(__file__).resolve().parent.parent
GARBAGE = {  # payload -> the reason the codec gives
    b"garbage": "not_msgpack",
    msgpack.packb([1, 2, 3]): "bad_envelope",
    msgpack.packb({"v": 2, "type": "Odom", "body": {}}): "bad_version",
    msgpack.packb({"v": 1, "type": "Nope", "body": {}}): "unknown_type",
    msgpack.packb({"v": 1, "type": "Intent", "body": {"agent": 0}}): "invalid",
}


def odom(agent=0, hb=0) -> ip.Odom:
    return ip.Odom(agent=agent, position=np.array([0.25, 0.5]), distance=0.3, remaining=2.7,
                   done=False, heartbeat=hb, stamp=time.time(), episode="e")


def intent(agent=1) -> ip.Intent:
    return ip.Intent(agent=agent, episode="e", mean=np.array([0.5, 0.5]),
                     cov=np.eye(2) * 0.01, waypoints=np.array([[0.4, 0.4], [0.6, 0.6]]),
                     distance=0.2, stamp=time.time(), seq=3)


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


# --- the bookkeeping, no bus ---------------------------------------------------------------------


def test_rates_bandwidth_and_latest():
    clock = Clock()
    spy = spy_mod.Spy(clock=clock)
    payload = ip.encode(odom())
    for k in range(11):  # 10 Hz for one second
        clock.t = 100.0 + k / 10
        ev = spy.sample("aid/t/agent/0/odom", payload)
    assert ev["type"] == "Odom" and ev["message"]["agent"] == 0
    s = spy.summary()["keys"]["aid/t/agent/0/odom"]
    assert s["type"] == "Odom" and s["count"] == 11 and s["malformed"] == 0
    assert s["rate_hz"] == pytest.approx(10.0)
    assert s["bandwidth_Bps"] == pytest.approx(10 * len(payload), rel=1e-3)
    assert s["latest"] == "agent 0 at (0.25, 0.50) d=0.30 left=2.70 hb=0"
    clock.t += spy_mod.WINDOW_S + 1  # gone quiet: the rate falls, the totals stay
    s = spy.summary()["keys"]["aid/t/agent/0/odom"]
    assert s["rate_hz"] == 0.0 and s["count"] == 11 and s["mean_rate_hz"] == pytest.approx(10)


def test_malformed_payloads_are_shown_with_their_reason():
    spy = spy_mod.Spy()
    key = "aid/t/agent/1/intent"
    spy.sample(key, ip.encode(intent()))
    for payload, reason in GARBAGE.items():
        ev = spy.sample(key, payload)
        assert ev["event"] == "malformed" and ev["reason"] == reason
    s = spy.summary()["keys"][key]
    assert s["type"] == "Intent"  # the last good one
    assert s["malformed"] == len(GARBAGE) and s["count"] == len(GARBAGE) + 1
    assert s["reasons"] == {r: 1 for r in GARBAGE.values()}
    assert s["latest"].startswith("malformed: invalid")
    only_bad = spy.sample("aid/t/agent/2/odom", b"\xc1")
    assert only_bad["reason"] == "not_msgpack"
    assert spy.summary()["keys"]["aid/t/agent/2/odom"]["type"] == "malformed"
    assert "MALFORMED not_msgpack" in spy_mod.echo_line(only_bad)


def test_liveliness_and_table():
    from rich.console import Console

    spy = spy_mod.Spy()
    for i in range(3):
        spy.liveliness(f"aid/t/alive/agent/{i}", True)
    spy.liveliness("aid/t/alive/agent/1", False)
    spy.sample("aid/t/agent/0/odom", ip.encode(odom()))
    spy.sample("aid/t/agent/0/odom", b"junk")
    s = spy.summary()
    assert s["alive"] == ["aid/t/alive/agent/0", "aid/t/alive/agent/2"]
    assert s["left"] == ["aid/t/alive/agent/1"]
    console = Console(record=True, width=200)
    console.print(spy.table("tcp/127.0.0.1:1"))
    text = console.export_text()
    assert "aid/t/agent/0/odom" in text and "malformed: not_msgpack" in text
    assert "alive: t/agent/0, t/agent/2" in text and "left:  t/agent/1" in text


def test_stats_table():
    from rich.console import Console

    rows = [{"agent": 0, "key": "aid/t/agent/0/stats", "counters": {"decoded": 5, "fused": 2}},
            {"agent": 1, "key": "aid/t/agent/1/stats", "counters": {"decoded": 7}},
            {"key": "aid/t/agent/2/stats", "malformed": "not_msgpack", "detail": "x"}]
    console = Console(record=True, width=120)
    console.print(spy_mod.stats_table(rows, "t"))
    lines = console.export_text().splitlines()
    assert any("decoded" in ln and "5" in ln and "7" in ln for ln in lines)
    assert any("fused" in ln and "2" in ln and "0" in ln for ln in lines)
    assert any("agent/2/stats: not_msgpack" in ln for ln in lines)


def test_cli_errors_are_one_line():
    from belief_service.transport.bus import free_port

    port = free_port()  # nothing listens there
    for args, param in ((["--connect", f"tcp/127.0.0.1:{port}", "--duration", "1"],
                         "--connect"),
                        (["aid/**/", "--connect", f"tcp/127.0.0.1:{port}"], "KEYEXPR"),
                        (["--duration", "0"], "--duration"),
                        (["--team", "a/b"], "--team")):
        r = subprocess.run([sys.executable, "-m", "launcher.cli", "spy", *args], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and f"'{param}'" in lines[0], lines


# --- beside a real bus run -----------------------------------------------------------------------


class Lines:
    """A subprocess's stdout, line by line, without blocking the test."""

    def __init__(self, proc):
        self.q: queue.Queue = queue.Queue()
        self.all: list[str] = []
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc):
        for line in proc.stdout:
            self.q.put(line)

    def wait_for(self, pred, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.q.get(timeout=0.1)
            except queue.Empty:
                continue
            self.all.append(line)
            ev = json.loads(line)
            if pred(ev):
                return ev
        raise AssertionError(f"no such line within {timeout} s; got {self.all[-5:]}")

    def rest(self) -> list[dict]:
        while not self.q.empty():
            self.all.append(self.q.get())
        return [json.loads(ln) for ln in self.all]


@pytest.mark.slow
def test_spy_beside_a_three_agent_run(tmp_path):
    from belief_service.core.scenario import Scenario
    from belief_service.transport.bus import free_port
    from launcher.run import RunConfig, run

    port, team = free_port(), f"spy{free_port()}"
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = RunConfig(scenario=Scenario(agents=3, budget=0.6),
                    planners={i: "rigtree" for i in range(3)}, seed=0, out=tmp_path / "run",
                    port=port, team=team, timeout=120, live=False)
    bad_keys = [ip.keys.intent(team, 0), ip.keys.odom(team, 1), ip.keys.measurements(team, 2)]
    spied = {}

    def inject(session):
        for key in bad_keys:
            for payload in GARBAGE:
                session.put(key, payload)

    def before_start(t):  # every process is up: the spy joins, then the garbage comes
        proc = subprocess.Popen(
            [sys.executable, "-m", "launcher.cli", "spy", "--connect", endpoint, "--json",
             "--duration", "90", "--interval", "0.25", "--credentials",
             str(t.credential("spy"))],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        spied["proc"], spied["lines"] = proc, Lines(proc)
        spied["lines"].wait_for(lambda e: e["event"] == "ready", 60)
        joined = set()
        spied["lines"].wait_for(lambda e: e["event"] == "join" and joined.add(e["token"])
                                is None and len(joined) == 5, 30)
        time.sleep(0.5)  # the subscription reaches the router
        inject(t.session)

    def before_stop(t):  # the episode is over, the agents linger: stats, and more garbage
        inject(t.session)
        r = subprocess.run([sys.executable, "-m", "launcher.cli", "spy", "--stats", "--team",
                            team, "--connect", endpoint, "--json", "--credentials",
                            str(t.credential("spy"))], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
        spied["stats"] = r

    try:
        summary = run(cfg, before_start=before_start, before_stop=before_stop)
        time.sleep(1.0)
    finally:
        proc = spied.get("proc")
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # ends the spy early, like Ctrl-C
    rc = proc.wait(timeout=60)
    err = proc.stderr.read()
    events = spied["lines"].rest()
    assert rc == 0, err
    assert summary["complete"]

    summaries = [e for e in events if e["event"] == "summary"]
    final = summaries[-1]
    assert final["final"]
    # an agent sends its intents inside its batches: its intent key carries only garbage
    intent_keys = {k for k in final["keys"] if k.endswith("/intent")}
    assert intent_keys == {bad_keys[0]}
    assert final["keys"][bad_keys[0]]["malformed"] == final["keys"][bad_keys[0]]["count"]
    for i in range(3):
        for kind, typ in (("odom", "Odom"), ("measurements", "MeasurementBatch")):
            key = ip.keys.agent_key(team, i, kind)
            k = final["keys"][key]
            expected = 2 * len(GARBAGE) if key in bad_keys else 0
            assert k["malformed"] == expected, (key, k)
            assert k["type"] == typ and k["count"] > k["malformed"]
            assert k["mean_rate_hz"] > 0
            assert max(s["keys"].get(key, {}).get("rate_hz", 0) for s in summaries) > 0, key
    assert final["keys"][bad_keys[0]]["reasons"] == {r: 2 for r in GARBAGE.values()}
    tokens = {f"aid/{team}/alive/{r}" for r in ("world/0", "monitor/0", "agent/0",
                                                  "agent/1", "agent/2", "launcher/*")}

    def seen(event):  # the launcher's token carries its pid
        return {e["token"].rsplit("/", 1)[0] + "/*" if "/launcher/" in e["token"]
                else e["token"] for e in events if e["event"] == event}

    assert seen("join") == tokens
    assert seen("leave") <= tokens and tokens - seen("leave") <= {f"aid/{team}/alive/launcher/*"}

    r = spied["stats"]
    assert r.returncode == 0, r.stderr
    rows = [json.loads(ln) for ln in r.stdout.splitlines()]
    assert [row["agent"] for row in rows] == [0, 1, 2]
    assert all(row["counters"]["decoded"] > 0 for row in rows)
    assert sum(row["counters"].get("rejected", 0) for row in rows) > 0  # they saw garbage too
