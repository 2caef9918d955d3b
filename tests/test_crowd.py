"""A crowd of peers: an agent's work grows with what it does, not with what it hears.

An agent that is not deciding only queues its peers' measurements; once it is next (one
peer alone blocks it) and at its turn they enter its belief in a block update each
(agent_node/core/fusion.py), which must equal the belief fused message by message (to
float rounding: only the triangular solves group differently), or, for a planner with
`exact_belief` (a diffusion planner), one by one: the engine's belief bit for bit.
Real zenoh sessions on loopback, a real agent node, a real planner.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import intent_proto as ip
from agent_node.core.fusion import BOUND_POINTS, FusionQueue, fuse
from belief_service.core.field import new_belief
from belief_service.core.scenario import Scenario
from belief_service.transport import bus


def batches(seed: int, count: int, agents: int):
    """(key, points, values) of `count` batches of 2 points from `agents` peers."""
    rng = np.random.default_rng(seed)
    return [((0.1 * (k // agents), k % agents), rng.uniform(0, 1, (2, 2)), rng.normal(size=2))
            for k in range(count)]


def assert_same_belief(a, b):
    """The same posterior to float rounding. Hundreds of random points in the unit square
    make K(X, X) ill-conditioned (cond ~2e8 here), which scales the mean's rounding to
    ~1e-8; the variance and the factor stay within 1e-12."""
    np.testing.assert_array_equal(a.X, b.X)
    np.testing.assert_array_equal(a.y, b.y)
    np.testing.assert_allclose(a.grid_mean, b.grid_mean, rtol=0, atol=1e-7)
    np.testing.assert_allclose(a.grid_var, b.grid_var, rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.L, b.L, rtol=0, atol=1e-10)


def test_one_block_update_equals_message_by_message_fusion():
    sc = Scenario(agents=20)
    items = batches(0, 300, 19)
    one_by_one, queued = new_belief(sc), new_belief(sc)
    for _, points, values in sorted(items, key=lambda b: b[0]):
        one_by_one.add(points, values)
    q = FusionQueue()
    for item in reversed(items):  # arrival order is not the event order
        q.put(*item)
    counters = ip.RejectCounter()
    assert fuse(queued, q.take(), counters) == 600 and len(q) == 0 and q.points == 0
    assert counters.get("gp.adds") == 1
    assert_same_belief(queued, one_by_one)


def test_a_first_batch_of_one_point_is_fused_alone_as_the_engine_does():
    """A GP's grid rows are column-major after a first update of one point, row-major after
    one of more; the block must not lay them out otherwise than the engine's belief."""
    sc = Scenario(agents=20)
    items = batches(2, 40, 19)
    items[0] = (items[0][0], items[0][1][:1], items[0][2][:1])
    one_by_one, queued = new_belief(sc), new_belief(sc)
    for _, points, values in items:
        one_by_one.add(points, values)
    counters = ip.RejectCounter()
    assert fuse(queued, items, counters) == 79 and counters.get("gp.adds") == 2
    assert queued.Vg.strides == one_by_one.Vg.strides and queued.Vg.flags.f_contiguous
    assert_same_belief(queued, one_by_one)


def test_a_queue_gives_only_what_comes_before_the_frontier():
    q = FusionQueue()
    for item in batches(1, 40, 4):
        q.put(*item)
    early = q.take(before=(0.5, 2))
    assert [b[0] for b in early] == sorted(b[0] for b in early)
    assert all(b[0] < (0.5, 2) for b in early) and len(early) == 22
    assert all(b[0] >= (0.5, 2) for b in q.take()) and len(q) == 0


def test_one_by_one_fusion_is_the_engine_belief_bit_for_bit():
    """What the agent of a planner with `exact_belief` does: each batch its own update, in
    event order."""
    sc = Scenario(agents=20)
    items = batches(3, 120, 19)
    engine, agent = new_belief(sc), new_belief(sc)
    for _, points, values in items:
        engine.add(points, values)
    counters = ip.RejectCounter()
    assert fuse(agent, items[:70], counters, one_by_one=True) == 140
    assert fuse(agent, items[70:], counters, one_by_one=True) == 100
    assert counters.get("gp.adds") == 120
    for name in ("L", "Vg", "w", "grid_mean", "grid_var"):
        a, b = getattr(agent, name), getattr(engine, name)
        assert np.array_equal(a, b) and a.strides == b.strides, name


