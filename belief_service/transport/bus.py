"""Shared zenoh helpers for the bus processes (world, monitor, agent node, launcher).

Only the bus processes import this module; the science core never imports zenoh.

What we measured with eclipse-zenoh 1.10 and therefore always do here:
- multicast scouting off and explicit tcp/127.0.0.1 endpoints (peer mode would otherwise
  listen on every interface and find strangers on the LAN);
- agents are *clients* of the launcher's router (a router does not relay between peers);
- liveliness lease 2 s instead of 10 s, so a dead process is noticed quickly;
- BLOCK congestion control for measurements, intents and control (DROP lost 14-38% of
  1 KB messages under load on loopback), DROP for odometry and score (a newer one follows);
- sessions are closed explicitly (a declared callback subscriber keeps a process alive).
"""

from __future__ import annotations

import json
import socket
import threading
import time

import zenoh

from belief_service.transport import auth
from belief_service.transport.peers import (  # noqa: F401  (one value for every process)
    HANG_S,
    HEARTBEAT_S,
    heartbeat_s,
)
from intent_proto import keys

DEFAULT_PORT = 7447
LEASE_MS = 2000
# A router joined to other machines' routers (tls/ links) announces a longer lease, so a
# short partition (a few seconds) delays the traffic between them instead of cutting the
# link, which would take every token of the other side with it. Its own clients still
# announce 2 s, so it notices a dead local process as fast as before.
ROUTER_LINK_LEASE_MS = 10_000
# zenoh's own cap on a message it takes in (transport/link/rx/max_message_size), so that an
# oversize payload is dropped on arrival instead of being reassembled and delivered to every
# subscriber (a 50 MB one once reached them all before the codec refused it). Measured on
# 1.10: a router with the cap delivers nothing over it. Training carries rollouts and
# weights of up to 64 MiB.
# Team messages: the codec's 64 KiB cap plus room for zenoh's own headers, so that a
# larger payload (an insider's 100 KB envelopes) is dropped on arrival at the router and
# costs no receiver its copy.
TEAM_MAX_MESSAGE = 80 << 10
TRAIN_MAX_MESSAGE = (64 << 20) + (1 << 20)
# An agent's own messages (odometry, batches, intents) are a few KB; past AGENT_WIRE_CAP
# every router drops one on arrival (zenoh's low-pass filter): a receiver's zenoh session
# grew ~40 MB, whatever its callback did, while taking an insider's ~60 KB envelopes.
AGENT_WIRE_CAP = 32 << 10
AGENT_PUT_KINDS = ("odom", "measurements", "intent")
# Every router limits what each client link may put on one agent's key of a kind (zenoh's
# ingress downsampling, per link and rule): a flood from one session, even with an agent's
# real credential, reaches no one past one message a millisecond there, while an honest
# agent puts one batch, one intent and one odometry message a decision (a world query
# apart) and 4 heartbeats a second. A rule an agent id (the first LIMITED_AGENTS), so that
# a link carrying many agents (aid replay) is limited per agent. Only tcp/ links: another
# machine's router (tls/) carries many agents' traffic and enforces this on its own clients.
AGENT_HZ = 1000.0
CONTROL_HZ = 50.0
LIMITED_AGENTS = 128
# Queries too, on the keys an insider could flood to take a process's CPU: agent i's
# measurement queryable at the world (every agent's moves wait on the world) and its
# history queryable (each peer answers there). Downsampling passes a query only if the
# last one of its link and key passed QUERY_HZ ago or more: an agent waits for the world's
# answer before it asks again, and a peer asks one agent's history once a batch or once
# a second (transport/reorder.py), so an honest asker meets the limit only when it asks
# one peer for an intent and a batch within the same millisecond, and then asks again.
QUERY_HZ = 1000.0
QUERIED_KINDS = ("world/measure/{i}", "agent/{i}/history")


def _ingress_rules() -> list[dict]:
    rules = [{"key_expr": f"{keys.ROOT}/*/control", "freq": CONTROL_HZ}]
    rules += [{"key_expr": f"{keys.ROOT}/*/agent/{i}/{kind}", "freq": AGENT_HZ}
              for i in range(LIMITED_AGENTS) for kind in AGENT_PUT_KINDS]
    return rules


