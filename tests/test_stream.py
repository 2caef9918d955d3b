"""The peer-stream type shared by the agent node, the monitor and the world, without a
router: payloads go in as a zenoh callback would hand them over, `pump` runs the worker."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

import intent_proto as ip
from belief_service.core.scenario import Scenario
from belief_service.transport import stream as st

EP = "e1"
SC = Scenario(agents=3, budget=3.0)


def start(episode=EP, seed=0, action="start", agents=3):
    return ip.encode(ip.Control(action=action, episode=episode, seed=seed, agents=agents,
                                scenario=SC.model_dump()))


def batch(agent, seq, distance, episode=EP):
    return ip.encode(ip.MeasurementBatch(agent=agent, seq=seq, episode=episode,
                                         points=np.full((2, 2), 0.5), values=np.zeros(2),
                                         distance=distance))


def intent(agent, seq, distance=0.0, episode=EP):
    return ip.encode(ip.Intent(agent=agent, episode=episode, mean=(0.5, 0.5),
                               cov=np.eye(2) * 0.01, waypoints=np.zeros((0, 2)),
                               distance=distance, stamp=time.time(), seq=seq))


def odom(agent, distance=0.0, episode=EP):
    return ip.encode(ip.Odom(agent=agent, position=(0.5, 0.5), distance=distance,
                             remaining=3.0 - distance, done=False, heartbeat=1,
                             stamp=time.time(), episode=episode))


def key(agent, kind):
    return ip.keys.agent_key("t", agent, kind)


def make(me=1, episode=None, **hooks):
    counters = ip.RejectCounter()
    return st.TeamStream(counters, me=me, episode=episode, **hooks), counters


def test_sequence_numbers_gaps_duplicates_and_forged_seq():
    batches = []
    s, c = make(on_batch=lambda j, p, m, at: batches.append((j, m.seq, at)))
    s.offer_control(start())
    s.pump()
    for seq, d in ((0, 0.2), (3, 0.8), (1, 0.4), (0, 0.2)):  # 1, 2 lost; 1 late; 0 again
        s.offer(key(0, "measurements"), batch(0, seq, d))
    s.offer(key(0, "measurements"), batch(0, 10**9, 1.0))  # forged: far ahead
    s.offer(key(0, "measurements"), batch(0, 4 + st.SEQ_AHEAD + 1, 1.0))
    s.offer(key(0, "measurements"), batch(0, 4, 0.1))  # behind its own distance
    s.offer(key(0, "measurements"), batch(0, 4, 3.5))  # past the budget
    s.offer(key(0, "measurements"), msgpack.packb(  # 2**64 - 1: the codec's own int limit
        {"v": 1, "type": "MeasurementBatch", "body": {"agent": 0, "seq": 2**64 - 1}}))
    s.pump()
    snap = c.snapshot()
    assert batches == [(0, 0, 0.0), (0, 3, 0.2)]
    assert snap["gaps"] == 2 and snap["duplicates"] == 2
    assert snap["rejected.seq_ahead"] == 3
    assert snap["rejected.distance_backwards"] == 1 and snap["rejected.beyond_budget"] == 1
    p = s.peers[0]
    assert (p.batches, p.distance) == (4, 0.8)
    # The real next batch still goes in: the forged ones poisoned nothing.
    s.offer(key(0, "measurements"), batch(0, 4, 1.0))
    s.pump()
    assert s.peers[0].batches == 5 and batches[-1] == (0, 4, 0.8)
    ip.encode(ip.Stats(agent=1, counters=c.snapshot()))  # always encodable


def test_intents_screened_before_validation():
    s, c = make()
    s.offer_control(start())
    s.pump()
    s.offer(key(0, "intent"), intent(0, 0))
    s.offer(key(0, "intent"), intent(0, 0))  # repeat
    s.offer(key(0, "intent"), intent(0, 2**63 - 1))  # forged
    s.offer(key(0, "intent"), intent(0, 1, episode="other"))
    s.offer(key(2, "intent"), intent(0, 1))  # agent 0's message on agent 2's key
    s.offer(key(7, "intent"), intent(7, 1))  # no such agent
    s.offer(key(1, "intent"), intent(1, 0))  # our own echo: not a peer message
    s.pump()
    snap = c.snapshot()
    assert s.peers[0].intent_seq == 0 and snap["duplicates"] == 1
    assert snap["rejected.seq_ahead"] == 1 and snap["rejected.wrong_agent"] == 1
    assert snap["rejected.unknown_agent"] == 1 and snap["ignored.other_episode"] == 1
    # Refused on the envelope's fields: only the control and the two good ones validated.
    assert snap["decoded"] == 3


def test_control_gate_start_once_stop_only_by_its_episode():
    started, stopped = [], []
    s, c = make(on_start=lambda m, sc: started.append(m.seed), on_stop=stopped.append)
    s.offer_control(start(episode="intruder", action="stop"))  # before the start: stray
    s.offer_control(start(seed=0))
    s.offer_control(start(seed=1))  # a second start: the world once switched seeds on it
    s.offer_control(start(episode="other", seed=1))
    s.offer_control(start(episode="other", action="stop"))
    s.pump()
    snap = c.snapshot()
    assert started == [0] and not stopped and not s.stopped
    assert snap["rejected.second_start"] == 2 and snap["rejected.stray_stop"] == 2
    s.offer_control(start(action="stop"))
    s.pump()
    assert s.stopped and len(stopped) == 1


def test_a_spawned_process_takes_only_its_own_episode():
    s, c = make(episode=EP)
    s.offer(key(0, "measurements"), batch(0, 0, 0.2, episode="other"))  # before the start
    s.offer(key(0, "measurements"), batch(0, 0, 0.2))
    s.offer_control(start(episode="other"))
    s.pump()
    assert s.control is None and c.get("rejected.foreign_start") == 1
    assert len(s.early) == 1 and c.get("ignored.other_episode") == 1
    s.offer_control(start(action="stop", episode="other"))
    s.offer_control(start())
    s.pump()
    assert s.control.episode == EP and s.peers[0].batches == 1 and not s.early
    assert c.get("rejected.stray_stop") == 1


def test_oversize_refused_before_it_is_queued():
    s, c = make()
    s.offer(key(0, "intent"), b"\0" * (50 << 20))
    s.offer_control(b"\0" * (ip.SMALL_CAP + 1))
    assert s.inbox.waiting() == 0 and c.get("rejected.oversize") == 2


def test_queues_are_bounded_heartbeats_keep_the_newest(monkeypatch):
    monkeypatch.setitem(st.QUEUE_LIMIT, "odom", 3)
    monkeypatch.setitem(st.QUEUE_LIMIT, "intent", 3)
    s, c = make()
    s.offer_control(start())
    s.pump()
    for i in range(5):
        s.offer(key(0, "odom"), odom(0, distance=0.1 * i))
        s.offer(key(2, "intent"), intent(2, i))
    assert c.get("dropped.odom") == 2 and c.get("dropped.intent") == 2
    s.pump()
    assert s.peers[0].odom_distance == pytest.approx(0.4)  # the newest heartbeat survived
    assert s.peers[2].intent_seq == 2  # the first three intents, in order


def test_a_flood_on_one_key_does_not_starve_another():
    s, c = make()
    s.offer_control(start())
    s.pump()
    junk = intent(0, 1, episode="other")
    for _ in range(3000):
        s.offer(key(0, "intent"), junk)
    s.offer(key(2, "measurements"), batch(2, 0, 0.2))
    s.handle(s.inbox.take())  # one round of the worker
    assert s.peers[2].batches == 1  # served in the first round, behind 16 junk at most
    s.pump()
    assert c.get("ignored.other_episode") == 3000


def test_a_flood_on_a_real_key_does_not_push_out_its_real_messages(monkeypatch):
    """Forged intents on agent 0's own key, far more than its queue holds: they are
    refused at the door, never queued, and agent 0's real intent still gets in."""
    monkeypatch.setitem(st.QUEUE_LIMIT, "intent", 64)
    s, c = make()
    s.offer_control(start())
    s.pump()
    forged = intent(0, 2**63 - 1)
    for _ in range(5000):
        s.offer(key(0, "intent"), forged)
    s.offer(key(0, "intent"), intent(0, 0))
    assert s.inbox.length(("intent", 0)) == 1
    s.pump()
    assert s.peers[0].intent_seq == 0
    assert c.get("rejected.seq_ahead") == 5000 and c.get("dropped.intent") == 0