@pytest.fixture(params=["greedy", "aid-onestep"])
def crowd(request):
    """A router, a client that plays the peers and the world, and agent 21 of 22 with a
    lattice planner (it fuses in blocks) or a diffusion one (`exact_belief`: one by one)."""
    from agent_node.node import AgentNode

    port = bus.free_port()
    router = bus.open_router(port)
    client = bus.open_client(bus.endpoint(port))
    team, me = "crowd", 21
    node = AgentNode(router, team, me, request.param)
    world = client.declare_queryable(ip.keys.world_measure(team, me), lambda q: q.reply(
        q.key_expr, ip.encode(ip.MeasureReply(values=np.zeros(
            len(ip.decode(bus.payload_bytes(q), ip.MeasureRequest).points))))))
    runner = threading.Thread(target=node.run, daemon=True)
    try:
        yield team, node, client, runner
    finally:
        node.stop.set()
        runner.join(timeout=5)
        node.close()
        world.undeclare()
        client.close()
        router.close()


def wait_for(check, timeout=20.0):
    deadline = time.monotonic() + timeout
    while not check():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_an_agent_does_no_gp_work_for_1000_peer_messages_until_it_is_next(crowd):
    team, node, client, runner = crowd
    sc = Scenario(agents=22, budget=3.0)
    time.sleep(0.5)
    client.declare_publisher(ip.keys.control(team)).put(ip.encode(ip.Control(
        action="start", episode="e", seed=3, agents=22, scenario=sc.model_dump(),
        lockstep=True)))
    planned = []  # the belief and GP work at its first decision (it goes on deciding after)
    real_plan = node.planner.plan

    def plan(obs):
        if not planned:
            planned.append((node.counters.get("gp.adds"), obs.belief.copy()))
        return real_plan(obs)

    node.planner.plan = plan
    runner.start()
    pubs = {(j, k): client.declare_publisher(ip.keys.agent_key(team, j, k),
                                             congestion_control=bus.BLOCK)
            for j in range(1, 22) for k in ("measurements", "intent")}
    # Peers 1-20 each decide 25 times and say so (500 batches of one point, 500 intents:
    # under BOUND_POINTS, past which a waiting agent fuses what can no longer be preceded);
    # agent 0 says nothing, so agent 21 (at distance 0, after agent 0) keeps waiting.
    rng = np.random.default_rng(7)
    sent = []
    for seq in range(25):
        for j in range(1, 21):
            points, values = rng.uniform(0, 1, (1, 2)), rng.normal(size=1)
            sent.append(((0.1 * seq, j), points, values))
            pubs[(j, "measurements")].put(ip.encode(ip.MeasurementBatch(
                agent=j, seq=seq, episode="e", points=points, values=values,
                distance=0.1 * (seq + 1))))
            pubs[(j, "intent")].put(ip.encode(ip.Intent(
                agent=j, episode="e", mean=(0.5, 0.5), cov=np.eye(2) * 0.01,
                waypoints=np.full((1, 2), 0.5), distance=0.1 * seq, stamp=time.time(),
                seq=seq)))
        time.sleep(0.03)  # the router keeps one message a millisecond of an agent's key
    wait_for(lambda: node.counters.get("decoded.Intent") == 500)
    assert node.counters.get("decoded.MeasurementBatch") == 500
    time.sleep(0.3)
    assert node.counters.get("decisions") == 0
    assert node.counters.get("gp.adds") == 0 and node.counters.get("gp.points") == 0
    assert node.queue.points == 500 and len(node.queue) == 500 and 500 < BOUND_POINTS

    # Agent 0 moves (its batch; its intent still to come): agent 21 is next, one peer alone
    # blocks it, so it fuses ahead what nothing can precede any more (agent 0's batch and
    # the peers' first ones, keyed before its own (0, 21)), and waits. In blocks: agent 0's
    # batch of one point alone, as the engine's first update (the belief's layout follows
    # it), then the rest in one block; one by one: 21 updates.
    exact = node.planner.exact_belief
    zero = client.declare_publisher(ip.keys.measurements(team, 0))
    zero.put(ip.encode(ip.MeasurementBatch(agent=0, seq=0, episode="e",
                                           points=np.full((1, 2), 0.05), values=np.ones(1),
                                           distance=0.1)))
    sent.append(((0.0, 0), np.full((1, 2), 0.05), np.ones(1)))
    ahead = 21 if exact else 2
    wait_for(lambda: node.counters.get("gp.adds") == ahead)
    time.sleep(0.3)
    assert node.counters.get("gp.points") == 21 and node.counters.get("decisions") == 0
    assert node.counters.get("gp.adds") == ahead
    # Its intent: agent 21 decides, fusing the rest at its turn: one more block, or an
    # update a batch.
    client.declare_publisher(ip.keys.intent(team, 0)).put(ip.encode(ip.Intent(
        agent=0, episode="e", mean=(0.1, 0.1), cov=np.eye(2) * 0.01,
        waypoints=np.full((1, 2), 0.1), distance=0.0, stamp=time.time(), seq=0)))
    wait_for(lambda: node.counters.get("decisions") >= 1)
    adds, belief = planned[0]
    assert adds == (501 if exact else 3) and belief.n == 501
    one_by_one = new_belief(sc)
    for _, points, values in sorted(sent, key=lambda b: b[0]):
        one_by_one.add(points, values)
    assert_same_belief(belief, one_by_one)
    if exact:  # the engine's arithmetic: the same bits
        assert np.array_equal(belief.Vg, one_by_one.Vg)
        assert np.array_equal(belief.grid_var, one_by_one.grid_var)
    # Its decision went out as one message, the batch carrying the intent; the intent
    # alone is kept for a peer that asks for it again.
    sent_batch = ip.decode(node.sent[("measurements", 0)], ip.MeasurementBatch)
    alone = ip.decode(node.sent[("intent", 0)], ip.Intent)
    assert sent_batch.intent == alone and alone.seq == 0 and alone.agent == 21
    assert node.counters.get("sent.measurements") == 1 and not node.counters.get("sent.intent")