def _query_rules() -> list[dict]:
    return [{"key_expr": f"{keys.ROOT}/*/{kind.format(i=i)}", "freq": QUERY_HZ}
            for i in range(LIMITED_AGENTS) for kind in QUERIED_KINDS]


# Congestion control per key kind (docs/DESIGN.md "Bus").
BLOCK = zenoh.CongestionControl.BLOCK
DROP = zenoh.CongestionControl.DROP
CONGESTION = {"measurements": BLOCK, "intent": BLOCK, "control": BLOCK,
              "odom": DROP, "score": DROP}


class BusError(RuntimeError):
    """A session could not be opened (busy port, no router there, ...)."""


def endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{port}"


def config(mode: str, listen: list[str] | None = None, connect: list[str] | None = None,
           max_message: int = TEAM_MAX_MESSAGE) -> zenoh.Config:
    """A zenoh config with scouting off, explicit endpoints and a 2 s lease (a router with
    tls/ links to other routers: ROUTER_LINK_LEASE_MS)."""
    lease = LEASE_MS
    if mode == "router" and any(e.startswith("tls/") for e in [*(listen or []),
                                                               *(connect or [])]):
        lease = ROUTER_LINK_LEASE_MS
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(listen or []))
    c.insert_json5("connect/endpoints", json.dumps(connect or []))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/link/tx/lease", str(lease))
    c.insert_json5("transport/link/rx/max_message_size", str(max_message))
    if mode == "router":
        c.insert_json5("low_pass_filter", json.dumps([{
            "id": "agent-size", "flows": ["ingress"], "messages": ["put"],
            "key_exprs": [f"{keys.ROOT}/*/agent/*/{k}" for k in AGENT_PUT_KINDS],
            "size_limit": AGENT_WIRE_CAP}]))
        c.insert_json5("downsampling", json.dumps([
            {"id": "team-ingress", "flows": ["ingress"], "messages": ["put"],
             "link_protocols": ["tcp"], "rules": _ingress_rules()},
            {"id": "team-queries", "flows": ["ingress"], "messages": ["query"],
             "link_protocols": ["tcp"], "rules": _query_rules()}]))
    return c


def open_client(connect: str, credentials=None, max_message: int = TEAM_MAX_MESSAGE,
                zid: str | None = None) -> zenoh.Session:
    """A client session of the router at `connect` (e.g. tcp/127.0.0.1:7447), as the
    user of the credential file `credentials` (None: no identity, an --insecure bus),
    with the session id the credential names (an agent's) or `zid`."""
    c = config("client", connect=[connect], max_message=max_message)
    if credentials is not None:
        try:
            auth.apply_client(c, auth.load_credential(credentials), zid)
        except auth.AuthError as e:
            raise BusError(str(e)) from None
    try:
        return zenoh.open(c)
    except zenoh.ZError as e:
        why = first_line(e)
        # A refused login looks the same as no router.
        why += (f" (no router there, or it refused the credential {credentials})"
                if credentials is not None else
                " (no router there, or it wants a login: --credentials FILE)")
        raise BusError(f"cannot connect to a zenoh router at {connect}: {why}") from None


