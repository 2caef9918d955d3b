"""Identities and access control on the bus: every attack against
the default configuration, with real processes, on loopback, free ports.

One secure lockstep run carries most cases (each is tried once every process is up, before
the start): the episode must still equal the engine exactly, so nothing forged got in.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from test_bus import ROOT, engine_record

import intent_proto as ip
from belief_service.transport import auth, bus

pytestmark = pytest.mark.slow

# A client in its own process: log in with a credential file (or none), put PAYLOAD (hex)
# on each KEY, then ask QUERY; prints one JSON line {connected, replies} or the error. ZID:
# the session id (default: the credential's own).
CLIENT = r"""
import json, sys, time
from belief_service.transport import bus
endpoint, cred, puts, query = sys.argv[1], sys.argv[2] or None, json.loads(sys.argv[3]), sys.argv[4]
try:
    s = bus.open_client(endpoint, cred, zid=sys.argv[5] or None)
except bus.BusError as e:
    print(json.dumps({"connected": False, "error": str(e)})); sys.exit(0)
for key, payload in puts:  # hex, or zeros:N for a payload too large for a command line
    n = payload.partition("zeros:")[2]
    s.put(key, bytes(int(n)) if n else bytes.fromhex(payload))
    time.sleep(0.01)  # under the router's per-link rate of a key (bus.AGENT_HZ)
replies = []
if query:
    for r in s.get(query, timeout=2.0):
        replies.append("ok" if r.ok is not None else "err")
