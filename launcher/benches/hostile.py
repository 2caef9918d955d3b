"""Hostile traffic against a team on the bus, for the robustness tests and table:

    python -m launcher.benches.hostile --messages 20000 --rates 0,5000 [--seed 0] [--out DIR]

plays the undisturbed lockstep episode (rigtree, 3 agents, the full budget, `aid run`'s
path), then the same episode once per rate while another client of the router sends
--messages hostile messages at that rate (0: as fast as it can), and reports for each: the
final trace against the in-process engine's (the bench), the episode's wall time against
the undisturbed one, whether it completed, and the counters every agent gave each attack.

The mix, in turn on every agent's keys (ATTACKS): valid messages of another episode; the
right episode with forged sequence numbers (10^9, 2^63-1, 2^64-1, 500); oversize
payloads; and on the control key a second start (seed 1), a stop naming another episode
and bytes that are not msgpack. What each attack must end as in a hearer's counters is
COUNTER.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import zenoh

import intent_proto as ip
from belief_service.transport import bus
from launcher.benches.forgery import FORGERIES, Forger  # noqa: F401  (the tests')

ATTACKS = ("episode_intent", "episode_batch", "episode_odom", "seq_batch", "seq_intent",
           "seq_raw", "oversize", "second_start", "stray_stop", "garbage_control")
EXTRA = ("huge",)  # a 50 MB payload: not in the default mix
# The counter each attack ends in, at every process that hears it.
COUNTER = {"episode_intent": "ignored.other_episode", "episode_batch": "ignored.other_episode",
           "episode_odom": "ignored.other_episode", "seq_batch": "rejected.seq_ahead",
           "seq_intent": "rejected.seq_ahead", "seq_raw": "rejected.seq_ahead",
           "oversize": "rejected.oversize", "second_start": "rejected.second_start",
           "stray_stop": "rejected.stray_stop", "garbage_control": "rejected.not_msgpack",
           "huge": "rejected.oversize"}
CONTROL_ATTACKS = frozenset({"second_start", "stray_stop", "garbage_control"})
# What one insider can send with agent 0's own credential (the policy lets it put only on
# agent 0's keys): another episode's intents, intents with seq ahead, ~60 KB and ~100 KB
# envelopes, bytes that are not msgpack, a raw seq of 2^64-1.
INSIDER = ("episode_intent", "seq_intent", "envelope_60k", "envelope_100k", "oversize",
           "random", "seq_raw")
OVER_THE_BUS_CAP = frozenset({"huge", "envelope_100k"})  # the router drops them on arrival
COUNTER.update({"envelope_60k": "ignored.other_episode", "random": "rejected.not_msgpack"})
FORGED = (10**9, 2**63 - 1, 500)
OVERSIZE = 70_000  # over the codec's 64 KiB cap of agent messages, under the router's


def _payloads(team: str, episode: str, agent: int) -> dict[str, tuple[str, bytes]]:
    """(key, payload) of every attack aimed at `agent` (control attacks: the control key)."""
    other = "intruder-episode"
    pts = np.full((2, 2), 0.5)
    cov = np.eye(2) * 0.01

    def batch(ep, seq):
        return ip.encode(ip.MeasurementBatch(agent=agent, seq=seq, episode=ep, points=pts,
                                             values=np.zeros(2), distance=0.2))

    def intent(ep, seq):
        return ip.encode(ip.Intent(agent=agent, episode=ep, mean=(0.5, 0.5), cov=cov,
                                   waypoints=pts, distance=0.2, stamp=time.time(), seq=seq))

    def control(action, ep, seed):
        from belief_service.core.scenario import Scenario

        return ip.encode(ip.Control(action=action, episode=ep, seed=seed, agents=3,
                                    scenario=Scenario().model_dump()))

    k = {kind: ip.keys.agent_key(team, agent, kind) for kind in ("odom", "measurements",
                                                                  "intent")}
    raw = msgpack.packb({"v": 1, "type": "MeasurementBatch",
                         "body": {"agent": agent, "seq": 2**64 - 1, "episode": episode}})
    return {
        "episode_intent": (k["intent"], intent(other, 1)),
        "episode_batch": (k["measurements"], batch(other, 1)),
        "episode_odom": (k["odom"], ip.encode(ip.Odom(
            agent=agent, position=(0.5, 0.5), distance=0.2, remaining=2.8, done=False,
            heartbeat=1, stamp=time.time(), episode=other))),
        "seq_batch": (k["measurements"], batch(episode, FORGED[agent % 3])),
        "seq_intent": (k["intent"], intent(episode, FORGED[(agent + 1) % 3])),
        "seq_raw": (k["measurements"], raw),
        "oversize": (k["intent"], b"\x00" * OVERSIZE),
        "second_start": (ip.keys.control(team), control("start", episode, 1)),
        "stray_stop": (ip.keys.control(team), control("stop", other, 0)),
        "garbage_control": (ip.keys.control(team), b"\xc1 not msgpack"),
        "envelope_60k": (k["intent"], ip.encode(ip.Intent(
            agent=agent, episode=other, mean=(0.5, 0.5), cov=cov, stamp=time.time(),
            waypoints=np.full((3700, 2), 0.5), distance=0.2, seq=1))),
        "envelope_100k": (k["intent"], b"\x00" * 100_000),
        "random": (k["intent"], b"\xc1" + bytes(np.random.default_rng(agent).integers(
            0, 256, 200, dtype=np.uint8))),
    }


class Attacker:
    """A client of the team's router that sends the hostile mix; `sent` counts
    (attack, target agent) pairs. With `sessions` > 1 it opens that many sessions with the
    same credential and sends from each in turn; `session`: the first is that one (agent
    0's own, launcher/benches/insider.py) and the others, of the same credential, have
    session ids of their own (one with the credential's id is refused at the router)."""

    def __init__(self, endpoint: str, team: str, episode: str, agents: int = 3,
                 credentials=None, targets=None, sessions: int = 1, session=None):
        from belief_service.transport.auth import new_zid

        first = [session] if session is not None else []
        self.sessions = first + [bus.open_client(endpoint, credentials,
                                                 zid=new_zid() if first else None)
                                 for _ in range(sessions - len(first))]
        self.own = session is not None  # the first session is not ours to close
        self.session = self.sessions[0]
        self.targets = list(range(agents)) if targets is None else list(targets)
        self.team, self.agents = team, agents
        self.table = [_payloads(team, episode, j) for j in range(agents)]
        self.pubs = {}
        self.sent: Counter = Counter()
        self.t_first = self.t_last = None
        self.moved = threading.Event()
        self._sub = self.session.declare_subscriber(ip.keys.agent_wildcard(team, "odom"),
                                                    self._on_odom)

    def _on_odom(self, sample: zenoh.Sample) -> None:
        msg = ip.safe_decode(bus.payload_bytes(sample), ip.Odom, ip.RejectCounter())
        if msg is not None and msg.distance > 0:
            self.moved.set()

    def _pub(self, key, i: int = 0):
        session = self.sessions[i % len(self.sessions)]
        if (key, session) not in self.pubs:  # BLOCK: nothing is lost on our side
            self.pubs[(key, session)] = session.declare_publisher(
                key, congestion_control=bus.BLOCK)
        return self.pubs[(key, session)]

    def flood(self, messages: int, rate: float = 0.0, attacks=ATTACKS,
              seconds: float | None = None) -> None:
        """Send `messages` (or, with `seconds`, as many as fit in that time) in turn over
        attacks x target agents, at `rate` per second (0: flat out)."""
        self.t_first = time.monotonic()
        end = None if seconds is None else self.t_first + seconds
        for i in range(messages if end is None else 2**62):
            if end is not None and time.monotonic() > end:
                break
            attack = attacks[i % len(attacks)]
            agent = self.targets[(i // len(attacks)) % len(self.targets)]
            if attack == "huge":  # made when sent: 50 MB
                key, payload = ip.keys.intent(self.team, agent), bytes(50 << 20)
            else:
                key, payload = self.table[agent][attack]
            self._pub(key, i).put(payload)
            self.sent[(attack, agent)] += 1
            if rate > 0:
                delay = self.t_first + (i + 1) / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        self.t_last = time.monotonic()

    def expected(self, hearer: int | None, odom: bool = True) -> Counter:
        """What `hearer` (an agent id; None: a process that hears every agent, such as
        the monitor) must have counted: an agent does not hear its own keys, and with
        `odom` False (an agent of an ordered run: it follows no odometry once started)
        the odometry attacks are not counted."""
        want: Counter = Counter()
        for (attack, agent), n in self.sent.items():
            if attack == "episode_odom" and not odom:
                continue
            if attack in OVER_THE_BUS_CAP:  # over zenoh's max message size: never delivered
                continue
            if attack in CONTROL_ATTACKS or agent != hearer:
                want[COUNTER[attack]] += n
        return want

    def close(self) -> None:
        self._sub.undeclare()
        for p in self.pubs.values():
            p.undeclare()
        for session in self.sessions[1:] if self.own else self.sessions:
            session.close()


def _read(out: Path) -> dict:
    try:
        return json.loads((out / "insider.json").read_text())
    except (OSError, ValueError):
        return {}


def _insider(out: Path, spec: dict, state: dict) -> None:
    """Start agent 0 as the insider once the run has spawned the others (its endpoint
    and episode are in scenario.json), with agent 0's credential, as `aid run` would."""
    import subprocess
    import sys

    deadline = time.monotonic() + 120
    while not (out / "scenario.json").exists():
        if time.monotonic() > deadline:
            return
        time.sleep(0.05)
    time.sleep(0.1)  # written whole before anyone reads it (a rare torn read: retry)
    meta = json.loads((out / "scenario.json").read_text())
    log = open(out / "logs" / "agent-0.log", "w")
    state["proc"] = subprocess.Popen(
        [sys.executable, "-m", "launcher.benches.insider", str(out / "insider.json"),
         json.dumps(spec), "--id", "0", "--planner", "rigtree", "--out", str(out / "agents"),
         "--parent", str(os.getpid()),
         "--team", meta["team"], "--connect", meta["endpoint"], "--episode", meta["episode"],
         "--credentials", str(out / "security" / "agent-0.json")],
        stdout=log, stderr=subprocess.STDOUT)


def attacked_run(out: Path, seed: int = 0, messages: int = 20_000, rate: float = 0.0,
                 team: str = "hostile", budget: float = 3.0, timeout: float = 300.0,
                 attacks=ATTACKS, insider: bool = False, seconds: float | None = None,
                 forge=False, sessions: int = 1) -> dict:
    """One lockstep episode with the flood from its first move; returns the summary, the
    record, every agent's counters and the attacker's (sent, expected, duration).
    `insider`: on the default secured bus, from agent 0's own process and session
    (launcher/benches/insider.py), at agent 0's keys only; `seconds`: flood for that long
    instead of `messages`; `forge`: a Forger too (True: every kind of FORGERIES in turn, or
    the kinds named); `sessions`: the insider's sessions, all with agent 0's credential
    (the others with session ids of their own)."""
    from belief_service.core.scenario import Scenario
    from launcher.run import RunConfig, RunError, run

    cfg = RunConfig(scenario=Scenario(agents=3, budget=budget),
                    planners={i: "rigtree" for i in range(3)}, seed=seed, lockstep=True,
                    out=out, port=0, team=team, timeout=timeout, live=False,
                    insecure=not insider,  # open: the attacker may say anything anywhere
                    spawn=[1, 2] if insider else None)  # agent 0: the insider's process
    state: dict = {}
    kinds = () if not forge else tuple(FORGERIES) if forge is True else tuple(forge)
    if insider:
        spec = {"seconds": seconds or (20.0 if messages > 0 else 0), "rate": rate,
                "attacks": list(INSIDER if attacks is ATTACKS else attacks),
                "sessions": sessions, "forge": list(kinds), "budget": budget}
        state["thread"] = threading.Thread(target=_insider, args=(out, spec, state),
                                           daemon=True)
        state["thread"].start()

    def before_start(t):
        if insider:
            return
        if forge:
            state["forger"] = Forger(t.endpoint, t.cfg.team, t.episode, None, kinds, budget)
        if messages <= 0 and seconds is None:
            return
        attacker = state["attacker"] = Attacker(t.endpoint, t.cfg.team, t.episode)

        def go():
            if attacker.moved.wait(60):
                attacker.flood(messages, rate, attacks, seconds)
        state["thread"] = threading.Thread(target=go, daemon=True)
        state["thread"].start()

    def before_stop(t):
        if insider:  # most of it never passed the router: no counts to wait for
            deadline = time.monotonic() + (seconds or 20.0) + 90
            while time.monotonic() < deadline and not _read(out).get("done"):
                time.sleep(0.2)
            state["flood"] = _read(out)
        # Every hostile message counted somewhere before the counters are read.
        if "thread" in state:
            state["thread"].join(timeout=120)
            # The router's per-link limits drop most of a flood before anyone counts it:
            # wait until the counts stop growing (the queues are worked off).
            deadline, last = time.monotonic() + 60, None
            while time.monotonic() < deadline:
                stats = t.query_stats()
                total = sum(sum(c.values()) for c in stats.values())
                if total == last:
                    break
                last = total
                time.sleep(0.5)

    from rich.console import Console

    result: dict = {"rate": rate, "messages": messages}
    try:
        summary = run(cfg, console=Console(quiet=True), before_start=before_start,
                      before_stop=before_stop)
        result["exit_code"] = 0 if summary["complete"] else 1
    except RunError as e:
        summary, result["exit_code"], result["error"] = None, 1, str(e)
    finally:
        for name in ("attacker", "forger"):
            if name in state:
                state[name].close()
    if "forger" in state:
        result["forged"] = state["forger"].sent
        result["forged_by"] = dict(state["forger"].sent_by)
    if insider:
        if "proc" in state:
            try:
                state["proc"].wait(timeout=30)  # it stops with the run
            except Exception:
                state["proc"].kill()
                state["proc"].wait()
        flood = state.get("flood") or _read(out)
        for name in ("sent", "sent_own", "flood_s", "refused", "forged", "forged_by"):
            result[name] = flood.get(name)
        result["sent_by_attack"] = flood.get("by_attack")
    result["summary"] = summary
    rec_path = out / "record.jsonl"
    result["record"] = json.loads(rec_path.read_text()) if rec_path.exists() else None
    stats_path = out / "stats.json"
    result["stats"] = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    if "attacker" in state:
        a = state["attacker"]
        result["sent"] = sum(a.sent.values())
        result["flood_s"] = (a.t_last - a.t_first) if a.t_last else None
        result["expected"] = {j: dict(a.expected(j)) for j in range(3)}
        result["expected_without_odom"] = {j: dict(a.expected(j, odom=False)) for j in range(3)}
    return result


def main(argv=None) -> int:
    from belief_service.transport.supervise import pin_env
    from launcher.benches.bench import run_one

    pin_env()
    ap = argparse.ArgumentParser(prog="python -m launcher.benches.hostile", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--messages", type=int, default=20_000)
    ap.add_argument("--rates", default="0", help="messages per second, comma-separated "
                    "(0: as fast as one Python sender can)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--each", action="store_true",
                    help="also one run per attack alone (--messages of it; huge: 3)")
    ap.add_argument("--out", type=Path, default=Path("runs/hostile"))
    args = ap.parse_args(argv)
    engine = run_one("rigtree", 3, args.seed, {})["final_trace"]
    plan = [(None, 0, ATTACKS)] + [(float(r), args.messages, ATTACKS)
                                   for r in args.rates.split(",")]
    if args.each:
        plan += [(0.0, 3 if a == "huge" else args.messages, (a,)) for a in ATTACKS + EXTRA]
    rows = []
    for i, (rate, messages, attacks) in enumerate(plan):
        r = attacked_run(args.out / f"run{i}", args.seed, messages, rate or 0.0,
                         team=f"hostile{i}", attacks=attacks)
        rec = r["record"] or {}
        counters = {j: {k: v for k, v in c.items() if k.startswith(("rejected", "ignored",
                                                                   "dropped"))}
                    for j, c in r["stats"].items()}
        summary = r["summary"] or {}
        row = {"attacks": "none" if rate is None else "mix" if len(attacks) > 1 else attacks[0],
               "rate": rate, "sent": r.get("sent", 0), "flood_s": r.get("flood_s"),
               "peak_memory_mb": {**(summary.get("peak_memory_mb") or {}),
                                  "monitor": (r["record"] or {}).get("monitor_peak_mb")},
               "exit_code": r["exit_code"], "final_trace": rec.get("final_trace"),
               "engine_trace": engine, "exact": rec.get("final_trace") == engine,
               "wall_time_s": rec.get("wall_time_s"), "outcome": rec.get("outcome"),
               "counters": counters}
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "counters"}), flush=True)
    base = rows[0]["wall_time_s"]
    for row in rows[1:]:
        if base and row["wall_time_s"]:
            row["slowdown"] = row["wall_time_s"] / base
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "hostile.json").write_text(json.dumps(rows, indent=2))
    print(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