def open_router(port: int, host: str = "127.0.0.1", security=None,
                listen: list[str] = (), connect: list[str] = (),
                max_message: int = TEAM_MAX_MESSAGE) -> zenoh.Session:
    """A router session listening on tcp/host:port (and `listen`), joined to the routers
    at `connect`; with `security` (a directory of belief_service.transport.auth) it authenticates
    every client and enforces the run's policy. BusError if a port is busy."""
    c = config("router", listen=[endpoint(port, host), *listen], connect=list(connect),
               max_message=max_message)
    if security is not None:
        try:
            auth.apply_router(c, security)
        except auth.AuthError as e:
            raise BusError(str(e)) from None
    try:
        return zenoh.open(c)
    except zenoh.ZError as e:
        raise BusError(first_line(e)) from None


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def port_busy(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def first_line(error: Exception) -> str:
    return str(error).strip().splitlines()[0][:300] if str(error).strip() else repr(error)


def publisher(session: zenoh.Session, key: str, kind: str) -> zenoh.Publisher:
    """A publisher with the congestion control of its key kind."""
    return session.declare_publisher(key, congestion_control=CONGESTION[kind])


# A wait that saw no progress for this long asks the senders again for what it misses
# (TeamStream.missing): a message lost to a flood costs a round trip, not the episode.
ASK_AGAIN_S = 1.0
# Sooner while a flood reaches us (the stream saw one within HANG_S): an insider flooding
# its own link shares the router's per-key limit with its real batches, so one is lost
# every few decisions, and each would cost the whole team a second.
ASK_FLOODED_S = 0.2


def ask_after(stream) -> float:
    """How long a wait without progress lasts before it asks again."""
    now = time.monotonic()
    last = max([stream.flooded, *stream.refused_from.values()])
    return ASK_FLOODED_S if now - last < HANG_S else ASK_AGAIN_S


def ask_again(session: zenoh.Session, team: str, stream, counters, only=None) -> None:
    """Ask each peer's history queryable for what `stream` still misses from it (from the
    peers in `only`, where given); the answers (the payloads as first sent) go through the
    stream's door like any message. A second ask of one peer (its intent, then its batch)
    waits out the router's query limit of that key (QUERY_HZ), or the router drops it."""
    asked: dict[int, float] = {}
    for agent, kind, seq in stream.missing():
        if only is None or agent in only:
            if agent in asked:
                time.sleep(max(0.0, asked[agent] + 1.5 / QUERY_HZ - time.monotonic()))
            ask_for(session, team, stream, counters, agent, kind, seq)
            asked[agent] = time.monotonic()


def ask_for(session: zenoh.Session, team: str, stream, counters, agent: int, kind: str,
            seq: int) -> None:
    """Ask agent `agent`'s history queryable for its `kind` message `seq`, once; the
    answer goes through `stream`'s door (a stream holding later batches asks this way at
    once: TeamStream.ask)."""
    counters.count(f"asked.{kind}")

    def answer(reply) -> None:
        if reply.ok is not None:
            stream.offer(keys.agent_key(team, agent, kind), reply.ok.payload, asked=True)

    session.get(keys.history(team, agent), answer, payload=f"{kind}:{seq}".encode(),
                timeout=2.0)


def ask_ahead(session: zenoh.Session, team: str, stream, counters, waited,
              asked: dict[int, int]) -> None:
    """Ask each flooded peer in `waited` for what we miss from it (its next batch) before
    it is lost, once per batch (`asked`: agent -> the batch asked for). Its history
    answers when it sends it (belief_service/transport/history.py): a flood on its own
    link shares the router's per-key limit with its real batches, and each one lost cost
    a stall of ask_after."""
    fresh = {j for j in waited if stream.flooding(j) and asked.get(j) != stream.peers[j].batches}
    if fresh:
        counters.count("asked.ahead", len(fresh))
        asked.update((j, stream.peers[j].batches) for j in fresh)
        ask_again(session, team, stream, counters, only=fresh)


def asker(session: zenoh.Session, team: str, stream, counters):
    """`stream.ask`: ask_for on this session."""
    return lambda agent, kind, seq: ask_for(session, team, stream, counters, agent, kind, seq)


def parse_history_request(payload: bytes) -> tuple[str, int] | None:
    """`kind:seq` of a history query (None: not one)."""
    kind, _, seq = payload.decode("ascii", "replace").partition(":")
    if kind not in ("measurements", "intent") or not seq.isdecimal() or len(seq) > 19:
        return None
    return kind, int(seq)


def payload_bytes(sample) -> bytes:
    """The raw payload of a Sample or Query (b'' if a query carries none)."""
    p = sample.payload
    return p.to_bytes() if p is not None else b""


class Liveliness:
    """Tracks the team's liveliness tokens (`aid/<team>/alive/<role>/<id>`).

    `alive` holds (role, id) of the tokens present now; `gone` those that were present and
    disappeared (a dead process, or one whose lease ran out).
    """

    def __init__(self, session: zenoh.Session, team: str, on_change=None):
        self.alive: set[tuple[str, int]] = set()
        self.gone: set[tuple[str, int]] = set()
        self._lock = threading.Lock()
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_wildcard(team), self._event, history=True)

    def _event(self, sample: zenoh.Sample) -> None:
        try:
            _, role, node = keys.parse_alive_key(str(sample.key_expr))
        except ValueError:
            return  # not one of ours: nothing to track
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add((role, node))
                self.gone.discard((role, node))
            else:
                self.alive.discard((role, node))
                self.gone.add((role, node))
        if self._on_change is not None:
            self._on_change()

    def is_alive(self, role: str, node: int) -> bool:
        with self._lock:
            return (role, node) in self.alive

    def died(self, role: str, node: int) -> bool:
        with self._lock:
            return (role, node) in self.gone

    def wait_for(self, expected: set[tuple[str, int]], timeout: float,
                 check=None) -> set[tuple[str, int]]:
        """Wait until every expected token is present; returns the missing ones (empty on
        success). `check()` is called while waiting and may raise to give up early."""
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                missing = expected - self.alive
            if not missing or time.monotonic() > deadline:
                return missing
            if check is not None:
                check()
            time.sleep(0.02)

    def undeclare(self) -> None:
        self._sub.undeclare()


