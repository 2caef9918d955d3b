"""`aid spy`: a live, decoded view of the bus (like `ros2 topic hz` and `ros2 topic echo`).

`Spy` is the bookkeeping (per key: type, rate, bandwidth, latest message; liveliness
tokens joining and leaving) and knows nothing of zenoh, so it can be fed by hand in tests.
`watch` wires it to a session; `stats` reads every agent's stats queryable.
A payload that does not decode is counted and shown as malformed, with the codec's reason:
a spy that crashes on garbage would hide exactly what it is there to show.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import intent_proto as ip

WINDOW_S = 3.0  # rates and bandwidth over the last few seconds, so they fall when a key goes quiet
ECHO_BODY_CAP = 64 * 1024  # larger messages (rollouts, weights) are echoed as a summary only


# --- decoding and describing -------------------------------------------------------------------


def decode(payload: bytes) -> tuple[ip.Message | None, str, str]:
    """(message, "", "") or (None, reason, detail); never raises."""
    try:
        return ip.decode(payload), "", ""
    except ip.DecodeError as e:
        return None, e.reason, e.detail
    except Exception as e:  # the codec promises DecodeError only; a spy trusts no one
        return None, "invalid", repr(e)[:200]


def _xy(p) -> str:
    return f"({p[0]:.2f}, {p[1]:.2f})"


def describe(msg: ip.Message) -> str:
    """One short line for a message: what `ros2 topic echo` would make you scroll for."""
    if isinstance(msg, ip.Odom):  # d: travelled distance, left: remaining budget
        return (f"agent {msg.agent} at {_xy(msg.position)} d={msg.distance:.2f} "
                f"left={msg.remaining:.2f}{' done' if msg.done else ''} hb={msg.heartbeat}")
    if isinstance(msg, ip.Intent):
        return (f"agent {msg.agent} seq={msg.seq} mean {_xy(msg.mean)} "
                f"{len(msg.waypoints)} waypoints d={msg.distance:.2f}")
    if isinstance(msg, ip.MeasurementBatch):
        text = f"agent {msg.agent} seq={msg.seq} {len(msg.values)} points d={msg.distance:.2f}"
        it = msg.intent  # the decision's intent, sent in its batch
        return text if it is None else \
            f"{text}; intent mean {_xy(it.mean)} {len(it.waypoints)} waypoints"
    if isinstance(msg, ip.Score):
        return (f"trace {msg.trace:.2f} at team d={msg.distance:.2f} "
                f"({msg.measurements} measurements)")
    if isinstance(msg, ip.Control):
        return f"{msg.action} {msg.episode} seed {msg.seed} agents {msg.agents}"
    if isinstance(msg, ip.Rollout):
        return f"worker {msg.worker} seq {msg.seq} policy version {msg.version}"
    if isinstance(msg, ip.PolicyWeights):
        return f"version {msg.version}, {len(msg.tensors)} tensors"
    text = msg.model_dump_json()
    return text if len(text) <= 120 else text[:117] + "..."


def human_rate(bytes_per_s: float) -> str:
    for unit in ("B/s", "KB/s", "MB/s"):
        if bytes_per_s < 1000 or unit == "MB/s":
            return f"{bytes_per_s:.0f} {unit}" if unit == "B/s" else f"{bytes_per_s:.1f} {unit}"
        bytes_per_s /= 1000
    return ""  # unreachable


# --- the bookkeeping ---------------------------------------------------------------------------


@dataclass
class KeyStats:
    count: int = 0
    bytes: int = 0
    malformed: int = 0
    type: str = ""  # the type of the last well-formed message
    latest: str = ""  # describe() of the last payload, or its rejection
    latest_bad: bool = False
    reasons: dict[str, int] = field(default_factory=dict)
    recent: deque = field(default_factory=deque)  # (time, size) inside the window
    first: float = 0.0
    last: float = 0.0

    def rate(self, now: float) -> tuple[float, float]:
        """(messages/s, bytes/s) over the window, like `ros2 topic hz`: n-1 gaps in the span."""
        while self.recent and self.recent[0][0] < now - WINDOW_S:
            self.recent.popleft()
        if len(self.recent) < 2:
            return 0.0, 0.0
        span = self.recent[-1][0] - self.recent[0][0]
        if span <= 0:
            return 0.0, 0.0
        sizes = sum(s for _, s in list(self.recent)[1:])
        return (len(self.recent) - 1) / span, sizes / span


class Spy:
    """Thread-safe per-key statistics; zenoh callbacks feed it, the display reads it."""

    def __init__(self, keyexpr: str = "aid/**", clock=time.monotonic):
        self.keyexpr = keyexpr
        self.clock = clock
        self.t0 = clock()
        self.keys: dict[str, KeyStats] = {}
        self.alive: dict[str, float] = {}  # token -> when it joined
        self.left: dict[str, float] = {}  # token -> when it left
        self.lock = threading.Lock()

    def sample(self, key: str, payload: bytes) -> dict:
        """Account one payload; returns its event (for --echo and --json)."""
        now = self.clock()
        msg, reason, detail = decode(payload)
        with self.lock:
            ks = self.keys.setdefault(key, KeyStats(first=now))
            ks.count += 1
            ks.bytes += len(payload)
            ks.last = now
            ks.recent.append((now, len(payload)))
            if msg is None:
                ks.malformed += 1
                ks.reasons[reason] = ks.reasons.get(reason, 0) + 1
                ks.latest, ks.latest_bad = f"malformed: {reason}: {detail}", True
            else:
                ks.type, ks.latest, ks.latest_bad = type(msg).__name__, describe(msg), False
        event = {"event": "message", "t": round(now - self.t0, 4), "key": key,
                 "bytes": len(payload)}
        if msg is None:
            return {**event, "event": "malformed", "reason": reason, "detail": detail}
        event["type"] = type(msg).__name__
        if len(payload) <= ECHO_BODY_CAP:
            event["message"] = msg.model_dump(mode="json")
        event["summary"] = describe(msg)
        return event

    def liveliness(self, token: str, joined: bool) -> dict:
        now = self.clock()
        with self.lock:
            if joined:
                self.alive[token] = now
                self.left.pop(token, None)
            else:
                self.alive.pop(token, None)
                self.left[token] = now
        return {"event": "join" if joined else "leave", "t": round(now - self.t0, 4),
                "token": token}

    def summary(self, final: bool = False) -> dict:
        """Every key's numbers now: one --json summary line."""
        now = self.clock()
        with self.lock:
            keys = {}
            for key, ks in sorted(self.keys.items()):
                hz, bps = ks.rate(now)
                overall = (ks.count - 1) / (ks.last - ks.first) if ks.last > ks.first else 0.0
                keys[key] = {"type": ks.type or "malformed", "count": ks.count,
                             "rate_hz": round(hz, 3), "mean_rate_hz": round(overall, 3),
                             "bandwidth_Bps": round(bps, 1), "bytes": ks.bytes,
                             "malformed": ks.malformed, "reasons": dict(ks.reasons),
                             "latest": ks.latest}
            return {"event": "summary", "t": round(now - self.t0, 3), "final": final,
                    "keyexpr": self.keyexpr, "keys": keys, "alive": sorted(self.alive),
                    "left": sorted(self.left)}

    def table(self, endpoint: str = ""):
        """The live view: one row a key, then the liveliness tokens."""
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        s = self.summary()
        table = Table(title=f"aid spy {s['keyexpr']}  {endpoint}  {s['t']:.1f} s",
                      title_justify="left")
        for col, justify in (("key", "left"), ("type", "left"), ("msgs", "right"),
                             ("Hz", "right"), ("bandwidth", "right"), ("bad", "right"),
                             ("latest", "left")):
            table.add_column(col, justify=justify, overflow="fold" if col == "latest" else None)
        for key, k in s["keys"].items():
            bad = k["latest"].startswith("malformed")
            table.add_row(key, k["type"], str(k["count"]), f"{k['rate_hz']:.1f}",
                          human_rate(k["bandwidth_Bps"]),
                          Text(str(k["malformed"]), style="red" if k["malformed"] else ""),
                          Text(k["latest"], style="red" if bad else ""))
        alive = Text("alive: " + (", ".join(map(short_token, s["alive"])) or "none"))
        if s["left"]:
            alive.append("\nleft:  " + ", ".join(map(short_token, s["left"])), style="yellow")
        return Group(table, alive)


