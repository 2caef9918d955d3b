"""One agent as a process on the bus (`python -m agent_node`).

The node is thin: its peers' streams (decoding off zenoh's threads, sequence numbers,
control, dead and hung) are belief_service.transport.stream's, shared with the monitor; it keeps the
agent's own belief and its peers' latest intents, and calls the same engine functions as
the in-process simulation (agent_node.core.episode: AgentState, execute_plan, is_done)
with any planner from make_planner. The truth stays in the world process: measurements are queries.

Per decision the agent publishes exactly one MeasurementBatch (possibly empty; `seq` is the
decision index, `distance` the distance travelled *after* the move) carrying its Intent
(same `seq`; `distance` is the decision distance, as in the engine). So a peer that holds
batches 0..k-1 of agent j knows j's state after k decisions exactly, and the decision
distance of batch k is the `distance` of batch k-1 (0 for the first). Odometry is only a
heartbeat and a progress display; it may be dropped.

Event order (docs/DESIGN.md): peer batches wait in a queue and enter the local GP at the
agent's turn, sorted by (decision distance, agent id), in one block (agent_node/core/fusion.py);
the wait is agent_node/turn.py's. With `lockstep` in the control message an agent acts
only when it is the unfinished agent with the least (distance, id) and holds every live
peer's batches and intents up to its turn: this reproduces run_episode exactly.
Free-running, the default order is `sequential`: the same wait, but only up to the
control's order_deadline, after which the agent decides with what it holds (the engine's
sequential assignment without a global clock: an agent plans knowing the plans of the
peers that come before it, and a slow, hung or lost peer costs at most the deadline);
`async`, the old order, only waits while it is ahead of a live peer in distance (agents
that start together then decide together, with the same information).
A peer whose token is gone (dead; a stopped process's lease runs out within 2 s) or, in the
async order, whose odometry stopped for HANG_S (hung) leaves the wait set. Only the async
order follows peers' odometry at all (decoding every peer's heartbeat is O(N^2)).
"""

from __future__ import annotations

import json
import logging
import resource
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

import intent_proto as ip
from agent_node.core.episode import AgentState, execute_plan, is_done
from agent_node.core.fusion import FusionQueue, fuse
from agent_node.core.intent import Intent
from agent_node.core.planner import Observation
from agent_node.planners import make_planner
from agent_node.swap import Swapping
from agent_node.turn import INTENT_TTL_S, DecisionOrder  # noqa: F401  (its public names)
from belief_service.core import atomic
from belief_service.core.field import make_roadmap, new_belief, start_point
from belief_service.core.scenario import Scenario
from belief_service.transport import bus
from belief_service.transport.history import History
from belief_service.transport.inbox import ORDERED_ROUND_S, ROUND_S
from belief_service.transport.stream import TeamStream

log = logging.getLogger("agent")

MEASURE_TIMEOUT_S = 10.0  # give up on a world that does not answer
SEND_KINDS = ("odom", "measurements")  # a decision's intent travels in its batch