def stop_event(parent: int | None = None) -> threading.Event:
    """An Event set by SIGTERM/SIGINT, or when the process `parent` (the launcher) goes
    away, so that a child of a launcher that was SIGKILLed does not linger: when it is
    gone, or when this process's own parent changes (an agent forked by the launcher's
    fork server is its child, and the server exits with the launcher)."""
    import os
    import signal

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if parent:
        first = os.getppid()

        def gone() -> bool:
            try:
                os.kill(parent, 0)
            except ProcessLookupError:
                return True
            except PermissionError:
                pass  # alive, another user's
            return os.getppid() != first

        def watch():
            while not stop.wait(0.5):
                if gone():
                    stop.set()
        threading.Thread(target=watch, daemon=True, name="parent-watch").start()
    return stop


def common_args(parser) -> None:
    """The arguments every bus process takes."""
    parser.add_argument("--team", default="aid", help="team name (key prefix aid/<team>/)")
    parser.add_argument("--connect", default=endpoint(DEFAULT_PORT),
                        help="router endpoint, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--credentials", default=None,
                        help="this process's credential file (mode 0600; the launcher "
                             "makes one a process) [default: none, an --insecure bus]")
    parser.add_argument("--parent", type=int, default=None,
                        help="exit when this process (the launcher) is gone")
    parser.add_argument("--episode", default=None,
                        help="the only episode id to accept control for (the launcher "
                             "passes it; by hand: the first start)")


def main(argv=None) -> int:
    """A standalone router, one per machine for multi-machine runs:

        python -m belief_service.transport.bus --security DIR --listen tcp/127.0.0.1:7447 \
            --listen tls/10.0.0.2:7448 --connect tls/10.0.0.1:7448
    """
    import argparse

    parser = argparse.ArgumentParser(prog="python -m belief_service.transport.bus",
                                     description="A zenoh router for the AID bus.")
    parser.add_argument("--listen", action="append", default=None,
                        help=f"endpoint to listen on (repeatable) [default: "
                             f"{endpoint(DEFAULT_PORT)}]")
    parser.add_argument("--connect", action="append", default=[],
                        help="another machine's router to connect to (repeatable)")
    parser.add_argument("--security", default=None,
                        help="the run's security directory (python -m "
                             "belief_service.transport.auth): clients must log in, the policy "
                             "applies, routers use TLS")
    parser.add_argument("--insecure", action="store_true",
                        help="an open bus: anyone who reaches it may publish anything")
    args = parser.parse_args(argv)
    if (args.security is None) == (not args.insecure):
        parser.error("give --security DIR, or --insecure for an open bus")
    if args.insecure:
        print("router: WARNING --insecure: no authentication, no access control", flush=True)
    listen = args.listen or [endpoint(DEFAULT_PORT)]
    stop = stop_event()
    c = config("router", listen=listen, connect=args.connect)
    try:
        if args.security is not None:
            auth.apply_router(c, args.security)
        session = zenoh.open(c)
    except (zenoh.ZError, auth.AuthError) as e:
        print(f"router: {first_line(e)}", flush=True)
        return 2
    print(f"router listening on {', '.join(listen)}", flush=True)
    while not stop.wait(0.5):
        pass
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
