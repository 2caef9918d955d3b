"""The world enforces its physics and signs what it says: a real world process's worker on a
real router (the secured one proves who asks), and a peer stream that fuses only signed
values. Quick: no episode is run."""

from __future__ import annotations

import time

import numpy as np
import pytest

import intent_proto as ip
from belief_service.core.field import start_point
from belief_service.core.scenario import Scenario
from belief_service.reach import BURST, Reach
from belief_service.transport import auth, bus
from belief_service.transport.signing import Signer, Verifier
from belief_service.transport.stream import TeamStream


def started_world(session, team, agents=2, signer=None):
    from belief_service.world import World

    world = World(session, team, signer=signer)
    session.put(ip.keys.control(team), ip.encode(ip.Control(
        action="start", episode="e1", seed=0, agents=agents,
        scenario=Scenario(agents=agents).model_dump(),
        world_key=world.signer.public_hex)))
    deadline = time.monotonic() + 10
    while world.env is None:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    return world


def ask(session, team, key_id, agent, points):
    """('ok', values, signature) or ('err', text, None); None when nobody answered."""
    req = ip.encode(ip.MeasureRequest(agent=agent, points=np.asarray(points, float)))
    for r in session.get(ip.keys.world_measure(team, key_id), payload=req, timeout=5):
        if r.ok is not None:
            msg = ip.decode(r.ok.payload.to_bytes(), ip.MeasureReply)
            return "ok", msg.values, msg.signature
        return "err", r.err.payload.to_bytes().decode(), None
    return None


def walk(n, step=0.1, start=None):
    """n points, each `step` after the previous one, from the start of seed 0."""
    s = start_point(0) if start is None else np.asarray(start)
    direction = np.array([1.0, 0.0]) if s[0] < 0.5 else np.array([-1.0, 0.0])
    return np.clip(s + step * np.arange(1, n + 1)[:, None] * direction * 0.99, 0, 1)


def test_reach_follows_each_walk():
    r = Reach(np.array([0.5, 0.5]), agents=2, spacing=0.1, budget=0.3)
    assert r.most == 4
    assert r.check(0, [[0.5, 0.65]]) == "unreachable"
    assert r.check(2, [[0.5, 0.55]]) == "unknown_agent"
    ok = [[0.5, 0.6], [0.5, 0.7]]
    assert r.check(0, ok) is None
    r.take(0, ok, b"answer")
    assert r.repeated(0, ok) == b"answer" and r.repeated(1, ok) is None
    assert r.check(0, [[0.5, 0.6]]) is None  # back along the walk: reachable
    assert r.check(0, [[0.5, 0.8], [0.5, 0.9], [0.5, 1.0]]) == "beyond_budget"
    assert r.check(1, ok) is None  # agent 1 is still at the start


def test_the_world_answers_only_a_walk_it_could_have_made(monkeypatch):
    team = "phys"
    monkeypatch.setattr(bus, "QUERY_HZ", 1e9)  # the router's query limit lifted
    port = bus.free_port()
    router = bus.open_router(port)  # open: the world's own checks alone
    client = bus.open_client(bus.endpoint(port))
    world = started_world(router, team)
    try:
        path = walk(3)
        assert ask(client, team, 0, 99, path)[:2] == ("err", "refused: wrong_agent")
        assert ask(client, team, 5, 5, path)[:2] == ("err", "refused: unknown_agent")
        assert ask(client, team, 0, 0, [[0.99, 0.99]])[1] == "refused: unreachable"
        kind, values, sig = ask(client, team, 0, 0, path)
        assert kind == "ok" and np.allclose(values, world.env.measure(path))
        assert Verifier(world.signer.public_hex).valid("e1", 0, path, values, sig)
        assert not Verifier(world.signer.public_hex).valid("e1", 1, path, values, sig)
        assert ask(client, team, 0, 0, path)[1].tolist() == values.tolist()  # a repeat
        assert ask(client, team, 1, 1, path[1:])[1] == "refused: unreachable"  # not its walk
        rest = walk(27, start=path[-1])  # 3 + 27 = 30 points: the 3.0 budget's 31 minus 1
        kind, values, sig = ask(client, team, 0, 0, rest)
        assert kind == "ok"  # its receipt says 3 points came before these
        assert Verifier(world.signer.public_hex).before("e1", 0, rest, values, sig) == 3
        assert ask(client, team, 0, 0, walk(2, start=rest[-1]))[1] == "refused: beyond_budget"
        counts = world.counters.snapshot()
        for reason in ("wrong_agent", "unknown_agent", "unreachable", "beyond_budget"):
            assert counts[f"rejected.{reason}"] >= 1, (reason, counts)
        assert counts["measured"] == 30 and counts["measure.repeats"] == 1
        # Past the rate limit, even repeats are refused (and counted) at once.
        req = ip.encode(ip.MeasureRequest(agent=0, points=rest))
        pending = [client.get(ip.keys.world_measure(team, 0), payload=req, timeout=10)
                   for _ in range(2 * int(BURST))]
        errors = [r.err.payload.to_bytes() for h in pending for r in h if r.ok is None]
        assert b"refused: rate_limited" in errors
        assert world.counters.snapshot()["rejected.rate_limited"] >= 1
    finally:
        world.close()
        client.close()
        router.close()


