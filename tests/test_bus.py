"""The bus processes end to end: real processes over loopback zenoh on free ports.

Each episode is short (budget 0.6-3.0, 2-3 agents) so the file runs in about a minute.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from procs import children_of

import intent_proto as ip
from belief_service.transport import bus

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parent.parent


# --- helpers -------------------------------------------------------------------------------------


def aid_run(tmp_path: Path, *args: str, name: str = "run"):
    """Start `aid run` on a free port; returns (process, port, run dir)."""
    port = bus.free_port()
    out = tmp_path / name
    cmd = [sys.executable, "-m", "launcher.cli", "run", "--port", str(port), "--out", str(out),
           "--team", f"t{port}", *args]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    return proc, port, out


def finish(proc, timeout=120):
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def record_of(out: Path) -> dict:
    return json.loads((out / "record.jsonl").read_text().splitlines()[0])


def engine_record(seed: int, agents: int, budget: float, planner: str = "rigtree") -> dict:
    """The in-process engine's record, on one thread as `aid bench` runs it (and as the
    agents run: several BLAS/torch threads may sum in another order)."""
    code = ("import json, sys; from launcher.benches.bench import run_one; "
            f"r = run_one({planner!r}, {agents}, {seed}, {{'budget': {budget}}}); "
            "sys.stdout.write(json.dumps(r))")
    env = {**os.environ, **{v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                              "MKL_NUM_THREADS")}}
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120, check=True)
    return json.loads(r.stdout)


def agent_pid(launcher: int, agent: int, timeout=30.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for pid, cmd in children_of(launcher).items():
            if "agent_node" in cmd and f"--id {agent} " in cmd + " ":
                return pid
        time.sleep(0.05)
    raise AssertionError(f"agent {agent} never started")


def when_moved(port: int, team: str, agent: int, action, timeout=60.0,
               credentials: Path | None = None) -> threading.Thread:
    """Run `action()` as soon as `agent` reports a first move on its odometry (heard as
    the user of `credentials`: the run's RUN_DIR/security/spy.json)."""
    def watch():
        deadline = time.monotonic() + timeout
        session = None
        while session is None and time.monotonic() < deadline:
            try:
                session = bus.open_client(bus.endpoint(port), credentials)
            except bus.BusError:
                time.sleep(0.1)  # the launcher's router (or its credentials) not there yet
        moved = threading.Event()

        def on_odom(sample):
            msg = ip.safe_decode(bus.payload_bytes(sample), ip.Odom, ip.RejectCounter())
            if msg is not None and msg.distance > 0:
                moved.set()

        sub = session.declare_subscriber(ip.keys.odom(team, agent), on_odom)
        if moved.wait(timeout):
            action()
        sub.undeclare()
        session.close()

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    return t


# --- (a) lockstep equals the in-process engine ---------------------------------------------------


def test_lockstep_equals_in_process_engine(tmp_path):
    seed = 7
    proc, _, out = aid_run(tmp_path, "--agents", "3", "--planner", "rigtree", "--seed", str(seed),
                           "--lockstep", "--budget", "0.6")
    rc, stdout, err = finish(proc)
    assert rc == 0, err
    bus_rec = record_of(out)
    engine = engine_record(seed, 3, 0.6)
    assert bus_rec["final_trace"] == engine["final_trace"]  # exactly: same float order
    assert bus_rec["trace_curve"] == engine["trace_curve"]
    assert bus_rec["measurements"] == engine["measurements"]
    assert bus_rec["paths"] == engine["paths"]
    assert bus_rec["intents"] == engine["intents"]
    assert [(d["agent"], d["distance"]) for d in bus_rec["decisions"]] == \
        [(d["agent"], d["distance"]) for d in engine["decisions"]]
    assert set(engine) <= set(bus_rec)  # the same keys, plus the bus's own
    assert bus_rec["dead_agents"] == [] and bus_rec["hung_agents"] == []
    for f in ("scenario.json", "stats.json", "summary.json", "logs/world.log",
              "logs/monitor.log", "logs/agent-0.log", "agents/agent-2.json"):
        assert (out / f).exists(), f
    assert "final trace" in stdout


def test_agent_started_by_hand_joins_the_team(tmp_path):
    """--spawn-agents leaves agent 2 to us, as on another machine: it has no track file,
    so its part of the record comes from the bus alone; lockstep stays exact."""
    proc, port, out = aid_run(tmp_path, "--agents", "3", "--seed", "2", "--lockstep",
                              "--budget", "0.6", "--spawn-agents", "0-1")
    deadline = time.monotonic() + 30
    while not (out / "scenario.json").exists():  # written once the router listens
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    hand = subprocess.Popen([sys.executable, "-m", "agent_node", "--id", "2", "--team",
                             f"t{port}", "--connect", bus.endpoint(port), "--credentials",
                             str(out / "security" / "agent-2.json")], cwd=ROOT,
                            env={**os.environ, "OMP_NUM_THREADS": "1",
                                 "OPENBLAS_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        rc, _, err = finish(proc, timeout=60)
        assert rc == 0, err
        assert hand.wait(timeout=10) == 0  # it left on the launcher's stop message
    finally:
        hand.kill()
    rec = record_of(out)
    engine = engine_record(2, 3, 0.6)
    assert rec["final_trace"] == engine["final_trace"]
    assert [d["seconds"] is None for d in rec["decisions"]] == \
        [d["agent"] == 2 for d in rec["decisions"]]
    assert rec["paths"][2][0] == engine["paths"][2][0] and rec["paths"][2][-1] == \
        pytest.approx(engine["paths"][2][-1])


# --- (b) free-running: every agent fuses its peers' intents ------------------------------------


def test_free_running_agents_fuse_peer_intents(tmp_path):
    proc, _, out = aid_run(tmp_path, "--agents", "3", "--seed", "3", "--budget", "0.6")
    rc, _, err = finish(proc)
    assert rc == 0, err
    stats = json.loads((out / "stats.json").read_text())
    assert sorted(stats) == ["0", "1", "2"]
    for agent, counters in stats.items():
        assert counters["fused"] >= 1, (agent, counters)
        assert counters.get("rejected", 0) == 0 and counters.get("gaps", 0) == 0
        assert counters["decisions"] == 3
    rec = record_of(out)
    assert rec["complete"] and rec["distances"] == pytest.approx([0.6] * 3)
    assert rec["final_trace"] == rec["trace_curve"][-1][1]


# --- (c) a SIGKILLed agent ------------------------------------------------------------------------


def test_killed_agent_leaves_the_team_finishing(tmp_path):
    """The others finish, but the run is not complete: it says who and why, exit 1."""
    proc, port, out = aid_run(tmp_path, "--agents", "3", "--seed", "4", "--budget", "3.0")
    victim = agent_pid(proc.pid, 1)
    when_moved(port, f"t{port}", 1, lambda: os.kill(victim, signal.SIGKILL),
               credentials=out / "security" / "spy.json")
    rc, stdout, err = finish(proc)
    assert rc == 1, err
    rec = record_of(out)
    assert rec["dead_agents"] == [1]
    assert not rec["complete"] and any(w.startswith("agent 1 died") for w in rec["outcome"])
    assert "incomplete: agent 1 died" in stdout
    assert rec["distances"][0] == pytest.approx(3.0) and rec["distances"][2] == pytest.approx(3.0)
    assert 0 < rec["distances"][1] < 3.0
    assert children_of(proc.pid) == {}


# --- (d) a SIGSTOPped agent -----------------------------------------------------------------------


def test_stopped_agent_is_left_behind_within_seconds(tmp_path):
    proc, port, out = aid_run(tmp_path, "--agents", "3", "--seed", "5", "--budget", "3.0")
    victim = agent_pid(proc.pid, 2)
    stopped_at = []

    def freeze():
        os.kill(victim, signal.SIGSTOP)
        stopped_at.append(time.monotonic())

    when_moved(port, f"t{port}", 2, freeze, credentials=out / "security" / "spy.json")
    rc, _, err = finish(proc)
    assert rc == 1, err
    rec = record_of(out)
    assert 2 in rec["dead_agents"] + rec["hung_agents"]  # lease (2 s) or heartbeat (3 s)
    assert not rec["complete"] and any(w.startswith("agent 2 ") for w in rec["outcome"])
    assert rec["distances"][0] == pytest.approx(3.0) and rec["distances"][1] == pytest.approx(3.0)
    assert stopped_at and rec["wall_time_s"] < 15.0
    assert children_of(proc.pid) == {}  # the launcher killed the stopped one too


# --- (e) malformed messages are counted and dropped -----------------------------------------------


TYPE_OF = {"measurements": "MeasurementBatch", "intent": "Intent", "odom": "Odom"}


def malformed(i: int, sender: int) -> tuple[str, bytes]:
    """The i-th malformed payload and the kind of key it goes on."""
    # Agents of an ordered run follow no peer odometry (only the monitor and async agents
    # do), so the garbage goes on the keys every agent decodes.
    kind = ("measurements", "intent")[(i // 2) % 2]
    variants = [
        os.urandom(1 + i % 50),  # not msgpack (or not a map)
        b"",
        msgpack.packb([1, "Odom", {}]),  # bad envelope
        msgpack.packb({"v": 2, "type": "Odom", "body": {}}),  # bad version
        msgpack.packb({"v": 1, "type": "Nope", "body": {}}),  # unknown type
        ip.encode(ip.Score(distance=1.0, trace=1.0, measurements=0, stamp=1.0)),  # unexpected
        msgpack.packb({"v": 1, "type": TYPE_OF[kind], "body": {"agent": sender}}),  # invalid
        b"\x00" * (ip.SMALL_CAP + 10),  # oversize
        ip.encode(ip.MeasurementBatch(  # well formed, but another agent's message on our key
            agent=1 - sender, seq=0, episode="x", points=np.zeros((0, 2)), values=np.zeros(0),
            distance=0.0)),
    ]
    payload = variants[i % len(variants)]
    if i % len(variants) == 8:
        kind = "measurements"
    return kind, payload


def test_malformed_messages_are_counted_not_fatal(tmp_path):
    from belief_service.core.scenario import Scenario
    from launcher.run import RunConfig, run

    # Two agents: a message on agent k's key is heard by exactly one agent, the other one,
    # so the rejections of the team sum to the number of messages sent.
    n_bad = 1000
    cfg = RunConfig(scenario=Scenario(agents=2, budget=3.0), planners={0: "rigtree",
                    1: "rigtree"}, seed=6, out=tmp_path / "run", port=0,
                    team="malformed", timeout=120, live=False)
    injector = {}

    def inject(team):
        def send():
            pubs = {}
            for i in range(n_bad):
                sender = i % 2
                kind, payload = malformed(i, sender)
                key = ip.keys.agent_key(team.cfg.team, sender, kind)
                if key not in pubs:
                    pubs[key] = team.session.declare_publisher(
                        key, congestion_control=bus.BLOCK)
                pubs[key].put(payload)
            for p in pubs.values():
                p.undeclare()
        injector["thread"] = threading.Thread(target=send)
        injector["thread"].start()  # while the episode runs

    heard = n_bad

    def check(team):
        injector["thread"].join()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            stats = team.query_stats()
            if sum(c.get("rejected", 0) for c in stats.values()) >= heard:
                break
            time.sleep(0.1)
        # The monitor exits once it has written the record; everyone else is still up.
        assert team.child("monitor").proc.returncode == 0
        assert all(c.proc.poll() is None for c in team.children if c.name != "monitor")

    summary = run(cfg, before_start=inject, before_stop=check)
    stats = json.loads((tmp_path / "run" / "stats.json").read_text())
    assert sorted(stats) == ["0", "1"]
    assert sum(c.get("rejected", 0) for c in stats.values()) == heard
    assert all(c.get("rejected", 0) > 0 for c in stats.values())
    reasons = {k for c in stats.values() for k in c if k.startswith("rejected.")}
    assert {"rejected.not_msgpack", "rejected.oversize", "rejected.invalid",
            "rejected.wrong_agent"} <= reasons
    assert summary["complete"] and summary["dead_agents"] == []
    assert [a["distance"] for a in summary["agents"]] == pytest.approx([3.0, 3.0])


# --- (f) a busy port, and Ctrl-C ------------------------------------------------------------------


def test_busy_port_is_a_clear_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "launcher.cli", "run", "--port", str(port),
                            "--budget", "0.6"], cwd=ROOT, capture_output=True, text=True,
                           timeout=60)
    assert r.returncode == 2
    assert "--port" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_ctrl_c_leaves_no_process_behind(tmp_path):
    proc, _, out = aid_run(tmp_path, "--agents", "3", "--budget", "60")
    deadline = time.monotonic() + 60
    while not list((out / "agents").glob("agent-*.json")):  # the episode has started
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    assert len(children_of(proc.pid)) == 5
    proc.send_signal(signal.SIGINT)
    rc, _, err = finish(proc, timeout=30)
    assert rc == 130, err
    assert children_of(proc.pid) == {}


def test_monitor_bounds_what_it_keeps_before_the_start(monkeypatch):
    """Messages before the start message are kept for it, up to a cap; the rest are counted
    and dropped, so a flood before the start cannot grow the monitor without bound."""
    from belief_service import monitor as mon
    from belief_service.transport import stream

    monkeypatch.setattr(stream, "EARLY_LIMIT", 5)
    port = bus.free_port()
    router = bus.open_router(port)
    client = bus.open_client(f"tcp/127.0.0.1:{port}")
    try:
        m = mon.Monitor(router, "early", None)
        pub = client.declare_publisher(ip.keys.odom("early", 0))
        time.sleep(0.5)
        for i in range(8):
            pub.put(ip.encode(ip.Odom(agent=0, position=(0.5, 0.5), distance=0.0,
                                      remaining=3.0, done=False, heartbeat=i,
                                      stamp=time.time(), episode="e0")))
            time.sleep(0.01)  # a router keeps one a millisecond of an agent's key a link
        deadline = time.monotonic() + 10
        while m.counters.snapshot().get("decoded", 0) < 8 and time.monotonic() < deadline:
            time.sleep(0.05)
        # On a loaded machine the router may still see two within a millisecond and drop
        # one (the odometry key is best-effort); the bound must hold for what arrived.
        decoded = m.counters.snapshot()["decoded"]
        assert decoded >= 6
        assert len(m.stream.early) == 5 and m.counters.snapshot()["dropped.early"] == decoded - 5
    finally:
        client.close()
        router.close()


def test_agent_counts_gaps_and_duplicates_in_a_peer_stream():
    """A lost intent is counted as a gap and a repeated one as a duplicate (the stream goes
    on from the newest); a batch ahead of a lost one is held for it and asked for again,
    and with no history to answer (this sender has none) taken after HOLD_S, the loss
    counted: one lost message does not stall the agent."""
    from agent_node.node import AgentNode
    from belief_service.core.scenario import Scenario

    port = bus.free_port()
    router = bus.open_router(port)
    client = bus.open_client(f"tcp/127.0.0.1:{port}")
    node = AgentNode(router, "gaps", 1, "greedy")
    try:
        time.sleep(0.5)
        control = client.declare_publisher(ip.keys.control("gaps"))
        control.put(ip.encode(ip.Control(action="start", episode="e1", seed=3, agents=2,
                                         scenario=Scenario(agents=2).model_dump())))
        batches = client.declare_publisher(ip.keys.measurements("gaps", 0))
        intents = client.declare_publisher(ip.keys.intent("gaps", 0))
        for seq in (0, 3, 1):  # 1 and 2 lost, then 1 arrives late
            batches.put(ip.encode(ip.MeasurementBatch(
                agent=0, seq=seq, episode="e1", points=np.full((2, 2), 0.5),
                values=np.zeros(2), distance=0.2 * (seq + 1))))
            intents.put(ip.encode(ip.Intent(
                agent=0, episode="e1", mean=(0.5, 0.5), cov=np.eye(2) * 0.01,
                waypoints=np.full((1, 2), 0.5), distance=0.2 * seq, stamp=time.time(),
                seq=seq)))
            time.sleep(0.003)  # a router keeps one a millisecond of an agent's key a link
        from belief_service.transport.stream import HOLD_S
        deadline = time.monotonic() + HOLD_S + 10
        while node.peers[0].batches < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        c = node.counters.snapshot()
        assert c["decoded"] == 7  # the start and six peer messages
        assert c["held"] == 1 and c["held.applied"] == 1  # batch 3, waiting for 1, then 2
        assert c["gave_up.timeout"] == 1 and c["asked.measurements"] >= 2
        assert c["gaps"] == 3 and c["duplicates"] == 1  # batch 2, intents 1 and 2 lost
        assert node.peers[0].batches == 4 and node.peers[0].intent_seq == 3
        assert c["fused"] == 2
    finally:
        node.close()
        client.close()
        router.close()