class AgentNode(DecisionOrder, Swapping):
    def __init__(self, session, team: str, agent_id: int, planner: str,
                 out: Path | None = None, stop: threading.Event | None = None,
                 episode: str | None = None):
        self.session, self.team, self.id, self.spec = session, team, agent_id, planner
        self.out = out
        self.counters = ip.RejectCounter()
        self.cv = threading.Condition()
        self.stop = stop or threading.Event()
        self.control: ip.Control | None = None
        self.scenario: Scenario | None = None
        # Peers' batches (and our own) wait here until we plan: fused lazily, in one block
        # (one by one for a planner with `exact_belief`: agent_node/core/fusion.py);
        # `belief` is the episode's, touched by this thread only.
        self.queue = FusionQueue()
        self.belief = None
        self.waiting: set[int] | None = None  # the peers _wait_turn waits for, while it does
        self.asked_ahead: dict[int, int] = {}  # peer -> its batch asked for ahead (bus.ask_ahead)
        self.latencies: list[float] = []  # intent publish -> fused here, seconds
        self.odom_state = None  # (position, distance, remaining, done), swapped whole
        self.heartbeats = 0
        self.signature = b""  # the world's signature of the latest measurements
        self.history = History(self.counters)  # what we sent, for a peer that asks again
        self.sent = self.history.sent  # (kind, seq) -> payload
        self.track: dict = {}
        # Built and warmed up (e.g. tracing a U-Net) before the token is declared, so a slow
        # load is paid before the episode, where every follower would wait on it; a control
        # message naming another spec rebuilds it.
        self.planner = make_planner(planner)
        self.planner.warm_up()

        # Every peer's stream: decoded and applied on its own worker, never on zenoh's threads.
        self.stream = TeamStream(self.counters, self.cv, me=agent_id, episode=episode,
                                 died=lambda j: self.alive.died("agent", j),
                                 on_start=self._on_start, on_stop=self._on_stop,
                                 on_batch=self._on_batch, on_intent=self._on_intent,
                                 wakes=self._wakes)
        self.stream.ask = bus.asker(session, team, self.stream, self.counters)
        self.peers = self.stream.peers  # filled in place at the start
        self.pub = {k: bus.publisher(session, ip.keys.agent_key(team, agent_id, k), k)
                    for k in SEND_KINDS}
        self.entities = [
            session.declare_subscriber(ip.keys.control(team), self._on_control_sample),
            session.declare_subscriber(ip.keys.agent_wildcard(team, "measurements"),
                                       self._on_sample),
            session.declare_subscriber(ip.keys.agent_wildcard(team, "intent"), self._on_sample),
            session.declare_queryable(ip.keys.stats(team, agent_id), self._on_stats),
            session.declare_queryable(ip.keys.swap(team, agent_id), self._on_swap),
            session.declare_queryable(ip.keys.history(team, agent_id), self.history.answer),
        ]
        # Peers' odometry matters only to the async order (and the hang test there): every
        # agent decoding every peer's heartbeat costs O(N^2), which starved 50 agents on
        # 2 cores; ordered runs drop this subscriber at the start (see _episode).
        self.odom_sub = session.declare_subscriber(ip.keys.agent_wildcard(team, "odom"),
                                                   self._on_sample)
        self.alive = bus.Liveliness(session, team, on_change=self._notify)
        self.stream.start_worker()
        # Declared last: a present token means every subscriber above is in place.
        self.token = session.liveliness().declare_token(ip.keys.alive(team, "agent", agent_id))
        self.heart = threading.Thread(target=self._heartbeat, daemon=True, name="heartbeat")
        self.heart.start()

    # --- callbacks (zenoh threads: queue only) -----------------------------------------------

    def _notify(self) -> None:
        with self.cv:
            self.cv.notify_all()

    def _on_control_sample(self, sample: zenoh.Sample) -> None:
        self.stream.offer_control(sample.payload)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.stream.offer(sample.key_expr, sample.payload)

    # --- the stream's hooks (its worker, holding cv) -----------------------------------------

    def _on_start(self, msg: ip.Control, scenario: Scenario) -> None:
        self.control, self.scenario = msg, scenario
        self.odom_state = (start_point(msg.seed), 0.0, scenario.budget, False)

    def _on_stop(self, _msg: ip.Control) -> None:
        self.stop.set()

    def _on_batch(self, sender: int, _peer, msg: ip.MeasurementBatch, decided_at: float) -> None:
        self.queue.put((decided_at, sender), msg.points, msg.values)

    def _on_intent(self, _sender: int, peer, msg: ip.Intent) -> None:
        peer.intent = Intent(np.array(msg.mean), np.array(msg.cov), np.array(msg.waypoints),
                             msg.distance)
        self.counters.count("fused")
        # Sender's wall clock to ours: a latency only where the clocks agree (one host, or
        # NTP between hosts); kept signed, so that a skew shows instead of reading as 0.
        self.latencies.append(time.time() - msg.stamp)

    def _on_stats(self, query: zenoh.Query) -> None:
        self._count_process()
        reply = ip.Stats(agent=self.id, counters=self.counters.snapshot())
        # Our own key, not the query's: a wildcard query must see one reply per agent.
        query.reply(ip.keys.stats(self.team, self.id), ip.encode(reply))

    def _heartbeat(self) -> None:
        while not self.stop.wait(bus.HEARTBEAT_S if self.control is None else
                                 bus.heartbeat_s(self.control.agents)):
            self._send_odom()

    def _send_odom(self) -> None:
        st, ctl = self.odom_state, self.control
        if st is None or ctl is None:
            return
        position, distance, remaining, done = st
        self.heartbeats += 1
        self._put("odom", ip.Odom(agent=self.id, position=position, distance=distance,
                                  remaining=remaining, done=done, heartbeat=self.heartbeats,
                                  stamp=time.time(), episode=ctl.episode))

    def _put(self, kind: str, msg) -> None:
        data = ip.encode(msg)
        if kind != "odom":
            self.history.put(kind, msg.seq, data)  # first: it answers who asked ahead
        if len(data) > bus.AGENT_WIRE_CAP:  # routers drop it; a peer may ask for it again
            self.counters.count(f"sent_over_cap.{kind}")
            log.warning("%s %d is %d bytes, over the bus's %d for agent messages", kind,
                        getattr(msg, "seq", -1), len(data), bus.AGENT_WIRE_CAP)
        self.pub[kind].put(data)
        self.counters.count(f"sent.{kind}")
        self.counters.count(f"sent_bytes.{kind}", len(data))

    # --- the episode -------------------------------------------------------------------------

    def measure(self, points: np.ndarray) -> np.ndarray:
        """Ask the world for the field at points; retries until MEASURE_TIMEOUT_S."""
        req = ip.encode(ip.MeasureRequest(agent=self.id, points=points))
        deadline = time.monotonic() + MEASURE_TIMEOUT_S
        while not self.stop.is_set():
            for reply in self.session.get(ip.keys.world_measure(self.team, self.id),
                                          payload=req, timeout=2.0):
                if reply.ok is None:
                    continue  # e.g. the world has not seen the control message yet
                msg = ip.safe_decode(reply.ok.payload.to_bytes(), ip.MeasureReply,
                                     self.counters)
                if msg is not None and len(msg.values) == len(points):
                    self.signature = msg.signature  # goes out with the move's batch
                    return np.array(msg.values)
            if time.monotonic() > deadline:
                raise RuntimeError("the world did not answer a measurement request")
            time.sleep(0.05)
        raise InterruptedError("stopped while measuring")

    def run(self) -> int:
        """Wait for the start, play the episode, then linger (serving stats) until stop."""
        with self.cv:
            while self.control is None and not self.stop.is_set():
                self.cv.wait(0.2)
        if self.stop.is_set():
            return 0
        try:
            self._episode()
        except InterruptedError:
            return 0
        while not self.stop.wait(0.2):  # a timeout keeps signal handlers responsive
            pass
        return 0

    def _episode(self) -> None:
        ctl, sc = self.control, self.scenario
        self._count_process("cpu_ms.startup")  # what the process cost before the episode
        spec = ctl.planners.get(self.id, self.spec)
        if spec != self.spec:
            self.planner, self.spec = make_planner(spec), spec
            self.planner.warm_up()
        if not self._async() and self.odom_sub is not None:
            self.odom_sub.undeclare()
            self.odom_sub = None
        # What can end an ordered run's wait wakes the stream at once; the rest can wait.
        self.stream.round_s = ROUND_S if self._async() else ORDERED_ROUND_S
        planner = self.planner
        planner.reset(sc, ctl.seed, self.id)
        start = start_point(ctl.seed)
        state = AgentState(start.copy(), path=[start.tolist()])
        roadmap = make_roadmap(sc, ctl.seed) if planner.needs_roadmap else None
        belief = self.belief = new_belief(sc)  # grown in place: an update copies nothing
        self.track = {"agent": self.id, "planner": spec, "episode": ctl.episode,
                      "seed": ctl.seed, "decisions": [], "intents": [], "path": state.path,
                      "done": False}
        log.info("episode %s seed %d planner %s lockstep %s", ctl.episode, ctl.seed, spec,
                 ctl.lockstep)
        seq = 0
        while not self.stop.is_set():
            c0 = time.thread_time_ns()
            with self.cv:
                waited, missed = self._wait_turn(state.distance)
                if self.stop.is_set():
                    break
                batches = self.queue.take()  # in the global event order (distance, id)
                peers = self._peer_intents()
            c1 = time.thread_time_ns()
            t0 = time.perf_counter()
            fuse(belief, batches, self.counters, one_by_one=self._one_by_one())
            gp_update = time.perf_counter() - t0
            c2 = time.thread_time_ns()
            self.counters.count("fuse.batches", len(batches))
            obs = Observation(position=state.position.copy(), remaining=sc.budget - state.distance,
                              distance=state.distance, residual=state.residual, belief=belief,
                              roadmap=roadmap, peers=peers)
            t0 = time.perf_counter()
            plan = planner.plan(obs)
            seconds = time.perf_counter() - t0
            c3 = time.thread_time_ns()
            self.signature = b""
            meas, values, walked, rest = execute_plan(sc, self.measure, state, plan)
            c4, t4 = time.thread_time_ns(), time.perf_counter()
            done = is_done(sc, state, walked)
            it = plan.intent
            self.track["decisions"].append({"agent": self.id, "distance": obs.distance,
                                            "seconds": seconds, "wait_s": waited,
                                            "order_missed": missed,
                                            "version": plan.info.get("version", planner.version),
                                            "timings": {**plan.info.get("timings", {}),
                                                        "gp_update": gp_update}})
            self.track["intents"].append({"agent": self.id, "distance": obs.distance,
                                          "mean": it.mean.tolist(), "cov": it.cov.tolist(),
                                          "waypoints": plan.path.tolist()})
            self.track["done"] = done
            self._write_track()  # first, so that whoever sees our batch can read it
            intent = ip.Intent(agent=self.id, episode=ctl.episode, mean=it.mean, cov=it.cov,
                               waypoints=np.zeros((0, 2)) if done else rest,
                               distance=it.distance, stamp=time.time(), seq=seq)
            # One message a decision: the batch carries the intent, so each peer wakes and
            # decodes once for it. The intent alone is kept for a peer that asks for it.
            self.history.put("intent", seq, ip.encode(intent))
            self._put("measurements", ip.MeasurementBatch(
                agent=self.id, seq=seq, episode=ctl.episode, points=meas, values=values,
                distance=state.distance, signature=self.signature, intent=intent))
            with self.cv:  # our own batch joins the queue: it is applied in order too
                self.queue.put((obs.distance, self.id), meas, values)
            self.odom_state = (state.position.copy(), state.distance,
                               max(sc.budget - state.distance, 0.0), done)
            self._send_odom()
            self.counters.count("decisions")
            c5 = time.thread_time_ns()
            for name, ns in (("wait", c1 - c0), ("fuse", c2 - c1), ("plan", c3 - c2),
                             ("move", c4 - c3), ("publish", c5 - c4)):
                self.counters.count(f"cpu_us.{name}", ns // 1000)
            self.counters.count("wall_us.wait", int(waited * 1e6))
            self.counters.count("wall_us.move", int((t4 - t0 - seconds) * 1e6))
            self.counters.count("wall_us.publish", int((time.perf_counter() - t4) * 1e6))
            seq += 1
            if done:
                log.info("done at distance %.3f after %d decisions", state.distance, seq)
                break

    def _count_process(self, cpu: str = "cpu_ms.process") -> None:
        """The process's CPU milliseconds so far (as `cpu`) and its peak resident memory,
        as counters (set, not added: a counter only grows, and these do too)."""
        ru = resource.getrusage(resource.RUSAGE_SELF)
        for name, value in ((cpu, int((ru.ru_utime + ru.ru_stime) * 1e3)),
                            ("rss_peak_kb", peak_rss_kb())):
            self.counters.count(name, max(0, value - self.counters.get(name)))

    def _write_track(self) -> None:
        """This agent's part of the record (planning times, planned and executed paths),
        which the bus does not carry; the monitor merges it when it can read it."""
        if self.out is None:
            return
        self.track["fusion_latency_s"] = list(self.latencies)
        self.track["counters"] = self.counters.snapshot()
        path = self.out / f"agent-{self.id}.json"
        atomic.write_text(path, json.dumps(self.track, default=float))

    def close(self) -> None:
        self.stop.set()
        self.heart.join(timeout=1.0)
        self.stream.close()
        self._write_track()
        self.token.undeclare()
        self.alive.undeclare()
        for e in self.entities + ([self.odom_sub] if self.odom_sub is not None else []):
            e.undeclare()
        self.history.close()
        for p in self.pub.values():
            p.undeclare()


def peak_rss_kb() -> int:
    """This process's peak resident memory (VmHWM) in KiB. Not ru_maxrss: that survives
    exec, so a spawned child reports its launcher's size until it outgrows it."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
