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
    batches, asked = [], []
    s, c = make(on_batch=lambda j, p, m, at: batches.append((j, m.seq, at)))
    s.ask = lambda *what: asked.append(what)
    s.offer_control(start())
    s.pump()
    for seq, d in ((0, 0.2), (3, 0.8), (1, 0.4), (0, 0.2)):  # 1, 2 lost; 1 late; 0 again
        s.offer(key(0, "measurements"), batch(0, seq, d))
    s.offer(key(0, "measurements"), batch(0, 10**9, 1.0))  # forged: far ahead
    s.offer(key(0, "measurements"), batch(0, 2 + st.SEQ_AHEAD + 1, 1.0))
    s.offer(key(0, "measurements"), batch(0, 4, 0.1))  # behind its own distance
    s.offer(key(0, "measurements"), batch(0, 4, 3.5))  # past the budget
    s.offer(key(0, "measurements"), msgpack.packb(  # 2**64 - 1: the codec's own int limit
        {"v": 1, "type": "MeasurementBatch", "body": {"agent": 0, "seq": 2**64 - 1}}))
    s.pump()
    snap = c.snapshot()
    # 3 is held for 1 and 2, each asked for again at once; 1 came late and was taken.
    assert batches == [(0, 0, 0.0), (0, 1, 0.2)] and list(s.peers[0].held) == [3]
    assert asked == [(0, "measurements", 1), (0, "measurements", 2)]
    assert s.missing()[:2] == [(0, "intent", 1), (0, "measurements", 2)]
    assert snap.get("gaps", 0) == 0 and snap["duplicates"] == 1 and snap["held"] == 1
    assert snap["rejected.seq_ahead"] == 3
    assert snap["rejected.distance_backwards"] == 1 and snap["rejected.beyond_budget"] == 1
    s.tick(time.monotonic() + st.HOLD_S / 2)  # asked again, still waiting
    assert asked[-1] == (0, "measurements", 2) and len(asked) == 3 and len(batches) == 2
    s.tick(time.monotonic() + st.HOLD_S + 1)  # 2 never came: given up, 3 taken, counted
    snap = c.snapshot()
    assert batches[-1] == (0, 3, 0.4) and snap["gaps"] == 1 and snap["gave_up.timeout"] == 1
    p = s.peers[0]
    assert (p.batches, p.distance, p.held) == (4, 0.8, {})
    # The real next batch still goes in: the forged ones poisoned nothing.
    s.offer(key(0, "measurements"), batch(0, 4, 1.0))
    s.pump()
    assert s.peers[0].batches == 5 and batches[-1] == (0, 4, 0.8)
    ip.encode(ip.Stats(agent=1, counters=c.snapshot()))  # always encodable


def test_a_batch_after_its_successor_is_taken_in_order_and_the_buffer_is_bounded():
    batches = []
    s, c = make(on_batch=lambda j, p, m, at: batches.append((m.seq, at)))
    s.offer_control(start())
    for seq in (2, 1, 0):  # the reverse of the order sent
        s.offer(key(0, "measurements"), batch(0, seq, 0.1 * (seq + 1)))
    s.pump()
    assert batches == [(0, 0.0), (1, 0.1), (2, 0.2)]
    assert c.get("gaps") == 0 and c.get("held.applied") == 2 and not s._holding
    # More ahead than HOLD_MAX while 3 is missing: given up on 3, never more held.
    for seq in range(4, 5 + st.HOLD_MAX):
        s.offer(key(0, "measurements"), batch(0, seq, 0.2 * (seq + 1)))
        s.pump()
        assert len(s.peers[0].held) <= st.HOLD_MAX
    assert c.get("gave_up.full") == 1 and c.get("gaps") == 1
    assert [q for q, _ in batches] == [0, 1, 2, *range(4, 5 + st.HOLD_MAX)]
    assert batches[3] == (4, 0.30000000000000004)  # where the last batch taken ended


def test_a_held_batch_waits_for_no_dead_peer():
    dead = set()
    batches = []
    s, c = make(died=lambda j: j in dead,
                on_batch=lambda j, p, m, at: batches.append(m.seq))
    s.offer_control(start())
    s.offer(key(0, "measurements"), batch(0, 1, 0.2))
    s.pump()
    s.tick()
    assert batches == [] and s.peers[0].held
    dead.add(0)  # its token went away: its history will never answer
    s.tick()
    assert batches == [1] and c.get("gave_up.dead") == 1 and c.get("gaps") == 1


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


