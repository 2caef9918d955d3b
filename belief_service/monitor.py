"""The monitor process: the team's belief and score, and the episode record.

    python -m belief_service.monitor --team T --connect tcp/127.0.0.1:7447 --out RUN_DIR

It subscribes to every agent's measurement batches, keeps the team GP, publishes the
team's covariance trace on `aid/<team>/score`, and when every agent is done, dead (token
gone) or hung (no odometry for 3 s) writes RUN_DIR/record.jsonl in the docs/DESIGN.md record
format, plus `dead_agents`, `hung_agents`, `complete` and `outcome` (why it is not
complete: every agent must spend its budget or stop as the engine stops it), and exits.
The agents' streams are belief_service.transport.stream's, shared with the agent node.

Batches enter the GP in the global event order (decision distance, agent id), as in
run_episode: a batch is applied only once no unfinished agent can still send one with a
smaller key. Agent j's next batch has exactly the key (distance after its latest batch, j),
because an agent decides where its previous move ended; so the order is exact in
lockstep and in free-running mode alike.

What the bus does not carry (planning times, planned paths, executed paths) is merged from
the agents' track files RUN_DIR/agents/agent-<id>.json when they can be read (same
machine); otherwise those fields come from the bus (see `_record`).
"""

from __future__ import annotations

import argparse
import heapq
import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import intent_proto as ip
from belief_service.core import atomic
from belief_service.core.field import new_belief, start_point
from belief_service.core.metric import covariance_trace
from belief_service.core.record import episode_record, planner_label
from belief_service.core.scenario import EPS, Scenario
from belief_service.transport import bus, supervise
from belief_service.transport.stream import KINDS, Peer, TeamStream

log = logging.getLogger("monitor")
FINAL_GRACE_S = 1.0  # how long to wait for the last intents and odometry after the end


def _not_odometry(kind: str, _sender: int) -> bool:
    """What wakes the monitor: a heartbeat (up to 4 a second from every agent) changes
    nothing it can apply, and liveness is judged on arrival times (queued ones included),
    so odometry waits for the worker's next round (transport/inbox.py)."""
    return kind != "odom"


@dataclass
class AgentView(Peer):
    """A peer's stream, plus what the record needs."""

    applied: float = 0.0  # distance after its latest batch applied to the GP
    positions: list = field(default_factory=list)  # decision end points, from odometry


