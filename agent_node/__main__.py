"""`python -m agent_node --id 0 --team T --planner rigtree --connect tcp/127.0.0.1:7447`:
one agent on the bus (agent_node/node.py)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import intent_proto as ip
from agent_node.node import AgentNode
from belief_service.transport import bus, supervise

log = logging.getLogger("agent")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agent_node",
                                     description="One AID agent on the bus.")
    parser.add_argument("--id", type=int, required=True, help="agent id (0-based)")
    parser.add_argument("--planner", default="rigtree", help="planner spec NAME[:CHECKPOINT]")
    parser.add_argument("--out", type=Path, default=None,
                        help="directory for this agent's track file (agent-<id>.json)")
    bus.common_args(parser)
    args = parser.parse_args(argv)
    try:
        ip.keys.check_team(args.team)
        ip.keys.check_id(args.id)
        from agent_node.planners import parse_spec

        parse_spec(args.planner)
    except ValueError as e:
        parser.error(str(e))
    supervise.keep_freed_memory()  # started by hand, not by `aid run`: tune it here
    stop, session = supervise.start_bus_process(args, f"agent {args.id} %(levelname)s", log)
    if session is None:
        return 1
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    try:
        node = AgentNode(session, args.team, args.id, args.planner, args.out, stop,
                         episode=args.episode)
    except Exception as e:  # e.g. a checkpoint that is not there: one line, not a traceback
        log.error("cannot start: %s: %s", type(e).__name__, e)
        session.close()
        return 1
    try:
        return node.run()
    except Exception:
        log.exception("agent failed")
        return 1
    finally:
        log.info("stopping; counters %s", node.counters.snapshot())
        node.close()
        session.close()


if __name__ == "__main__":
    raise SystemExit(main())