def test_hung_is_judged_on_arrivals_not_on_the_backlog():
    s, c = make()
    s.offer_control(start())
    s.pump()
    t = time.monotonic()
    later = t + st.HANG_S + 1
    assert s.gone(0, later) == "hung"
    s.offer(key(0, "odom"), odom(0), arrived=later - 0.5)  # arrived, not yet worked off
    assert s.gone(0, later) is None
    s.pump()
    assert s.gone(0, later) is None and s.peers[0].last_odom == later - 0.5
    assert s.gone(0, later + st.HANG_S + 1) == "hung"
    died = make(me=None)[0]
    died._died = lambda j: j == 2
    died.offer_control(start())
    died.pump()
    assert died.mark_gone(t) == [(2, "dead")] and died.peers[2].dead


def test_early_messages_are_bounded(monkeypatch):
    monkeypatch.setattr(st, "EARLY_LIMIT", 5)
    s, c = make()
    for _ in range(8):
        s.offer(key(0, "odom"), odom(0, distance=0.0))
        s.pump()
    assert len(s.early) == 5 and c.get("dropped.early") == 3


def test_counters_saturate_and_stay_encodable():
    c = ip.RejectCounter()
    c.count("gaps", 2**63 - 1)
    c.count("gaps", 10)
    assert c.get("gaps") == 2**63 - 1
    ip.encode(ip.Stats(agent=0, counters=c.snapshot()))
    with pytest.raises(ValueError):
        c.count("gaps", -1)


