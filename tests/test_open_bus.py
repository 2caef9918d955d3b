"""What the tools say and keep on an open bus and on one host: a stop's reported sender, the
recorder's bounded queue, the latest run's credential found by itself, and the training
login for another's router. Quick: real routers and sessions, no episode."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import intent_proto as ip
from belief_service.core.scenario import Scenario
from belief_service.transport import auth, bus

ROOT = Path(__file__).resolve().parent.parent


def control(action: str, episode: str = "e1") -> bytes:
    return ip.encode(ip.Control(action=action, episode=episode, seed=0, agents=1,
                                scenario=Scenario(agents=1).model_dump()))


def stopped_record(secured: bool) -> dict:
    from belief_service.monitor import Monitor

    port = bus.free_port()
    router = bus.open_router(port)
    monitor = Monitor(router, "ob", None, episode="e1", secured=secured)
    got: dict = {}
    runner = threading.Thread(target=lambda: got.update(monitor.run(threading.Event())))
    try:
        runner.start()
        router.put(ip.keys.control("ob"), control("start"))
        time.sleep(0.3)
        router.put(ip.keys.control("ob"), control("stop"))
        runner.join(timeout=20)
    finally:
        monitor.close()
        monitor.stream.close()
        router.close()
    return got


def test_a_stop_on_an_open_bus_is_not_said_to_be_the_launchers():
    rec = stopped_record(secured=False)
    assert not rec["complete"]
    why = rec["outcome"][0]
    assert "launcher" not in why and "sender unknown" in why and "aid/ob/control" in why
    assert "stopped by the launcher" in stopped_record(secured=True)["outcome"][0]


def test_the_recorders_queue_is_bounded_and_counts_what_it_drops(tmp_path, monkeypatch):
    from launcher.recording import recorder

    monkeypatch.setattr(recorder, "QUEUE_MESSAGES", 5)
    rec = recorder.Recorder("t", out=tmp_path / "r.mcap")
    for _ in range(8):
        rec.put("aid/t/x", b"abc")
    assert rec.queue.qsize() == 5 and rec.counters.snapshot()["dropped.queue"] == 3
    monkeypatch.setattr(recorder, "QUEUE_BYTES", 20)
    rec.put("aid/t/x", bytes(21))
    assert rec.counters.snapshot()["dropped.queue"] == 4
    rec.close(["test"])


def fake_run(root: Path, name: str, port: int, team: str, insecure: bool = False) -> Path:
    d = root / name
    d.mkdir(parents=True)
    security = "insecure"
    if not insecure:
        security = str(auth.make(d / "security", team, agents=1))
    (d / "scenario.json").write_text(json.dumps({"endpoint": bus.endpoint(port),
                                                 "team": team, "security": security}))
    return d


def test_the_latest_local_runs_credential_is_found_and_said(tmp_path):
    from launcher.latest_run import credential, find

    old = fake_run(tmp_path, "run-1", 7447, "aid")
    time.sleep(0.02)
    new = fake_run(tmp_path, "run-2", 7447, "aid")
    fake_run(tmp_path, "run-3", 7448, "other")
    fake_run(tmp_path, "run-4", 7447, "open", insecure=True)
    assert find("tcp/127.0.0.1:7447", None, "spy", tmp_path) == (
        new / "security" / "spy.json", new)
    assert find("tcp/127.0.0.1:7447", "aid", "operator", tmp_path)[1] == new
    assert find("tcp/127.0.0.1:7448", "aid", "spy", tmp_path) is None  # another team
    assert find("tcp/127.0.0.1:7447", "open", "spy", tmp_path) is None  # an open run
    assert find("tcp/10.0.0.2:7447", None, "spy", tmp_path) is None  # not this host
    assert old.exists()
    said = []
    given = tmp_path / "mine.json"
    assert credential("tcp/127.0.0.1:7447", None, "spy", given, said.append) == given
    assert said == []  # one given is used as it is


def test_spy_beside_a_secured_router_finds_its_credential(tmp_path):
    """`aid spy` with no --credentials, on the port of the latest run under ./runs: it logs
    in as that run's read-only spy and says which run; the router lets it in."""
    port = bus.free_port()
    run = fake_run(tmp_path / "runs", "run-1", port, "sp")
    router = bus.open_router(port, security=run / "security")
    try:
        r = subprocess.run([sys.executable, "-m", "launcher.cli", "spy", "--connect",
                            bus.endpoint(port), "--team", "sp", "--duration", "1", "--json"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=60,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
    finally:
        router.close()
    assert r.returncode == 0, r.stderr
    assert "run-1/security/spy.json (spy) of the latest run" in r.stderr, r.stderr


def test_training_credentials_need_a_router_to_log_in_to(tmp_path):
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "train", "dppo", "--init",
                        str(ROOT / "checkpoints" / "aid-fast"), "--out", str(tmp_path / "t"),
                        "--credentials", str(tmp_path / "trainer.json")], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--credentials" in r.stderr, r.stderr


def test_a_lost_intent_is_asked_for_again_and_recovered():
    """A peer holds agent 0's batch 0 but lost its intent 0: it asks agent 0's history
    queryable (as a stalled wait does) and the answer, the payload as first sent, passes
    the door like any message."""
    import numpy as np

    from belief_service.transport.stream import TeamStream

    port = bus.free_port()
    router = bus.open_router(port)
    sender = bus.open_client(bus.endpoint(port))
    hearer = bus.open_client(bus.endpoint(port))
    intent = ip.encode(ip.Intent(agent=0, episode="e1", mean=(0.5, 0.5), cov=np.eye(2) * 0.01,
                                 waypoints=np.full((1, 2), 0.5), distance=0.0, stamp=1.0,
                                 seq=0))
    asked = []

    def history(query):
        asked.append(bus.parse_history_request(bus.payload_bytes(query)))
        query.reply(query.key_expr, intent)

    q = sender.declare_queryable(ip.keys.history("lost", 0), history)
    s = TeamStream(ip.RejectCounter(), me=1)
    try:
        s.offer_control(ip.encode(ip.Control(action="start", episode="e1", seed=0, agents=2,
                                             scenario=Scenario(agents=2).model_dump())))
        s.offer(ip.keys.measurements("lost", 0), ip.encode(ip.MeasurementBatch(
            agent=0, seq=0, episode="e1", points=np.zeros((0, 2)), values=np.zeros(0),
            distance=0.1)))
        s.pump()
        assert s.missing() == [(0, "intent", 0)]
        time.sleep(0.3)
        bus.ask_again(hearer, "lost", s, s.counters)
        deadline = time.monotonic() + 5
        while s.peers[0].intent_seq < 0 and time.monotonic() < deadline:
            s.pump()
            time.sleep(0.02)
        assert asked == [("intent", 0)] and s.peers[0].intent_seq == 0
        assert s.missing() == [(0, "measurements", 1)]  # next: its batch 1
        assert s.counters.snapshot()["asked.intent"] == 1
    finally:
        q.undeclare()
        for session in (hearer, sender, router):
            session.close()


def test_a_query_flood_is_limited_at_the_router(monkeypatch):
    """The router passes a link's queries on agent i's world measurement key and its
    history key at most once per 1 / bus.QUERY_HZ, so a flood of them cannot take the
    world's or a peer's CPU; queries paced as an honest asker paces them all arrive, and
    other keys are not limited. At 20 a second here: a Python client sends only some 500
    queries a second, under the 1,000 of the default."""
    monkeypatch.setattr(bus, "QUERY_HZ", 20.0)
    port = bus.free_port()
    router = bus.open_router(port)
    answerer = bus.open_client(bus.endpoint(port))
    asker = bus.open_client(bus.endpoint(port))
    keys = [ip.keys.world_measure("q", 1), ip.keys.history("q", 2), ip.keys.stats("q", 3)]
    reached = {k: 0 for k in keys}
    lock = threading.Lock()

    def on_query(query):
        with lock:
            reached[str(query.key_expr)] += 1
        query.reply(query.key_expr, b"ok")

    queryables = [answerer.declare_queryable(k, on_query) for k in keys]
    try:
        time.sleep(0.5)  # the queryables are known at the router
        sent, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < 1.0:  # flat out on every key
            for k in keys:
                asker.get(k, lambda reply: None, timeout=1.0)
            sent += 1
        flood_s = time.monotonic() - t0
        time.sleep(1.0)
        limit = flood_s * bus.QUERY_HZ + 5
        assert sent > 3 * limit  # the flood outran the limit
        with lock:
            flooded = dict(reached)
        assert flooded[keys[0]] <= limit and flooded[keys[1]] <= limit, (flooded, limit)
        assert flooded[keys[2]] == sent  # a key with no rule: every query
        for k in keys:
            reached[k] = 0
        for _ in range(10):  # an honest asker: one query, its answer, the next
            for k in keys[:2]:
                list(asker.get(k, timeout=2.0))
            time.sleep(1.5 / bus.QUERY_HZ)
        assert reached[keys[0]] == reached[keys[1]] == 10
    finally:
        for q in queryables:
            q.undeclare()
        for session in (asker, answerer, router):
            session.close()
