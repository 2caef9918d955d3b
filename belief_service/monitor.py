"""The monitor process: the team's belief and score, and the episode record.

    python -m belief_service.monitor --team T --connect tcp/127.0.0.1:7447 --out RUN_DIR

It subscribes to every agent's measurement batches, keeps the team GP, publishes the
team's covariance trace on `aid/<team>/score`, and when every agent is done, dead (token
gone) or hung (no odometry for 3 s) writes RUN_DIR/record.jsonl in the DESIGN.md record
format, plus `dead_agents` and `hung_agents`, and exits.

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
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import intent_proto as ip
from belief_service import bus
from belief_service.episode import EPS, new_belief
from belief_service.field import start_point
from belief_service.metric import covariance_trace
from belief_service.scenario import Scenario

log = logging.getLogger("monitor")
FINAL_GRACE_S = 1.0  # how long to wait for the last intents and odometry after the end


@dataclass
class AgentView:
    batches: int = 0  # next expected batch seq
    distance: float = 0.0  # distance after its latest received batch
    applied: float = 0.0  # distance after its latest batch applied to the GP
    done: bool = False
    dead: bool = False
    hung: bool = False
    last_odom: float = field(default_factory=time.monotonic)
    positions: list = field(default_factory=list)  # decision end points, from odometry

    @property
    def finished(self) -> bool:
        return self.done or self.dead or self.hung


class Monitor:
    def __init__(self, session, team: str, out: Path | None):
        self.session, self.team, self.out = session, team, out
        self.counters = ip.RejectCounter()
        self.cv = threading.Condition()
        self.control: ip.Control | None = None
        self.scenario: Scenario | None = None
        self.stopped = False
        self.early: list[tuple[str, ip.Message]] = []
        self.agents: dict[int, AgentView] = {}
        self.heap: list = []  # ((decision distance, agent), seq, post distance, pts, vals)
        self.intents: dict[tuple[int, int], ip.Intent] = {}
        self.applied: list[tuple[int, int, float]] = []  # (agent, seq, decision distance)
        self.measurements: list = []
        self.trace_curve: list = []
        self.stuck: list[int] = []
        self.score_pub = bus.publisher(session, ip.keys.score(team), "score")
        self.entities = [
            session.declare_subscriber(ip.keys.control(team), self._on_control),
            session.declare_subscriber(ip.keys.agent_wildcard(team, "measurements"),
                                       lambda s: self._on_agent(s, ip.MeasurementBatch)),
            session.declare_subscriber(ip.keys.agent_wildcard(team, "intent"),
                                       lambda s: self._on_agent(s, ip.Intent)),
            session.declare_subscriber(ip.keys.agent_wildcard(team, "odom"),
                                       lambda s: self._on_agent(s, ip.Odom)),
        ]
        self.alive = bus.Liveliness(session, team, on_change=self._notify)
        self.token = session.liveliness().declare_token(ip.keys.alive(team, "monitor", 0))

    # --- callbacks ---------------------------------------------------------------------------

    def _notify(self) -> None:
        with self.cv:
            self.cv.notify_all()

    def _on_control(self, sample) -> None:
        msg = ip.safe_decode(bus.payload_bytes(sample), ip.Control, self.counters)
        if msg is None:
            return
        with self.cv:
            if msg.action == "stop":
                self.stopped = True
            elif self.control is None:
                try:
                    self.scenario = Scenario(**msg.scenario)
                except ValueError as e:
                    self.counters.reject("bad_scenario")
                    log.error("cannot start episode %s: %s", msg.episode, e)
                    return
                self.control = msg
                self.t_start = time.perf_counter()
                self.gp = new_belief(self.scenario)
                self.trace_curve.append([0.0, self._trace()])
                self.agents = {j: AgentView() for j in range(msg.agents)}
                early, self.early = self.early, []
                for kind, m in early:
                    self._take(kind, m)
            self.cv.notify_all()

    def _on_agent(self, sample, expect) -> None:
        try:
            _, sender, _ = ip.keys.parse_agent_key(str(sample.key_expr))
        except ValueError:
            self.counters.reject("bad_key")
            return
        msg = ip.safe_decode(bus.payload_bytes(sample), expect, self.counters)
        if msg is None:
            return
        if msg.agent != sender:
            self.counters.reject("wrong_agent")
            return
        with self.cv:
            if self.control is None:
                if len(self.early) >= bus.EARLY_LIMIT:  # a flood before the start
                    self.counters.count("dropped.early")
                    return
                self.early.append((expect.__name__, msg))
            else:
                self._take(expect.__name__, msg)
            self.cv.notify_all()

    def _take(self, kind: str, msg) -> None:
        if msg.episode != self.control.episode:
            self.counters.count("ignored.other_episode")
            return
        view = self.agents.get(msg.agent)
        if view is None:
            self.counters.reject("unknown_agent")
            return
        if kind == "Odom":
            view.last_odom = time.monotonic()
            if not view.positions or view.positions[-1][0] != msg.distance:
                view.positions.append((msg.distance, msg.position.tolist()))
        elif kind == "Intent":
            self.intents[(msg.agent, msg.seq)] = msg
        elif msg.seq < view.batches:
            self.counters.count("duplicates")
        else:
            if msg.seq > view.batches:
                self.counters.count("gaps", msg.seq - view.batches)
            decided_at = view.distance
            heapq.heappush(self.heap, ((decided_at, msg.agent), msg.seq, msg.distance,
                                       np.array(msg.points), np.array(msg.values)))
            walked = msg.distance - decided_at
            view.done = self.scenario.budget - msg.distance <= EPS or walked <= EPS
            if walked <= EPS:
                self.stuck.append(msg.agent)
            view.distance, view.batches = msg.distance, msg.seq + 1

    # --- the team belief ---------------------------------------------------------------------

    def _trace(self) -> float:
        return covariance_trace(self.gp, self.scenario.mu_th, self.scenario.beta)

    def _next_key(self, j: int) -> tuple[float, int]:
        v = self.agents[j]
        return (math.inf, j) if v.finished else (v.distance, j)

    def _advance(self) -> bool:
        """Mark dead/hung agents, apply every batch that is safe; True when it is over."""
        now = time.monotonic()
        for j, v in self.agents.items():
            if not v.done and not v.dead and self.alive.died("agent", j):
                v.dead = True
                log.warning("agent %d died (liveliness token gone)", j)
            if not v.finished and now - v.last_odom > bus.HANG_S:
                v.hung = True
                log.warning("agent %d hung (no odometry for %.0f s)", j, bus.HANG_S)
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
                              "order_missed": d.get("order_missed", [])})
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
        names = sorted(set(specs.values()))
        return {
            "seed": ctl.seed,
            "planner": names[0] if len(names) == 1 else ",".join(f"{j}={s}"
                                                                  for j, s in specs.items()),
            "agents": ctl.agents,
            "scenario": sc.model_dump(),
            "final_trace": self.trace_curve[-1][1],
            "wall_time_s": time.perf_counter() - self.t_start,
            "decisions": decisions,
            "trace_curve": self.trace_curve,
            "paths": paths,
            "intents": intents,
            "measurements": self.measurements,
            "stuck_agents": self.stuck,
            "dead_agents": sorted(j for j, v in self.agents.items() if v.dead),
            "hung_agents": sorted(j for j, v in self.agents.items() if v.hung and not v.dead),
            "episode": ctl.episode,
            "lockstep": ctl.lockstep,
            "order": "lockstep" if ctl.lockstep else ctl.order,
            "planners": specs,
            "distances": [self.agents[j].distance for j in range(ctl.agents)],
            "complete": complete,
            "monitor_counters": self.counters.snapshot(),
        }

    def write(self, record: dict) -> None:
        if self.out is None:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        tmp = self.out / "record.jsonl.tmp"
        tmp.write_text(json.dumps(record) + "\n")
        os.replace(tmp, self.out / "record.jsonl")

    def run(self, stop: threading.Event) -> dict | None:
        """Until every agent is finished (or a stop): returns the record, written."""
        with self.cv:
            while not stop.is_set() and not self.stopped:
                self.cv.wait(0.05)
                if self.control is not None and self._advance():
                    break
            if self.control is None:
                return None
            complete = not self.heap and all(v.finished for v in self.agents.values())
            # The last intents and odometry are sent just after the last batches.
            deadline = time.monotonic() + FINAL_GRACE_S
            while not self._have_finals() and time.monotonic() < deadline:
                self.cv.wait(0.02)
            record = self._record(complete)
        self.write(record)
        log.info("episode %s: final trace %.6f, dead %s, hung %s", record["episode"],
                 record["final_trace"], record["dead_agents"], record["hung_agents"])
        return record

    def close(self) -> None:
        self.token.undeclare()
        self.alive.undeclare()
        for e in self.entities:
            e.undeclare()
        self.score_pub.undeclare()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m belief_service.monitor",
                                     description="The team's belief, score and record.")
    parser.add_argument("--out", type=Path, default=None,
                        help="run directory: writes record.jsonl, reads agents/agent-<id>.json")
    bus.common_args(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s monitor %(message)s")
    stop = bus.stop_event(args.parent)
    try:
        session = bus.open_client(args.connect)
    except bus.BusError as e:
        log.error("%s", e)
        return 1
    monitor = Monitor(session, args.team, args.out)
    try:
        record = monitor.run(stop)
    finally:
        monitor.close()
        session.close()
    return 0 if record is not None and record["complete"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