def test_the_shared_stream_has_no_zenoh():
    import subprocess
    import sys

    code = "import sys, belief_service.transport.stream; assert 'zenoh' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_a_flood_delays_the_hung_verdict_never_fakes_it(monkeypatch):
    """While we screen a flood at the door, a peer's odometry waits behind it (or the
    router drops it for us): silence then is no evidence, so nobody is hung for it."""
    monkeypatch.setitem(st.QUEUE_LIMIT, "intent", 8)
    s, c = make()
    s.offer_control(start())
    s.pump()
    t = time.monotonic()
    for _ in range(100):
        s.offer(key(0, "intent"), intent(0, 1, episode="other"))
    flooded = s.flooded
    assert flooded >= t
    assert s.gone(2, flooded + st.HANG_S - 0.1) is None  # odometry of 2 silent meanwhile
    assert s.gone(2, flooded + st.HANG_S + 0.1) == "hung"


def test_many_refusals_are_a_flood_too():
    """Junk that is refused fast never backs a queue up, but it still crowds the link:
    FLOOD_REFUSALS of it within a second count as a flood; a few do not."""
    s, c = make()
    s.offer_control(start())
    s.pump()
    for _ in range(st.FLOOD_REFUSALS - 1):
        s.offer(key(0, "measurements"), b"\xc1")
    s.pump()
    assert s.flooded == -float("inf") and c.get("rejected.not_msgpack") == st.FLOOD_REFUSALS - 1
    s.offer(key(0, "measurements"), b"\xc1")
    s.pump()
    assert s.gone(2, s.flooded + st.HANG_S - 0.1) is None