def test_a_batch_carries_its_intent_and_is_taken_or_refused_with_it():
    from belief_service.transport.stream import TeamStream

    sc, taken = Scenario(agents=3, budget=3.0), []
    counters = ip.RejectCounter()
    s = TeamStream(counters, me=1, on_batch=lambda j, p, m, at: taken.append(("batch", m.seq)),
                   on_intent=lambda j, p, m: taken.append(("intent", m.seq)))
    s.offer_control(ip.encode(ip.Control(action="start", episode="e", seed=0, agents=3,
                                          scenario=sc.model_dump())))

    def decision(seq, distance, intent_seq=None):
        it = ip.Intent(agent=0, episode="e", mean=(0.5, 0.5), cov=np.eye(2) * 0.01,
                       waypoints=np.full((1, 2), 0.5), distance=0.1 * seq, stamp=time.time(),
                       seq=seq if intent_seq is None else intent_seq)
        body = {"agent": 0, "seq": seq, "episode": "e", "points": np.full((1, 2), 0.5),
                "values": np.zeros(1), "distance": distance, "intent": it}
        if intent_seq is None:
            return ip.encode(ip.MeasurementBatch(**body))
        return ip.encode(ip.MeasurementBatch.model_construct(**body))  # forged: no checks

    key = ip.keys.measurements("t", 0)
    s.offer(key, decision(0, 0.1))
    s.offer(key, decision(1, 0.2, intent_seq=5))  # an intent of another decision: invalid
    s.offer(key, decision(1, 9.0))  # past the budget: refused, its intent with it
    s.offer(key, decision(1, 0.2))
    s.pump()
    assert taken == [("batch", 0), ("intent", 0), ("batch", 1), ("intent", 1)]
    assert counters.get("decoded.MeasurementBatch") == 3 and not counters.get("decoded.Intent")
    assert counters.get("rejected.invalid") == 1 and counters.get("rejected.beyond_budget") == 1
    assert (s.peers[0].batches, s.peers[0].intent_seq) == (2, 1)