time.sleep(0.3)  # let the puts leave before the session closes
s.close()
print(json.dumps({"connected": True, "replies": replies}))
"""


def client(endpoint: str, cred, puts=(), query: str = "", zid: str = "") -> dict:
    r = subprocess.run([sys.executable, "-c", CLIENT, endpoint, str(cred or ""),
                        json.dumps([(k, p if isinstance(p, str) else p.hex())
                                    for k, p in puts]), query, zid], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


class Listener:
    """A session that hears everything under a key expression (as the read-only spy)."""

    def __init__(self, endpoint: str, cred, keyexpr: str):
        self.session = bus.open_client(endpoint, cred)
        self.got: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()
        self.sub = self.session.declare_subscriber(keyexpr, self._on)

    def _on(self, sample) -> None:
        with self.lock:
            self.got.append((str(sample.key_expr), bus.payload_bytes(sample)))

    def wait_for(self, key: str, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while not any(k == key for k, _ in self.keys()):
            assert time.monotonic() < deadline, f"{key} never arrived"
            time.sleep(0.02)

    def keys(self):
        with self.lock:
            return list(self.got)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def test_every_attack_fails_against_the_default_configuration(tmp_path):
    from rich.console import Console

    from belief_service.core.scenario import Scenario
    from launcher.run import RunConfig, run

    team, seed, budget = f"sec{bus.free_port()}", 0, 0.6
    cfg = RunConfig(scenario=Scenario(agents=3, budget=budget),
                    planners={i: "rigtree" for i in range(3)}, seed=seed, lockstep=True,
                    out=tmp_path / "run", port=0, team=team, timeout=300, live=False)
    seen: dict = {}

    def before_start(t):
        sec, ep = t.security, t.endpoint
        seen["security"] = sec
        # No credential, a wrong password, a credential others may read: no connection.
        seen["anonymous"] = client(ep, None)
        wrong = tmp_path / "wrong.json"
        data = json.loads((sec / "agent-1.json").read_text())
        auth._write_secret(wrong, json.dumps({**data, "password": data["password"] + "x"}))
        seen["wrong"] = client(ep, wrong)
        loose = tmp_path / "loose.json"
        loose.write_text((sec / "agent-1.json").read_text())
        os.chmod(loose, 0o644)
        seen["loose"] = client(ep, loose)
        # Agent 1's identity, in a second session (a session id of its own: one with agent
        # 1's is refused while agent 1 is connected), forges agent 0's intent (seq 1000:
        # once it made every peer drop agent 0's real ones), agent 0's measurement, a stop
        # and a score; then one put on its own key, which a second session may not make
        # either (the credential puts from agent 1's session only: test_a_credential_...).
        # The spy hears all of aid/<team>/**.
        spy = Listener(ep, sec / "spy.json", f"aid/{team}/**")
        try:
            time.sleep(0.5)  # the subscription has reached the router
            forged = [
                (ip.keys.intent(team, 0), ip.encode(ip.Intent(
                    agent=0, seq=1000, episode=t.episode, mean=np.array([0.5, 0.5]),
                    cov=np.eye(2) * 0.01, waypoints=np.full((1, 2), 0.5), distance=0.0,
                    stamp=time.time()))),
                (ip.keys.measurements(team, 0), ip.encode(ip.MeasurementBatch(
                    agent=0, seq=0, episode=t.episode, points=np.full((1, 2), 0.5),
                    values=np.ones(1), distance=0.1))),
                (ip.keys.control(team), ip.encode(ip.Control(
                    action="stop", episode=t.episode, seed=seed,
                    scenario=cfg.scenario.model_dump(), agents=3))),
                (ip.keys.score(team), b"forged score"),
            ]
            # Its own intent key too: an agent puts its intent inside its batch.
            forged.append((ip.keys.intent(team, 1), b"own intent key"))
            marker = (ip.keys.odom(team, 1), b"marker")
            seen["refused"] = client(ep, sec / "agent-1.json", [marker])
            seen["forger"] = client(ep, sec / "agent-1.json", [*forged, marker], zid="b0b")
            time.sleep(1.0)  # what got through has arrived (none: the positive case is below)
            seen["heard"] = [k for k, p in spy.keys() if p in {f[1] for f in forged}]
            seen["marker"] = [k for k, p in spy.keys() if p == b"marker"]
        finally:
            spy.close()
        # The truth: an agent is answered on its own key (an error: no episode yet), the
        # spy is not; agent 0's credential cannot ask on agent 2's key.
        measure = ip.keys.world_measure(team, 2)
        seen["truth_other"] = client(ep, sec / "agent-0.json", query=measure, zid="b0b")
        seen["truth_agent"] = client(ep, sec / "agent-2.json", query=measure, zid="b0b")
        seen["truth_spy"] = client(ep, sec / "spy.json", query=measure)
        seen["truth_operator"] = client(ep, sec / "operator.json", query=measure)
        # aid swap: without the operator credential nobody answers; with it the agent does
        # (and refuses a checkpoint that is not there, keeping its planner).
        swap = [sys.executable, "-m", "launcher.cli", "swap", "--connect", ep, "--team", team,
                "--agent", "0", "--checkpoint", str(tmp_path / "nothing"), "--timeout", "3"]
        seen["swap_none"] = subprocess.run(swap, cwd=ROOT, capture_output=True, text=True,
                                           timeout=120)
        seen["swap_spy"] = subprocess.run([*swap, "--credentials", str(sec / "spy.json")],
                                          cwd=ROOT, capture_output=True, text=True,
                                          timeout=120)
        seen["swap_op"] = subprocess.run([*swap, "--credentials", str(sec / "operator.json")],
                                         cwd=ROOT, capture_output=True, text=True, timeout=120)

    summary = run(cfg, console=Console(quiet=True), before_start=before_start)
    sec = seen["security"]
    assert sec == tmp_path / "run" / "security"
    for name in ("users.txt", "agent-0.json", "spy.json", "operator.json", "world.json"):
        assert (sec / name).stat().st_mode & 0o777 == 0o600, name
    for case in ("anonymous", "wrong", "loose"):
        assert seen[case]["connected"] is False, (case, seen[case])
    assert "readable by others" in seen["loose"]["error"]
    assert seen["refused"]["connected"] is False  # agent 1's session id is taken
    assert seen["forger"]["connected"]
    assert seen["marker"] == []  # not even its own key, from a second session
    assert seen["heard"] == []  # none of the forgeries reached anyone
    assert seen["truth_agent"]["replies"] == []  # agent 2's key, not agent 2's session
    assert seen["truth_other"]["replies"] == []
    assert seen["truth_spy"]["replies"] == [] and seen["truth_operator"]["replies"] == []
    assert seen["swap_none"].returncode == 2 and "--credentials" in seen["swap_none"].stderr
    assert seen["swap_spy"].returncode == 1 and "did not answer" in seen["swap_spy"].stderr
    assert seen["swap_op"].returncode == 1 and "refused" in seen["swap_op"].stdout, \
        seen["swap_op"]
    # The episode itself is the engine's, and no agent saw anything to reject.
    record = json.loads((tmp_path / "run" / "record.jsonl").read_text().splitlines()[0])
    engine = engine_record(seed, 3, budget)
    assert record["final_trace"] == engine["final_trace"]
    assert record["complete"] and summary["complete"]
    stats = json.loads((tmp_path / "run" / "stats.json").read_text())
    for i in ("0", "1", "2"):  # nothing reached an agent to reject
        bad = {k: v for k, v in stats[i].items() if k.startswith("rejected.")}
        assert bad == {}, (i, bad)
        assert stats[i].get("gaps", 0) == 0 and stats[i].get("duplicates", 0) == 0
    assert stats["0"]["swaps.refused"] == 1  # the operator's request, and only it


def test_a_credential_puts_from_its_own_session_only(tmp_path):
    """Agent 1's credential names its session id (one per agent and per security
    directory), and the router lets it put, declare and ask only from that session: its
    own session puts on its key; a second session of the same
    credential is refused while the first is connected, and with an id of its own it may
    hear but its 20 puts reach no one, and its asks of agent 0's history get no answer.
    Its own session still cannot put on agent 0's key."""
    sec = auth.make(tmp_path / "sec", team="z", agents=2)
    creds = [json.loads((sec / f"agent-{i}.json").read_text()) for i in range(2)]
    assert creds[0]["zid"] != creds[1]["zid"] and "zid" not in json.loads(
        (sec / "spy.json").read_text())
    say = next(x for x in json.loads((sec / "acl.json").read_text())["subjects"]
               if x["id"] == "agent-1.say.who")
    assert say == {"id": "agent-1.say.who", "usernames": ["agent-1"],
                   "zids": [creds[1]["zid"]]}
    port = bus.free_port()
    ep = bus.endpoint(port)
    router = bus.open_router(port, security=sec)
    spy = Listener(ep, sec / "spy.json", "aid/z/**")
    own = bus.open_client(ep, sec / "agent-1.json")
    agent0 = bus.open_client(ep, sec / "agent-0.json")
    history0 = ip.keys.history("z", 0)
    queryable = agent0.declare_queryable(history0, lambda q: q.reply(q.key_expr, b"h"))
    try:
        assert str(own.info.zid()) == creds[1]["zid"]
        time.sleep(0.5)  # the subscription has reached the router
        odom1, odom0 = ip.keys.odom("z", 1), ip.keys.odom("z", 0)
        second = client(ep, sec / "agent-1.json", [(odom1, b"second")])
        other = client(ep, sec / "agent-1.json", [(odom1, b"other")] * 20 +
                       [(odom0, b"other")], query=history0, zid="b0b")
        asked = [r.ok is not None for r in own.get(history0, timeout=2.0)]
        for _ in range(3):
            own.put(odom0, b"own")
            time.sleep(0.01)
        own.put(odom1, b"own")
        spy.wait_for(odom1)
        time.sleep(0.5)
    finally:
        queryable.undeclare()
        agent0.close()
        own.close()
        spy.close()
        router.close()
    assert second["connected"] is False
    assert other["connected"] and other["replies"] == []
    assert asked == [True]
    assert [(k, p) for k, p in spy.keys()] == [(odom1, b"own")]