def test_a_credential_asks_only_as_itself(tmp_path):
    """On a secured router agent 0's credential gets no answer on agent 1's key (the
    policy drops the query), nor through a wildcard; on its own key it is answered."""
    team = "physsec"
    sec = auth.make(tmp_path / "sec", team, agents=2)
    port = bus.free_port()
    router = bus.open_router(port, security=sec)
    world_session = bus.open_client(bus.endpoint(port), sec / "world.json")
    launcher = bus.open_client(bus.endpoint(port), sec / "launcher.json")
    agent0 = bus.open_client(bus.endpoint(port), sec / "agent-0.json")
    from belief_service.world import World

    world = World(world_session, team)
    try:
        time.sleep(0.3)
        launcher.put(ip.keys.control(team), ip.encode(ip.Control(
            action="start", episode="e1", seed=0, agents=2,
            scenario=Scenario(agents=2).model_dump(), world_key=world.signer.public_hex)))
        deadline = time.monotonic() + 10
        while world.env is None:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        path = walk(2)
        assert ask(agent0, team, 1, 1, path) is None
        req = ip.encode(ip.MeasureRequest(agent=1, points=path))
        got = [r.ok for r in agent0.get(f"aid/{team}/world/measure/*", payload=req,
                                        timeout=3)]
        assert not any(got)
        # The wildcard query passed the router's limit on key 0 too (bus.QUERY_HZ, a query
        # a millisecond a link and key): an honest asker waits it out, as bus.ask_again does.
        time.sleep(1.5 / bus.QUERY_HZ)
        assert ask(agent0, team, 0, 0, path)[0] == "ok"
        assert world.counters.snapshot()["measured"] == 2
    finally:
        world.close()
        for s in (agent0, launcher, world_session, router):
            s.close()


def stream_with_key(key_hex: str) -> TeamStream:
    s = TeamStream(ip.RejectCounter(), me=1)
    s.offer_control(ip.encode(ip.Control(action="start", episode="e1", seed=0, agents=2,
                                         scenario=Scenario(agents=2).model_dump(),
                                         world_key=key_hex)))
    s.pump()
    return s


@pytest.mark.parametrize("forge", ["value", "point", "unsigned", "other_key"])
def test_a_peer_fuses_only_values_the_world_signed(forge):
    signer = Signer()
    fused = []
    s = stream_with_key(signer.public_hex)
    s._hooks = (*s._hooks[:2], lambda j, p, m, d: fused.append(m.seq), *s._hooks[3:])
    pts, vals = walk(2), np.array([0.3, 0.4])
    sig = signer.sign("e1", 0, pts, vals)
    forged = {"value": dict(values=vals + [0, 1e-9], signature=sig),
              "point": dict(points=pts + 1e-3, signature=sig),
              "unsigned": dict(signature=b""),
              "other_key": dict(signature=Signer().sign("e1", 0, pts, vals))}[forge]
    args = dict(agent=0, seq=0, episode="e1", points=pts, values=vals, distance=0.2)
    s.offer(ip.keys.measurements("t", 0), ip.encode(ip.MeasurementBatch(**{**args, **forged})))
    s.pump()
    assert fused == [] and s.counters.snapshot()["rejected.bad_signature"] == 1
    assert s.peers[0].batches == 0  # the real batch 0 is still awaited
    s.offer(ip.keys.measurements("t", 0), ip.encode(ip.MeasurementBatch(**args, signature=sig)))
    s.pump()
    assert fused == [0]


