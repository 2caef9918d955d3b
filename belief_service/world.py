"""The world process: holds the ground truth of the episode's seed and answers measurement
requests on the queryables `aid/<team>/world/measure/<id>`, so agents never see the truth.

    python -m belief_service.world --team T --connect tcp/127.0.0.1:7447 --signing-key F

The seed and scenario arrive with the launcher's control message; a request before it is
answered with an error (the agent retries). Agent i may ask only on its own key (the
router's policy), so the key is the identity the credential proved; a request naming
another agent is refused. It is answered only for points on a walk the agent could have
made, at a bounded rate (belief_service.reach), and every answer is signed with the
count of the agent's points answered before it (belief_service.transport.signing), so
that peers fuse only what the world said and check the distance the agent claims. Refusals are
counted (rejected.<reason>) and answered with the reason.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
from pathlib import Path

import zenoh

import intent_proto as ip
from belief_service.core.field import Environment, start_point
from belief_service.core.scenario import Scenario
from belief_service.reach import Reach
from belief_service.transport import bus, supervise
from belief_service.transport.signing import Signer
from belief_service.transport.stream import TeamStream

log = logging.getLogger("world")

# Requests waiting for the world's worker; past this many a request is answered "busy" at
# once (counted as dropped.measure), so a flood of queries neither grows the world nor
# holds zenoh's thread. A healthy team has one request in flight per agent.
MEASURE_QUEUE = 256


class World:
    def __init__(self, session, team: str, episode: str | None = None,
                 signer: Signer | None = None):
        self.team = team
        self.counters = ip.RejectCounter()
        self.env: Environment | None = None
        self.episode: str | None = None
        self.reach: Reach | None = None
        self.signer = signer or Signer()
        self.stopped = threading.Event()
        # Control goes through the team's stream: decoded off zenoh's threads, an episode
        # started once and stopped only by its own launcher (a second start once switched
        # the truth mid-run).
        self.stream = TeamStream(self.counters, episode=episode, on_start=self._on_start,
                                 on_stop=lambda _msg: self.stopped.set())
        self._subs = [
            session.declare_subscriber(ip.keys.control(team),
                                       lambda s: self.stream.offer_control(s.payload)),
            session.declare_queryable(ip.keys.world_measure_wildcard(team), self._on_measure),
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
        if msg.world_key is not None and msg.world_key != self.signer.public_hex:
            log.error("the start message names another world key than ours: peers will "
                      "refuse our signatures (give --signing-key the launcher's key)")
        self.reach = Reach(start_point(msg.seed), msg.agents, scenario.spacing, scenario.budget)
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
        why, reply = self._measure(query)
        if why is not None:
            self.counters.reject(why)
            query.reply_err(f"refused: {why}".encode())
        else:
            query.reply(query.key_expr, reply)

    def _measure(self, query: zenoh.Query) -> tuple[str | None, bytes | None]:
        """(refusal reason, None) or (None, the encoded signed reply)."""
        try:  # the key says who asks: the router let only that agent ask there
            agent = ip.keys.parse_measure_key(query.key_expr, self.team)
        except ValueError:
            return "bad_key", None
        req = ip.safe_decode(bus.payload_bytes(query), ip.MeasureRequest, self.counters)
        env, reach, episode = self.env, self.reach, self.episode
        if req is None:
            return "malformed", None
        if env is None or reach is None or episode is None:
            return "no_episode", None
        if req.agent != agent:
            return "wrong_agent", None
        walk = reach.walks.get(agent)
        if walk is None:
            return "unknown_agent", None
        if not walk.allow():
            return "rate_limited", None
        again = reach.repeated(agent, req.points)
        if again is not None:  # its reply was lost: the same answer, the walk unchanged
            self.counters.count("measure.repeats")
            return None, again
        why = reach.check(agent, req.points)
        if why is not None:
            return why, None
        values = env.measure(req.points)
        reply = ip.encode(ip.MeasureReply(values=values, signature=self.signer.sign(
            episode, agent, req.points, values, before=walk.measured)))
        reach.take(agent, req.points, reply)
        self.counters.count("measured", len(req.points))
        return None, reply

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
    parser.add_argument("--signing-key", type=Path, default=None,
                        help="the run's private signing key (0600; the launcher makes it) "
                             "[default: a new one, whose signatures only a start message "
                             "naming its public half makes valid]")
    args = parser.parse_args(argv)
    try:
        signer = Signer.load(args.signing_key) if args.signing_key is not None else None
    except ValueError as e:
        parser.error(str(e))
    stop, session = supervise.start_bus_process(args, "world", log)
    if session is None:
        return 1
    world = World(session, args.team, args.episode, signer)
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