def test_a_worker_cannot_put_on_another_workers_rollout_key(tmp_path):
    sec = auth.make(tmp_path / "sec", run="r1", workers=2)
    port = bus.free_port()
    router = bus.open_router(port, security=sec)
    heard: list[str] = []
    sub = router.declare_subscriber(ip.keys.rollout_wildcard("r1"),
                                    lambda s: heard.append(str(s.key_expr)))
    try:
        own, other = ip.keys.rollout("r1", auth.worker_name(0)), ip.keys.rollout("r1", "w1-g0")
        policy = ip.keys.policy("r1")
        r = client(bus.endpoint(port), sec / "worker-0.json",
                   [(other, b"x"), (policy, b"x"), (ip.keys.ack("r1", "w1-g0"), b"x"),
                    (own, b"x")])
        assert r["connected"]
        deadline = time.monotonic() + 10
        while own not in heard:
            assert time.monotonic() < deadline, heard
            time.sleep(0.02)
        assert heard == [own]
    finally:
        sub.undeclare()
        router.close()


def test_insecure_is_loud_and_joining_needs_the_security_directory(tmp_path):
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "run", "--connect",
                        "tcp/127.0.0.1:1", "--budget", "0.6", "--out", str(tmp_path / "r")],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--security" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "run", "--insecure", "--port",
                        "auto", "--agents", "2", "--budget", "0.3", "--out",
                        str(tmp_path / "open")], cwd=ROOT, capture_output=True, text=True,
                       timeout=180)
    assert r.returncode == 0, r.stderr
    assert "WARNING: --insecure" in r.stdout
    assert not (tmp_path / "open" / "security").exists()
    assert json.loads((tmp_path / "open" / "scenario.json").read_text())["security"] == \
        "insecure"


