"""`python -m agent_node.forkserver --planner SPEC [--planner SPEC ...]`: imports what an
agent needs and builds and warms up each planner named (a learned one: torch, its
checkpoint, its traced networks) once, then forks agents on request
(belief_service.transport.supervise.serve_forks). Each forked agent is `python -m
agent_node` with the request's arguments; its planner, built again from its spec, finds the
loaded checkpoint and traces in the memory it shares with the server (shared_policy,
planners/traced.py), so neither is paid again or held twice. `aid run` starts one a team.
"""

from __future__ import annotations

import argparse
import logging
import sys

from belief_service.transport import supervise

log = logging.getLogger("forkserver")


def preload(specs: list[str]) -> None:
    """Build and warm up each planner once. A spec that fails here is left to the agent
    that names it, which then fails as it would have alone, with the reason in its log."""
    import zenoh  # noqa: F401  (imported, no session: that is what may be forked)

    import agent_node.node  # noqa: F401
    from agent_node.planners import make_planner

    for spec in dict.fromkeys(specs):
        try:
            make_planner(spec).warm_up()
        except Exception as e:
            log.warning("not preloaded: %s: %s: %s", spec, type(e).__name__, e)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agent_node.forkserver",
                                     description="Fork agents from one warmed-up process.")
    parser.add_argument("--planner", action="append", default=[],
                        help="a planner spec to build and warm up before forking (repeat)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s forkserver %(message)s",
                        stream=sys.stderr)
    supervise.keep_freed_memory()  # inherited by every agent forked
    preload(args.planner)
    from agent_node.__main__ import main as agent_main

    log.info("ready: %d planner spec(s) preloaded", len(set(args.planner)))
    return supervise.serve_forks(agent_main, f"{sys.executable} -m agent_node")


if __name__ == "__main__":
    raise SystemExit(main())
