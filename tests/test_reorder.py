"""A batch lost while its successor arrives, on a real router: the receivers (an agent node
and the monitor, each on its own zenoh session) hold the successor, ask the sender's history
queryable for the missing one at once, and take both in order; if it never comes (the
history lacks it, or the sender died) they go on without it after a bounded time, counted
as a gap, and never hang. Quick: real sessions in one process, no episode played."""

from __future__ import annotations

import time

import numpy as np

import intent_proto as ip
from belief_service.core.scenario import Scenario
from belief_service.transport import bus
from belief_service.transport.history import History
from belief_service.transport.reorder import HOLD_S


def batch(team: str, seq: int) -> bytes:
    return ip.encode(ip.MeasurementBatch(agent=0, seq=seq, episode="e1",
                                         points=np.full((1, 2), 0.1 * (seq + 1)),
                                         values=np.full(1, float(seq)),
                                         distance=0.1 * (seq + 1)))


class Team:
    """A router; agent 0 as a bare session that puts batches and answers its history
    queryable from `history`; agent 1 (a real AgentNode, not playing) and the monitor as
    the receivers, each on its own session."""

    def __init__(self, team: str, history: dict[int, bytes] | History):
        from agent_node.node import AgentNode
        from belief_service.monitor import Monitor

        self.team, self.asked = team, []
        port = bus.free_port()
        self.router = bus.open_router(port)
        self.sessions = [bus.open_client(bus.endpoint(port)) for _ in range(3)]
        self.sender = self.sessions[0]

        def answer(query):
            want = bus.parse_history_request(bus.payload_bytes(query))
            self.asked.append(want)
            data = history.get(want[1]) if want and want[0] == "measurements" else None
            if data is None:
                query.reply_err(b"not sent")
            else:
                query.reply(query.key_expr, data)

        if isinstance(history, History):  # an agent node's own
            answer = history.answer  # noqa: F811
        self.history = self.sender.declare_queryable(ip.keys.history(team, 0), answer)
        self.token = self.sender.liveliness().declare_token(ip.keys.alive(team, "agent", 0))
        self.node = AgentNode(self.sessions[1], team, 1, "greedy")
        self.monitor = Monitor(self.sessions[2], team, None)
        time.sleep(0.5)  # the subscriptions have reached the router
        self.sender.put(ip.keys.control(team), ip.encode(ip.Control(
            action="start", episode="e1", seed=0, agents=2,
            scenario=Scenario(agents=2).model_dump())))
        time.sleep(0.3)

    def put(self, seq: int) -> None:
        self.sender.put(ip.keys.measurements(self.team, 0), batch(self.team, seq))
        time.sleep(0.005)  # a router keeps one a millisecond of an agent's key a link

    def streams(self):
        return (self.node.stream, self.monitor.stream)

    def wait(self, done, timeout: float) -> float:
        t0 = time.monotonic()
        while not all(done(s) for s in self.streams()) and time.monotonic() - t0 < timeout:
            time.sleep(0.02)
        return time.monotonic() - t0

    def close(self) -> None:
        self.node.close()
        self.monitor.close()
        for e in (self.history, self.token):
            try:
                e.undeclare()
            except Exception:  # already gone with its session
                pass
        for s in (*self.sessions, self.router):
            s.close()


def decided(team: Team) -> dict[str, list]:
    """(decision distance, seq) of agent 0's batches as each receiver took them."""
    with team.node.cv:
        node = [(round(k[0], 6), round(p[0][0] / 0.1) - 1) for k, p, _ in team.node.queue._items]
    with team.monitor.cv:
        monitor = sorted([(round(d, 6), s) for _, s, d in team.monitor.applied] +
                         [(round(k[0], 6), s) for k, s, *_ in team.monitor.heap])
    return {"node": node, "monitor": monitor}