def short_token(token: str) -> str:
    """aid/<team>/alive/<role>/<id> -> <team>/<role>/<id>."""
    try:
        team, role, node = ip.keys.parse_alive_key(token)
    except ValueError:
        return token
    return f"{team}/{role}/{node}"


# --- on the bus --------------------------------------------------------------------------------


def open_session(connect: str, credentials=None):
    """A client session of the router at `connect` (scouting off, as every bus process),
    as the user of the credential file (the run's spy.json: read-only)."""
    from belief_service.transport import bus

    # It may watch training keys too: their rollouts and weights are that large.
    return bus.open_client(connect, credentials, max_message=bus.TRAIN_MAX_MESSAGE)


def check_keyexpr(keyexpr: str) -> str:
    """ValueError (one line) unless zenoh accepts the key expression."""
    import zenoh

    try:
        zenoh.KeyExpr(keyexpr)
    except zenoh.ZError as e:
        raise ValueError(str(e).split(" at /")[0]) from None
    return keyexpr


def watch(connect: str, keyexpr: str, team: str | None, duration: float | None,
          echo: bool, as_json: bool, interval: float = 1.0, out=None, console=None,
          credentials=None) -> Spy:
    """Subscribe to `keyexpr` and the liveliness tokens and show them until `duration`
    (None: until Ctrl-C). Callbacks only queue events; this thread does all the printing."""
    import zenoh

    from belief_service.transport import bus

    out = out or (lambda line: print(line, flush=True))  # flushed: readers follow live
    from launcher.latest_run import credential

    spy = Spy(keyexpr)
    events: queue.Queue = queue.Queue()
    session = open_session(connect, credential(connect, team, "spy", credentials))
    alive_key = ip.keys.alive_wildcard(team) if team else f"{ip.keys.ROOT}/*/alive/**"

    def on_sample(sample) -> None:
        events.put(spy.sample(str(sample.key_expr), bus.payload_bytes(sample)))

    def on_token(sample) -> None:
        joined = sample.kind == zenoh.SampleKind.PUT
        events.put(spy.liveliness(str(sample.key_expr), joined))

    subs = [session.declare_subscriber(keyexpr, on_sample),
            session.liveliness().declare_subscriber(alive_key, on_token, history=True)]
    if as_json:
        out(json.dumps({"event": "ready", "keyexpr": keyexpr, "connect": connect}))
    deadline = None if duration is None else time.monotonic() + duration
    live = None
    if not echo and not as_json:
        from rich.live import Live

        live = Live(spy.table(connect), console=console, refresh_per_second=4)
        live.start()
    try:
        next_summary = time.monotonic() + interval
        while deadline is None or time.monotonic() < deadline:
            timeout = min(0.1, max(0.0, next_summary - time.monotonic()))
            try:
                ev = events.get(timeout=timeout)
                if echo:
                    out(json.dumps(ev) if as_json else echo_line(ev))
                elif as_json and ev["event"] in ("join", "leave"):
                    out(json.dumps(ev))
            except queue.Empty:
                pass
            if time.monotonic() >= next_summary:
                next_summary += interval
                if live is not None:
                    live.update(spy.table(connect))
                elif as_json and not echo:
                    out(json.dumps(spy.summary()))
    except KeyboardInterrupt:
        pass  # Ctrl-C is how a spy without --duration ends
    finally:
        for s in subs:
            s.undeclare()
        session.close()
        if live is not None:
            live.update(spy.table(connect))
            live.stop()
            if not live.console.is_terminal:
                live.console.line()  # Live ends its last frame without a newline there
    if as_json:
        out(json.dumps(spy.summary(final=True)))
    elif echo:
        from rich.console import Console

        (console or Console()).print(spy.table(connect))
    return spy


