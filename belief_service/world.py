"""The world process: holds the ground truth of the episode's seed and answers measurement
requests on the queryable `aid/<team>/world/measure`, so agents never see the truth.

    python -m belief_service.world --team T --connect tcp/127.0.0.1:7447

The seed and scenario arrive with the launcher's control message; a request before it is
answered with an error (the agent retries).
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading

import zenoh

import intent_proto as ip
from belief_service import bus, supervise
from belief_service.field import Environment
from belief_service.scenario import Scenario
from belief_service.stream import TeamStream

log = logging.getLogger("world")

# Requests waiting for the world's worker; past this many a request is answered "busy" at
# once (counted as dropped.measure), so a flood of queries neither grows the world nor
# holds zenoh's thread. A healthy team has one request in flight per agent.
MEASURE_QUEUE = 256


class World:
    def __init__(self, session, team: str, episode: str | None = None):
        self.team = team
        self.counters = ip.RejectCounter()
        self.env: Environment | None = None
        self.episode: str | None = None
        self.stopped = threading.Event()
        # Control goes through the team's stream: decoded off zenoh's threads, an episode
        # started once and stopped only by its own launcher (a second start once switched
        # the truth mid-run).
        self.stream = TeamStream(self.counters, episode=episode, on_start=self._on_start,
                                 on_stop=lambda _msg: self.stopped.set())
        self._subs = [
            session.declare_subscriber(ip.keys.control(team),
                                       lambda s: self.stream.offer_control(s.payload)),
            session.declare_queryable(ip.keys.world_measure(team), self._on_measure),
        ]
        self.stream.start_worker()
        self.requests: queue.Queue = queue.Queue(maxsize=MEASURE_QUEUE)
        self._closed = threading.Event()
        self._worker = threading.Thread(target=self._serve, daemon=True, name="measure")
        self._worker.start()
        # Declared last: a present token means the queryable is ready.
        self._token = session.liveliness().declare_token(ip.keys.alive(team, "world", 0))

    def _on_start(self, msg: ip.Control, scenario: Scenario) -> None:
        try:
            env = Environment.make(scenario, msg.seed)
        except ValueError as e:  # a scenario this version cannot build: say so, keep running
            self.counters.reject("bad_scenario")
            log.error("cannot start episode %s: %s", msg.episode, e)
            return
        self.env, self.episode = env, msg.episode
        log.info("episode %s: seed %d", msg.episode, msg.seed)

    def _on_measure(self, query: zenoh.Query) -> None:
        """zenoh's thread: queue only (decoding and the field are the worker's)."""
        try:
            self.requests.put_nowait(query)
        except queue.Full:
            self.counters.count("dropped.measure")
            query.reply_err(b"busy: too many measurement requests")
            query.drop()

    def _serve(self) -> None:
        while not self._closed.is_set():
            try:
                query = self.requests.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self._answer(query)
            except Exception:  # a reply to a querier already gone: the next one
                log.exception("measure request")
            finally:
                query.drop()  # finalizes the query: the querier's get ends now

    def _answer(self, query: zenoh.Query) -> None:
        req = ip.safe_decode(bus.payload_bytes(query), ip.MeasureRequest, self.counters)
        env = self.env
        if req is None:
            query.reply_err(b"malformed MeasureRequest")
        elif env is None:
            query.reply_err(b"no episode started")
        else:
            self.counters.count("measured", len(req.points))
            reply = ip.MeasureReply(values=env.measure(req.points))
            query.reply(query.key_expr, ip.encode(reply))

    def close(self) -> None:
        self._token.undeclare()
        for s in self._subs:
            s.undeclare()
        self._closed.set()
        self._worker.join(timeout=2.0)
        self.stream.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m belief_service.world", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    bus.common_args(parser)
    args = parser.parse_args(argv)
    stop, session = supervise.start_bus_process(args, "world", log)
    if session is None:
        return 1
    world = World(session, args.team, args.episode)
    try:
        while not (stop.wait(0.2) or world.stopped.is_set()):
            pass
    finally:
        log.info("stopping; counters %s", world.counters.snapshot())
        world.close()
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