@pytest.mark.parametrize("lie", ["replayed", "beyond_measured", "behind_measured"])
def test_a_peer_checks_the_claimed_walk_against_the_worlds_count(lie):
    """The world's receipt carries its count of the agent's points before these: a signed
    batch sent again as a new one, or a distance (so a "done") its measured points cannot
    have walked, is refused; the honest next batch then passes."""
    signer = Signer()
    s = stream_with_key(signer.public_hex)
    pts, vals = walk(4), np.array([0.3, 0.4, 0.5, 0.6])
    first = dict(agent=0, episode="e1", points=pts[:2], values=vals[:2],
                 signature=signer.sign("e1", 0, pts[:2], vals[:2], before=0))
    s.offer(ip.keys.measurements("t", 0), ip.encode(ip.MeasurementBatch(
        seq=0, distance=0.2, **first)))
    s.pump()
    assert s.peers[0].batches == 1 and s.measured[0] == 2
    honest = dict(agent=0, episode="e1", points=pts[2:], values=vals[2:],
                  signature=signer.sign("e1", 0, pts[2:], vals[2:], before=2))
    forged = {"replayed": dict(first, distance=0.4),
              # no points, the budget claimed spent: would mark it done everywhere
              "beyond_measured": dict(agent=0, episode="e1", points=np.zeros((0, 2)),
                                      values=np.zeros(0), distance=3.0),
              "behind_measured": dict(honest, distance=0.25)}[lie]
    s.offer(ip.keys.measurements("t", 0), ip.encode(ip.MeasurementBatch(seq=1, **forged)))
    s.pump()
    assert s.counters.snapshot()[f"rejected.{lie}"] == 1
    assert s.peers[0].batches == 1 and not s.peers[0].done and s.measured[0] == 2
    s.offer(ip.keys.measurements("t", 0), ip.encode(ip.MeasurementBatch(
        seq=1, distance=0.4, **honest)))
    s.pump()
    assert s.peers[0].batches == 2 and s.measured[0] == 4 and s.peers[0].distance == 0.4


def test_a_receipt_is_the_same_ed25519_bytes_as_openssl_signs():
    """The world's receipts are standard Ed25519 (deterministic): the seed a key file holds
    signs the same bytes under OpenSSL (`cryptography`, which signed earlier recordings),
    and those verify here; a key file round-trips, and one of the wrong length is refused."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from belief_service.transport.signing import COUNT, signed_bytes

    signer = Signer()
    pts, vals = walk(3), np.array([0.1, 0.2, 0.3])
    openssl = Ed25519PrivateKey.from_private_bytes(bytes(signer.key))
    receipt = COUNT.pack(4) + openssl.sign(signed_bytes("e1", 2, 4, pts, vals))
    assert receipt == signer.sign("e1", 2, pts, vals, before=4)
    verifier = Verifier(signer.public_hex)
    assert verifier.before("e1", 2, pts, vals, receipt) == 4
    assert verifier.before("e1", 1, pts, vals, receipt) is None
    flipped = receipt[:-1] + bytes([receipt[-1] ^ 1])
    assert verifier.before("e1", 2, pts, vals, flipped) is None
    assert verifier.before("e1", 2, pts, vals, receipt[:-1]) is None


def test_a_signing_key_file_round_trips_and_a_bad_one_is_refused(tmp_path):
    signer = Signer()
    path = signer.save(tmp_path / "world.key")
    assert Signer.load(path).public_hex == signer.public_hex
    short = tmp_path / "short.key"
    short.write_text("ab" * 16 + "\n")
    short.chmod(0o600)
    with pytest.raises(ValueError, match="short.key is not a signing key"):
        Signer.load(short)
    path.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        Signer.load(path)