def test_a_batch_delivered_after_its_successor_is_fused_in_order():
    team = Team("late", {1: batch("late", 1)})
    try:
        for seq in (0, 2):  # 1 is lost on the way; the sender's history still has it
            team.put(seq)
        waited = team.wait(lambda s: s.peers[0].batches == 3, 10.0)
        got = decided(team)
        counts = [s.counters.snapshot() for s in team.streams()]
    finally:
        team.close()
    assert waited < 10.0
    order = [(0.0, 0), (0.1, 1), (0.2, 2)]  # each at the distance its predecessor ended
    assert got == {"node": order, "monitor": order}, got
    assert team.asked == [("measurements", 1)] * 2  # each receiver asked once, at once
    for c in counts:
        assert c.get("gaps", 0) == 0 and c["held"] == 1 and c["held.applied"] == 1, c
        assert c["asked.measurements"] == 1 and not c.get("rejected", 0)


def test_a_batch_that_never_comes_does_not_hang_the_receiver():
    """The history lacks batch 1: asked at once and every second, then given up on after
    HOLD_S; batch 2 is taken and the loss counted."""
    team = Team("never", {})
    try:
        team.put(0)
        team.put(2)
        waited = team.wait(lambda s: s.peers[0].batches == 3, HOLD_S + 10)
        got = decided(team)
        counts = [s.counters.snapshot() for s in team.streams()]
        with team.monitor.cv:
            outcome = team.monitor.outcome(None)
    finally:
        team.close()
    assert HOLD_S - 1 < waited < HOLD_S + 10, waited
    # The record says so: it is not the engine's (before, it called itself complete).
    assert "1 batches never reached the monitor (asked again, never came)" in outcome
    order = [(0.0, 0), (0.1, 2)]  # as a gap always was: where the last batch taken ended
    assert got == {"node": order, "monitor": order}, got
    for c in counts:
        assert c["gaps"] == 1 and c["gave_up.timeout"] == 1 and c["asked.measurements"] >= 2, c
    assert set(team.asked) == {("measurements", 1)}


def test_a_held_batch_waits_for_no_dead_sender():
    """Batch 1 is missing and the sender dies (its token goes away): the receivers give up
    on it at once, not after HOLD_S."""
    team = Team("dead", {})
    try:
        team.put(0)
        team.put(2)
        team.wait(lambda s: 0 in s._holding, 5.0)
        team.token.undeclare()
        waited = team.wait(lambda s: s.peers[0].batches == 3, HOLD_S + 10)
        counts = [s.counters.snapshot() for s in team.streams()]
    finally:
        team.close()
    for c in counts:
        assert c["gaps"] == 1 and c["gave_up.dead"] == 1, (waited, c)


def test_a_batch_asked_for_before_it_is_sent_comes_when_it_is():
    """An agent node's history (belief_service/transport/history.py): each receiver asks
    for batch 0 before agent 0 has sent it (bus.ask_ahead, while agent 0 floods its own
    link); agent 0 sends it 0.3 s later, and it is lost on the way (never put): the
    waiting queries bring it. A query for a batch further ahead is refused at once."""
    history = History(ip.RejectCounter())
    team = Team("ahead", history)
    try:
        for s, session in zip(team.streams(), team.sessions[1:], strict=True):  # its own
            bus.ask_for(session, "ahead", s, s.counters, 0, "measurements", 0)
        time.sleep(0.01)  # the router passes a link one query a millisecond on a key
        refused = list(team.sessions[1].get(ip.keys.history("ahead", 0),
                                            payload=b"measurements:1", timeout=2.0))
        time.sleep(0.3)
        assert all(s.peers[0].batches == 0 for s in team.streams())
        history.put("measurements", 0, batch("ahead", 0))  # sent, and lost on the way
        waited = team.wait(lambda s: s.peers[0].batches == 1, 5.0)
        counts = history.counters.snapshot()
    finally:
        team.close()
        history.close()
    assert waited < 1.0, waited  # at once, not at the asker's 2 s timeout
    assert [r.ok for r in refused] == [None] and refused[0].err is not None
    assert counts["parked.measurements"] == 2 and counts["resent.measurements"] == 2, counts