def echo_line(ev: dict) -> str:
    t = f"[{ev['t']:9.3f}]"
    if ev["event"] == "message":
        return f"{t} {ev['key']}  {ev['type']}  {ev['summary']}"
    if ev["event"] == "malformed":
        return f"{t} {ev['key']}  MALFORMED {ev['reason']}: {ev['detail']}"
    return f"{t} {ev['event']} {ev['token']}"


# --- the stats queryables ----------------------------------------------------------------------


def stats(connect: str, team: str, timeout: float = 2.0, credentials=None) -> list[dict]:
    """Every agent's stats queryable: [{agent, key, counters}] or [{key, malformed...}]."""
    import zenoh

    from launcher.latest_run import credential

    session = open_session(connect, credential(connect, team, "spy", credentials))
    rows = []
    # Every reply, not the latest per key: a replier may answer on the query's wildcard key.
    every = zenoh.ConsolidationMode.NONE
    try:
        for reply in session.get(ip.keys.agent_wildcard(team, "stats"), timeout=timeout,
                                 target=zenoh.QueryTarget.ALL, consolidation=every):
            if reply.ok is None:
                rows.append({"key": "?", "error": str(reply.err.payload.to_bytes()[:200])})
                continue
            key = str(reply.ok.key_expr)
            msg, reason, detail = decode(reply.ok.payload.to_bytes())
            if not isinstance(msg, ip.Stats):
                reason = reason or "unexpected_type"
                rows.append({"key": key, "malformed": reason, "detail": detail})
            else:
                rows.append({"agent": msg.agent, "key": key, "counters": msg.counters})
    finally:
        session.close()
    return sorted(rows, key=lambda r: (r.get("agent", 1 << 30), r["key"]))


def stats_table(rows: list[dict], team: str):
    """One table: a row per counter, a column per agent (counters outnumber agents)."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    agents = [r for r in rows if "counters" in r]
    table = Table(title=f"aid spy --stats  team {team}  ({len(agents)} agents)",
                  title_justify="left")
    table.add_column("counter")
    for r in agents:
        table.add_column(f"agent {r['agent']}", justify="right")
    names = sorted({n for r in agents for n in r["counters"]})
    for n in names:
        table.add_row(n, *[str(r["counters"].get(n, 0)) for r in agents])
    problems = [f"{r['key']}: {r.get('malformed', 'error')} {r.get('detail', r.get('error'))}"
                for r in rows if "counters" not in r]
    return Group(table, Text("\n".join(problems), style="red")) if problems else table