def test_a_security_directory_refuses_what_it_was_not_made_for(tmp_path):
    sec = auth.make(tmp_path / "sec", team="a", agents=2)
    with pytest.raises(auth.AuthError, match="readable by others"):
        os.chmod(sec / "agent-0.json", 0o640)
        auth.load_credential(sec / "agent-0.json")
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "run", "--security", str(sec),
                        "--team", "b", "--port", "auto", "--budget", "0.3", "--out",
                        str(tmp_path / "r")], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "--security" in r.stderr and "'a'" in r.stderr, r.stderr
    assert not (tmp_path / "r" / "logs").exists()
    with pytest.raises(auth.AuthError, match="a team, a training run"):
        auth.make(tmp_path / "none")


def test_tls_between_routers_needs_the_run_ca(tmp_path):
    """Two routers of one run join over mutual TLS; a router with another run's certificate
    (a stranger) cannot join, and the policy still holds across the link."""
    sec = auth.make(tmp_path / "sec", team="m", agents=3, hosts=["127.0.0.1"])
    other = auth.make(tmp_path / "other", team="m", agents=3, hosts=["127.0.0.1"])
    pa, pb, pt = bus.free_port(), bus.free_port(), bus.free_port()
    tls = f"tls/127.0.0.1:{pt}"
    a = bus.open_router(pa, security=sec, listen=[tls])
    b = bus.open_router(pb, security=sec, connect=[tls])
    stranger = bus.open_router(bus.free_port(), security=other, connect=[tls])
    try:
        deadline = time.monotonic() + 10
        while len(list(a.info.routers_zid())) < 1:
            assert time.monotonic() < deadline, "the routers never joined"
            time.sleep(0.05)
        time.sleep(1.0)  # the stranger had as long
        assert list(a.info.routers_zid()) == [b.info.zid()]
        assert list(stranger.info.routers_zid()) == []
        spy = Listener(bus.endpoint(pa), sec / "spy.json", "aid/m/**")
        try:
            time.sleep(0.5)
            own = ip.keys.odom("m", 2)
            r = client(bus.endpoint(pb), sec / "agent-2.json",
                       [(ip.keys.odom("m", 0), b"forged"), (own, b"own")])
            assert r["connected"]
            spy.wait_for(own)
            assert [k for k, _ in spy.keys()] == [own]
        finally:
            spy.close()
    finally:
        for s in (stranger, b, a):
            s.close()