def test_junk_ahead_takes_no_place_among_the_held_batches():
    """Ahead of the next batch, one with points is checked against the world's receipt
    before it is held (an insider's junk never fills the buffer); one without points is
    checked once it is in order, against the count the batches before it brought."""
    from belief_service.transport.signing import Signer

    signer, batches = Signer(), []
    s, c = make(on_batch=lambda j, p, m, at: batches.append(m.seq))
    s.offer_control(ip.encode(ip.Control(action="start", episode=EP, seed=0, agents=3,
                                         scenario=SC.model_dump(),
                                         world_key=signer.public_hex)))
    pts, vals = np.array([[0.1, 0.1], [0.1, 0.2]]), np.array([0.3, 0.4])

    def signed(seq, points, values, distance, before):
        return ip.encode(ip.MeasurementBatch(
            agent=0, seq=seq, episode=EP, points=points, values=values, distance=distance,
            signature=signer.sign(EP, 0, points, values, before=before)))

    def batch_at(seq, points, values, distance, signature=b""):
        return ip.encode(ip.MeasurementBatch(agent=0, seq=seq, episode=EP, points=points,
                                             values=values, distance=distance,
                                             signature=signature))

    s.offer(key(0, "measurements"), signed(0, pts[:1], vals[:1], 0.1, 0))
    made_up = signer.sign(EP, 0, pts[1:], vals[1:], before=1)  # of other values
    s.offer(key(0, "measurements"), batch_at(2, pts[1:], vals[1:] + 1, 0.25, made_up))
    s.offer(key(0, "measurements"), batch_at(2, pts[1:], vals[1:], 0.25))  # unsigned
    s.offer(key(0, "measurements"), signed(3, pts[:1], vals[:1], 0.3, 0))  # 0's, again
    s.offer(key(0, "measurements"), batch_at(2, np.zeros((0, 2)), np.zeros(0), 0.25))
    s.pump()
    snap = c.snapshot()
    assert snap["rejected.bad_signature"] == 2 and snap["rejected.replayed"] == 1
    assert batches == [0] and list(s.peers[0].held) == [2]
    s.offer(key(0, "measurements"), signed(1, pts[1:], vals[1:], 0.2, 1))
    s.pump()  # 1 taken, then 2 in order: no points, 0.25 within a spacing of 2 measured
    assert batches == [0, 1, 2] and s.measured[0] == 2 and not s.peers[0].held


def test_one_refused_message_marks_its_sender_flooded_and_wakes_the_waiters():
    """A healthy team causes no refusal: one on agent 0's key marks agent 0 flooded (its
    real batches share its link's limit with the flood: bus.ask_ahead), and only agent 0,
    and wakes a waiter at once so that it asks ahead; a wait stalled meanwhile asks after
    0.2 s, not 1 s (bus.ask_after)."""
    import threading

    from belief_service.transport import bus

    s, c = make()
    s.offer_control(start())
    s.pump()
    assert not s.flooding(0) and bus.ask_after(s) == bus.ASK_AGAIN_S
    woke = []

    def wait():
        with s.cv:
            woke.append(s.cv.wait(5.0))
    waiter = threading.Thread(target=wait)
    waiter.start()
    time.sleep(0.2)
    s.offer(key(0, "measurements"), b"\xc1")
    waiter.join()
    assert woke == [True]
    assert s.flooding(0) and not s.flooding(2) and s.flooded == -float("inf")
    assert bus.ask_after(s) == bus.ASK_FLOODED_S



def test_only_a_message_that_may_end_the_wait_wakes_the_worker_at_once():
    """A worker's take waits out its round while only messages that cannot end the owner's
    wait are queued, then returns them all; an urgent one returns at once, with the rest;
    hurry() ends the round when the owner begins waiting for a peer already queued."""
    import threading

    waiting = {2}
    s, _ = make(wakes=lambda kind, sender: sender in waiting)
    s.offer_control(start())
    s.pump()
    inbox = s.inbox

    def take(timeout):
        t0 = time.monotonic()
        items = inbox.take(timeout=timeout)
        return time.monotonic() - t0, sorted(sender for (_, sender), _, _ in items)

    s.offer(key(0, "measurements"), batch(0, 0, 0.2))  # agent 0 is not waited for
    waited, got = take(timeout=0.3)
    assert waited >= 0.25 and got == [0]  # it waited out the round
    s.offer(key(0, "measurements"), batch(0, 1, 0.4))
    s.offer(key(2, "measurements"), batch(2, 0, 0.2))  # agent 2 is
    waited, got = take(timeout=5.0)
    assert waited < 2.0 and got == [0, 2]  # at once, and the queued one with it
    s.offer(key(0, "measurements"), batch(0, 2, 0.6))
    waiting.add(0)  # the owner now waits for agent 0, whose batch was queued before
    threading.Timer(0.05, inbox.hurry, args=(waiting,)).start()
    waited, got = take(timeout=5.0)
    assert waited < 2.0 and got == [0]
    # Without an owner's wait (the monitor's odometry aside, the world) every message is
    # urgent, as before.
    assert st.Inbox(ip.RejectCounter()).urgent is None
    assert make()[0].inbox.urgent is None


def test_a_large_team_beats_more_slowly_and_waits_as_many_beats_for_a_hang():
    """Up to 12 agents: 4 heartbeats a second and hung after 3 s of silence; a larger team
    sends at most 50 a second in all, and its hang verdict waits the same 12 beats."""
    from belief_service.transport.peers import HEARTBEAT_S, hang_s, heartbeat_s

    assert heartbeat_s(3) == heartbeat_s(12) == HEARTBEAT_S == 0.25
    assert hang_s(3) == st.HANG_S == 3.0
    assert heartbeat_s(50) == 1.0 and hang_s(50) == 12.0
    for agents in (2, 13, 20, 50, 64):
        assert agents / heartbeat_s(agents) <= 50.0
        assert hang_s(agents) / heartbeat_s(agents) == pytest.approx(12.0)
    s, _ = make()
    s.offer_control(start(agents=50))
    s.pump()
    t = time.monotonic()
    assert s.hang_s == 12.0
    assert s.gone(0, t + 11.0) is None and s.gone(0, t + 13.0) == "hung"