def test_a_team_too_large_for_the_machine_is_refused_with_the_reason():
    from launcher import capacity

    team = ["greedy"] * 50
    assert capacity.check(team, cores=2, free_mb=64_000, fd_limit=20_000) == []
    with pytest.raises(capacity.TeamTooLarge, match="open files.*ulimit -n"):
        capacity.check(team, cores=2, free_mb=64_000, fd_limit=256)
    with pytest.raises(capacity.TeamTooLarge, match=r"50 agents \(50 learned\) need about"):
        capacity.check(["aid"] * 50, cores=2, free_mb=4_000, fd_limit=20_000)
    (warning,) = capacity.check(["greedy"] * 80, cores=2, free_mb=64_000, fd_limit=20_000)
    assert "largest team measured is 50" in warning


def test_aid_run_refuses_a_team_over_the_file_limit_at_once(tmp_path):
    """Before anything is spawned: exit 2 naming --agents, not a hang."""
    import resource
    import subprocess
    import sys

    def low_limit():
        resource.setrlimit(resource.RLIMIT_NOFILE, (300, 300))

    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "launcher.cli", "run", "--agents", "60",
                          "--planner", "greedy", "--out", str(tmp_path / "r")],
                         capture_output=True, text=True, timeout=120, preexec_fn=low_limit)
    assert out.returncode == 2, out.stderr
    assert "--agents" in out.stderr and "open files" in out.stderr
    assert not (tmp_path / "r").exists()
    assert time.monotonic() - t0 < 60


def test_the_belief_grown_in_place_is_gp_bit_for_bit():
    """GrowingGP (every belief: the engine's, the monitor's, an agent's) against GP through
    blocks of every size and the reallocation of its buffers: the same factor, grid rows,
    weights, solves and predictions, the grid rows in the same layout (GP's are
    column-major when its first batch had one point, row-major otherwise, and a product's
    bits depend on it)."""
    from belief_service.core.gp import GP, GrowingGP

    for first in (1, 29):
        grown = new_belief(Scenario(agents=20))
        assert type(grown) is GrowingGP
        plain = GP(grown.grid, grown.length_scale, grown.noise_var, grown.prior_var)
        grown.RESERVE = 64  # reallocate often
        rng = np.random.default_rng(4)
        for step in range(40):
            m = first if step == 0 else int(rng.choice([1, 2, int(rng.integers(3, 40))]))
            points, values = rng.uniform(0, 1, (m, 2)), rng.normal(size=m)
            plain.add(points, values)
            grown.add(points, values)
            for name in ("L", "Vg", "w", "X", "y", "grid_mean", "grid_var"):
                np.testing.assert_array_equal(getattr(grown, name), getattr(plain, name))
                if name != "L":
                    assert getattr(grown, name).strides == getattr(plain, name).strides, name
            # L's rows keep the buffer's stride: row-major, solved in place
            assert grown.L.strides == (8 * grown._cap, 8)
            B = np.random.default_rng(step).normal(size=(grown.n, 3))  # rng draws the batches
            np.testing.assert_array_equal(grown._solve_factor(B), plain._solve_factor(B))
            query = rng.uniform(0, 1, (20, 2))
            for a, b in zip(grown.predict(query), plain.predict(query), strict=True):
                np.testing.assert_array_equal(a, b)
        assert grown._cap >= grown.n > 2 * 64  # reallocated twice
        assert grown.Vg.flags.f_contiguous == (first == 1) != grown.Vg.flags.c_contiguous
        copy = grown.copy()  # a plain GP of copies: the live buffers stay the belief's
        assert type(copy) is type(plain) and not np.shares_memory(copy.L, grown.L)
        copy.add(rng.uniform(0, 1, (3, 2)), np.zeros(3))
        np.testing.assert_array_equal(grown.L, plain.L)