def test_an_oversize_payload_is_dropped_by_the_router_before_delivery(tmp_path):
    """Zenoh's own cap (transport/link/rx/max_message_size): a 5 MB put never
    reaches a subscriber (it used to be delivered to all, then refused by the codec), and
    the next small one still does."""
    sec = auth.make(tmp_path / "sec", team="big", agents=2)
    port = bus.free_port()
    router = bus.open_router(port, security=sec)
    try:
        spy = Listener(bus.endpoint(port), sec / "spy.json", "aid/big/**")
        try:
            time.sleep(0.5)
            key = ip.keys.measurements("big", 0)
            r = client(bus.endpoint(port), sec / "agent-0.json",
                       [(key, "zeros:5000000"), (key, b"after")])
            assert r["connected"]
            spy.wait_for(key)
            assert [p for _, p in spy.keys()] == [b"after"]
        finally:
            spy.close()
    finally:
        router.close()


def test_the_world_answers_off_zenohs_thread_and_refuses_a_flood(monkeypatch):
    """The world's queryable only queues; its worker decodes and measures. A
    flood of 1,500 large requests at once is answered, the overflow at once with "busy"
    (counted as dropped.measure), the rest refused (3,500 points: beyond any walk), and a
    request after the flood is answered with values. The router's query limit is lifted
    here (it passes one a millisecond a link: tests/test_open_bus.py), as on a tls/ link
    from another machine's router, which it does not limit."""
    from belief_service.core.field import start_point
    from belief_service.core.scenario import Scenario
    from belief_service.world import MEASURE_QUEUE, World

    monkeypatch.setattr(bus, "QUERY_HZ", 1e9)
    port = bus.free_port()
    router = bus.open_router(port)  # an open bus: the world's own defences alone
    client = bus.open_client(bus.endpoint(port))
    world = World(router, "wf")
    try:
        router.put(ip.keys.control("wf"), ip.encode(ip.Control(
            action="start", episode="e1", seed=0, agents=2,
            scenario=Scenario(agents=2).model_dump())))
        deadline = time.monotonic() + 10
        while world.env is None:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        big = ip.encode(ip.MeasureRequest(agent=0, points=np.random.default_rng(0).random(
            (3500, 2))))
        pending = [client.get(ip.keys.world_measure("wf", 0), payload=big, timeout=60)
                   for _ in range(1500)]
        refused = busy = 0
        for handler in pending:
            for r in handler:
                assert r.ok is None
                text = r.err.payload.to_bytes()
                busy += text.startswith(b"busy")
                refused += text.startswith(b"refused")
        assert refused + busy == 1500 and busy > 0, (refused, busy)
        counts = world.counters.snapshot()
        assert counts["dropped.measure"] == busy
        assert counts["rejected.beyond_budget"] + counts.get("rejected.rate_limited", 0) \
            == refused and counts["rejected.beyond_budget"] >= MEASURE_QUEUE // 2
        near = start_point(0)[None] + 0.05
        one = ip.encode(ip.MeasureRequest(agent=1, points=near))
        replies = list(client.get(ip.keys.world_measure("wf", 1), payload=one, timeout=10))
        assert len(replies) == 1 and replies[0].ok is not None
        values = ip.decode(replies[0].ok.payload.to_bytes(), ip.MeasureReply).values
        assert np.allclose(values, world.env.measure(near))
    finally:
        world.close()
        client.close()
        router.close()