class Monitor:
    def __init__(self, session, team: str, out: Path | None, episode: str | None = None,
                 secured: bool = False):
        self.session, self.team, self.out = session, team, out
        # Who may have sent a stop: on a secured bus the policy lets only the launcher put
        # control; on an open one anyone may, and the bus does not say who did.
        self.secured = secured
        self.counters = ip.RejectCounter()
        self.cv = threading.Condition()
        self.control: ip.Control | None = None
        self.scenario: Scenario | None = None
        self.stopped = False
        self.heap: list = []  # ((decision distance, agent), seq, post distance, pts, vals)
        self.intents: dict[tuple[int, int], ip.Intent] = {}
        self.applied: list[tuple[int, int, float]] = []  # (agent, seq, decision distance)
        self.measurements: list = []
        self.trace_curve: list = []
        self.stuck: list[int] = []
        self._asked = time.monotonic()  # when we last asked the agents again
        self._ahead: dict[int, int] = {}  # agent -> the batch we asked for ahead (ask_ahead)
        self.score_pub = bus.publisher(session, ip.keys.score(team), "score")
        # Every agent's stream, decoded on its own worker, never on zenoh's threads.
        self.stream = TeamStream(self.counters, self.cv, me=None, episode=episode,
                                 died=lambda j: self.alive.died("agent", j),
                                 on_start=self._on_start, on_stop=self._on_stop,
                                 on_batch=self._on_batch, on_intent=self._on_intent,
                                 on_odom=self._on_odom, peer_type=AgentView,
                                 wakes=_not_odometry)
        self.stream.ask = bus.asker(session, team, self.stream, self.counters)
        self.agents: dict[int, AgentView] = self.stream.peers  # filled in place at the start
        self.entities = [
            session.declare_subscriber(ip.keys.control(team),
                                       lambda s: self.stream.offer_control(s.payload)),
            *[session.declare_subscriber(ip.keys.agent_wildcard(team, kind),
                                         lambda s: self.stream.offer(s.key_expr, s.payload))
              for kind in KINDS],
        ]
        self.alive = bus.Liveliness(session, team, on_change=self._notify)
        self.stream.start_worker()
        self.token = session.liveliness().declare_token(ip.keys.alive(team, "monitor", 0))

    # --- the stream's hooks (its worker, holding cv) -----------------------------------------

    def _notify(self) -> None:
        with self.cv:
            self.cv.notify_all()

    def _on_start(self, msg: ip.Control, scenario: Scenario) -> None:
        self.control, self.scenario = msg, scenario
        self.t_start = time.perf_counter()
        self.gp = new_belief(scenario)
        self.trace_curve.append([0.0, self._trace()])

    def _on_stop(self, _msg: ip.Control) -> None:
        self.stopped = True

    def _on_odom(self, _sender: int, view: AgentView, msg: ip.Odom) -> None:
        if not view.positions or view.positions[-1][0] != msg.distance:
            view.positions.append((msg.distance, msg.position.tolist()))

    def _on_intent(self, sender: int, view: AgentView, msg: ip.Intent) -> None:
        view.intent = msg
        self.intents[(sender, msg.seq)] = msg

    def _on_batch(self, sender: int, view: AgentView, msg: ip.MeasurementBatch,
                  decided_at: float) -> None:
        heapq.heappush(self.heap, ((decided_at, sender), msg.seq, msg.distance,
                                   np.array(msg.points), np.array(msg.values)))
        if msg.distance - decided_at <= EPS:
            self.stuck.append(sender)

    # --- the team belief ---------------------------------------------------------------------

    def _trace(self) -> float:
        return covariance_trace(self.gp, self.scenario.mu_th, self.scenario.beta)

    def _next_key(self, j: int) -> tuple[float, int]:
        v = self.agents[j]
        return (math.inf, j) if v.finished else (v.distance, j)

    def _advance(self) -> bool:
        """Mark dead/hung agents, apply every batch that is safe; True when it is over."""
        for j, why in self.stream.mark_gone():
            log.warning("agent %d %s at distance %.3f", j, "died (liveliness token gone)"
                        if why == "dead" else f"hung (no odometry for {self.stream.hang_s:.0f} s)"
                        if why == "hung" else "is back (its odometry came again)",
                        self.agents[j].distance)
        while self.heap:
            key, seq, post, points, values = self.heap[0]
            if any(self._next_key(j) < key for j in self.agents if j != key[1]):
                break  # an earlier batch may still come
            heapq.heappop(self.heap)
            self._apply(key, seq, post, points, values)
        return not self.heap and all(v.finished for v in self.agents.values())

    def _apply(self, key, seq, post, points, values) -> None:
        agent = key[1]
        self.gp.add(points, values)
        self.measurements.extend([[agent, float(x), float(y), float(v)]
                                  for (x, y), v in zip(points, values, strict=True)])
        self.agents[agent].applied = post
        self.applied.append((agent, seq, key[0]))
        team = sum(self.agents[j].applied for j in range(len(self.agents)))
        trace = self._trace()
        self.trace_curve.append([team, trace])
        self.score_pub.put(ip.encode(ip.Score(distance=team, trace=trace,
                                              measurements=len(self.measurements),
                                              stamp=time.time())))

    # --- the record --------------------------------------------------------------------------

    def _tracks(self) -> dict[int, dict]:
        tracks = {}
        if self.out is None:
            return tracks
        for j in self.agents:
            path = self.out / "agents" / f"agent-{j}.json"
            try:
                tracks[j] = json.loads(path.read_text())
            except (OSError, ValueError):
                pass  # another machine, or a process killed mid-write: bus data only
        return tracks

    def _have_finals(self) -> bool:
        """Every applied decision's intent, and each done agent's final odometry."""
        return (all(k[:2] in self.intents for k in self.applied)
                and all(v.positions and v.positions[-1][0] == v.distance
                        for v in self.agents.values() if v.done))

    def _record(self, complete: bool) -> dict:
        ctl, sc = self.control, self.scenario
        tracks = self._tracks()
        decisions, intents = [], []
        for agent, seq, distance in self.applied:
            tr = tracks.get(agent, {})
            td = tr.get("decisions", [])
            d = td[seq] if seq < len(td) else {"seconds": None, "timings": {}}
            decisions.append({"agent": agent, "distance": distance, "seconds": d["seconds"],
                              "timings": d["timings"], "wait_s": d.get("wait_s"),
                              "order_missed": d.get("order_missed", []),
                              "version": d.get("version")})  # the planner's, from its track
            it = self.intents.get((agent, seq))
            ti = tr.get("intents", [])
            if seq < len(ti):
                intents.append(ti[seq])  # with the whole planned path
            elif it is not None:  # what peers saw: the not yet executed waypoints
                intents.append({"agent": agent, "distance": it.distance,
                                "mean": it.mean.tolist(), "cov": it.cov.tolist(),
                                "waypoints": it.waypoints.tolist()})
        start = start_point(ctl.seed).tolist()
        paths = [tracks[j]["path"] if j in tracks else
                 [start] + [p for _, p in self.agents[j].positions if p != start]
                 for j in range(ctl.agents)]
        specs = {j: ctl.planners.get(j, "?") for j in range(ctl.agents)}
        # As a bench record: the version agent 0 planned with first (each decision has its own)
        first = next((d["version"] for d in decisions if d["agent"] == 0), None)
        return episode_record(
            seed=ctl.seed, planner=planner_label(specs), agents=ctl.agents,
            scenario=sc.model_dump(), trace_curve=self.trace_curve,
            wall_time_s=time.perf_counter() - self.t_start, decisions=decisions,
            paths=paths, intents=intents, measurements=self.measurements,
            stuck_agents=self.stuck,
            dead_agents=sorted(j for j, v in self.agents.items() if v.dead),
            hung_agents=sorted(j for j, v in self.agents.items() if v.hung and not v.dead),
            silences=self.stream.silences,  # [agent, distance, seconds]: silent, then back
            episode=ctl.episode,
            lockstep=ctl.lockstep,
            order="lockstep" if ctl.lockstep else ctl.order,
            planners=specs,
            planner_version=first,
            distances=[self.agents[j].distance for j in range(ctl.agents)],
            complete=complete,
            monitor_counters=self.counters.snapshot(),
            monitor_peak_mb=_peak_mb(),
        )

    def write(self, record: dict) -> None:
        if self.out is None:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        atomic.write_text(self.out / "record.jsonl", json.dumps(record) + "\n")

    def run(self, stop: threading.Event) -> dict | None:
        """Until every agent is finished (or a stop): returns the record, written."""
        with self.cv:
            while not stop.is_set() and not self.stopped:
                self.cv.wait(0.05)
                if self.control is not None and self._advance():
                    break
                if self.control is not None:
                    self._ask_if_stalled()
            if self.control is None:
                return None
            # The last intents and odometry are sent just after the last batches.
            deadline = time.monotonic() + FINAL_GRACE_S
            while not (stop.is_set() or self.stopped or self._have_finals()) \
                    and time.monotonic() < deadline:
                self.cv.wait(0.02)
            why = self.outcome(self._stopped_by() if self.stopped else
                               "stopped (a signal, or the launcher went away)" if stop.is_set()
                               else None)
            record = self._record(complete=not why)
            record["outcome"] = why
        self.write(record)
        log.info("episode %s: final trace %.6f, %s", record["episode"], record["final_trace"],
                 "complete" if not why else "incomplete: " + "; ".join(why))
        return record

    def _ask_if_stalled(self) -> None:
        """No batch or intent for a while (bus.ask_after): ask the agents again for what we
        miss."""
        # A flooded agent's next batch, as soon as we know its number (bus.ask_ahead): its
        # history answers when it is sent, so one lost to its own link's limit costs no stall.
        bus.ask_ahead(self.session, self.team, self.stream, self.counters, self.agents,
                      self._ahead)
        now = time.monotonic()
        last = max([v.last_progress for v in self.agents.values()] + [self._asked])
        if now - last >= bus.ask_after(self.stream):
            self._asked = now
            bus.ask_again(self.session, self.team, self.stream, self.counters)

    def _stopped_by(self) -> str:
        key = ip.keys.control(self.team)
        if self.secured:
            return (f"stopped by the launcher before the end (a stop on {key}, which only "
                    "the launcher may put)")
        return (f"stopped before the end by a stop message on {key}, sender unknown (an "
                "open bus: any client may send one)")

    def outcome(self, stopped: str | None) -> list[str]:
        """Why the episode is not complete (empty: every agent spent its budget, or stopped
        as the engine stops a stuck agent, and every batch entered the team belief)."""
        why = [stopped] if stopped else []
        budget = self.scenario.budget
        for j, v in sorted(self.agents.items()):
            where = f"at distance {v.distance:.3f} of {budget:g}"
            if v.dead:
                why.append(f"agent {j} died {where} (its liveliness token went away)")
            elif v.hung:
                why.append(f"agent {j} hung {where} (no odometry for {self.stream.hang_s:g} s)")
            elif not v.done:
                why.append(f"agent {j} unfinished {where}")
        if self.heap:
            why.append(f"{len(self.heap)} batches never entered the team belief")
        if lost := self.counters.get("lost.measurements"):
            why.append(f"{lost} batches never reached the monitor (asked again, never came)")
        if not self.measurements:
            why.append("the team took no measurement (its belief never changed)")
        return why

    def close(self) -> None:
        self.token.undeclare()
        self.alive.undeclare()
        for e in self.entities:
            e.undeclare()
        self.score_pub.undeclare()


def _peak_mb() -> float | None:
    """This process's peak resident memory (VmHWM) in MiB; None off Linux."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m belief_service.monitor",
                                     description="The team's belief, score and record.")
    parser.add_argument("--out", type=Path, default=None,
                        help="run directory: writes record.jsonl, reads agents/agent-<id>.json")
    bus.common_args(parser)
    args = parser.parse_args(argv)
    stop, session = supervise.start_bus_process(args, "monitor", log)
    if session is None:
        return 1
    monitor = Monitor(session, args.team, args.out, args.episode,
                      secured=args.credentials is not None)
    try:
        record = monitor.run(stop)
    finally:
        monitor.close()
        monitor.stream.close()
        session.close()
    return 0 if record is not None and record["complete"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
