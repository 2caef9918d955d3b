"""Agent 0 as an insider, for the robustness tests and table (launcher/benches/hostile.py
`attacked_run(..., insider=True)`): the real agent 0 (agent_node, its own credential and
session id) whose process also floods or forges from that same session, as a compromised
robot would. The router lets agent 0's credential put only from agent 0's session id, so
the extra `sessions` here (the same credential, ids of their own) put nothing that
arrives, and one with agent 0's own id is refused (`refused`).

    python -m launcher.benches.insider RESULT SPEC <agent_node arguments>

SPEC is JSON: seconds and rate of the flood (0: none; rate 0: flat out), attacks, sessions,
forge (FORGERIES kinds, or none), budget. RESULT, a JSON file rewritten as it goes: sent,
sent_own (from agent 0's session), by_attack, flood_s, done, forged, forged_by, refused.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path

from agent_node import __main__ as agent_main
from belief_service.transport import bus, supervise


def _write(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)  # a reader never sees half of it


def attach(session, args, spec: dict, result: Path) -> list:
    """Start the attacks of `spec` on agent 0's `session`; returns what to close."""
    from launcher.benches.forgery import Forger
    from launcher.benches.hostile import Attacker

    state: dict = {"done": not spec.get("seconds")}
    try:  # a second session with agent 0's own id
        bus.open_client(args.connect, args.credentials).close()
        state["refused"] = False
    except bus.BusError:
        state["refused"] = True
    parts: list = []
    forger = attacker = None
    if spec.get("forge"):
        forger = Forger(args.connect, args.team, args.episode, kinds=tuple(spec["forge"]),
                        budget=spec["budget"], session=session)
        parts.append(forger)
    if spec.get("seconds"):
        attacker = Attacker(args.connect, args.team, args.episode,
                            credentials=args.credentials, targets=[0],
                            sessions=spec.get("sessions", 1), session=session)
        parts.append(attacker)

        def go():
            if attacker.moved.wait(60):
                attacker.flood(0, spec["rate"], tuple(spec["attacks"]), spec["seconds"])
            sent, n = sum(attacker.sent.values()), len(attacker.sessions)
            state.update(sent=sent, sent_own=-(-sent // n), by_attack={
                a: k for (a, _), k in attacker.sent.items()},
                flood_s=(attacker.t_last - attacker.t_first) if attacker.t_last else None)
            state["done"] = True
        threading.Thread(target=go, daemon=True).start()

    def report():
        while True:
            if forger is not None:
                state.update(forged=forger.sent, forged_by=dict(forger.sent_by))
            _write(result, state)
            time.sleep(0.2)
    threading.Thread(target=report, daemon=True).start()
    return parts


def main() -> int:
    result, spec, argv = Path(sys.argv[1]), json.loads(sys.argv[2]), sys.argv[3:]
    parts: list = []
    start = supervise.start_bus_process

    def start_with_attacks(args, label, log):
        stop, session = start(args, label, log)
        if session is not None:
            parts.extend(attach(session, args, spec, result))
        return stop, session

    agent_main.supervise.start_bus_process = start_with_attacks  # agent 0's own session
    try:
        return agent_main.main(argv)
    finally:
        for part in parts:
            try:
                part.close()
            except Exception:  # its session is already closed with agent 0's
                pass


if __name__ == "__main__":
    raise SystemExit(main())
