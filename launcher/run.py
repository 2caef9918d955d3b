"""`aid run`: one episode with every agent a separate process on the bus.

The launcher starts a zenoh router inside itself (or joins one with --connect), spawns the
world and the monitor as subprocesses and N agents forked from one fork server that has
warmed up their planners (never fork with a session open: a forked child's zenoh session
is broken; run_children.py), starts the episode with the control message once
every liveliness token is present, shows live progress, and writes a run directory:

    scenario.json   what was run (scenario, seed, planners, lockstep, command)
    logs/           one log per process
    agents/         each agent's track file (planning times, planned and executed paths)
    record.jsonl    the episode record, written by the monitor (docs/DESIGN.md format)
    stats.json      each agent's counters, from its stats queryable, before it is stopped
    summary.json    the summary printed at the end

Every child runs in its own process group; a finally block stops them all (control stop,
then SIGTERM, then SIGKILL), whatever ends the run: the end, an error, Ctrl-C or SIGTERM.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

import intent_proto as ip
from belief_service.core.scenario import Scenario
from belief_service.transport import auth, bus, supervise
from belief_service.transport.signing import Signer
from launcher.run_children import STOP_GRACE_S, Child, TeamChildren  # noqa: F401
from launcher.run_display import TeamDisplay
from launcher.run_report import print_summary, recorder_ready, summarize

ORDERS = ("sequential", "async")  # free-running decision orders (intent_proto Control.order)
# Every token must appear within STARTUP_S plus STARTUP_PER_CHILD_S per spawned process:
# 50 agents importing numpy, scipy and zenoh at once take over a minute on 2 cores.
STARTUP_S = 60.0
STARTUP_PER_CHILD_S = 2.0


@dataclass
class RunConfig:
    scenario: Scenario
    planners: dict[int, str]  # spec per agent id
    seed: int = 0
    lockstep: bool = False
    order: str = "sequential"  # free-running order: sequential | async (ignored in lockstep)
    order_deadline: float = 2.0  # seconds an agent waits for the peers before it
    out: Path | None = None
    port: int = bus.DEFAULT_PORT  # 0: a free one
    connect: str | None = None  # join this router instead of starting one
    team: str = "aid"
    timeout: float = 600.0
    spawn: list[int] | None = None  # agent ids to spawn here (None: all); others join by hand
    live: bool = True  # rich live progress
    record: Path | None = None  # MCAP file: a recorder child records the team
    foxglove: int | None = None  # port: the recorder child serves Foxglove there (0: any)
    insecure: bool = False  # an open bus: no identities, no access control
    security: Path | None = None  # a security directory to use (default: one made per run)
    listen: list[str] = field(default_factory=list)  # more router endpoints (tls/ for hosts)
    command: list[str] = field(default_factory=lambda: list(sys.argv))


class RunError(RuntimeError):
    pass


class TeamBusy(RunError):
    """The team name is already in use on that router (another launch is live)."""


class Team(TeamChildren, TeamDisplay):
    """The launcher's side of one bus run."""

    def __init__(self, cfg: RunConfig):
        self.cfg = cfg
        n = cfg.scenario.agents
        self.n = n
        self.run_dir = cfg.out or Path("runs") / time.strftime(f"run-%Y%m%d-%H%M%S-s{cfg.seed}")
        self.children: list[Child] = []
        self.session: zenoh.Session | None = None
        self.counters = ip.RejectCounter()
        self.lock = threading.Lock()
        self.score_raw = None  # latest payloads, decoded only when drawn (4 Hz), so that a
        self.odom_raw: dict[int, zenoh.ZBytes] = {}  # flood here cannot slow the router's process
        self.episode = f"{cfg.team}-s{cfg.seed}-{int(time.time() * 1000)}"
        self.entities: list = []  # subscribers, undeclared at close
        self.alive: bus.Liveliness | None = None
        self.control: zenoh.Publisher | None = None
        self.token: zenoh.LivelinessToken | None = None
        self.endpoint = ""  # the router the children connect to, once open
        self.t_start: float | None = None  # when the start message went out
        self.security: Path | None = None  # the run's identities (None: --insecure)
        # The world signs every measurement with this run's key; the start message carries
        # its public half, so every peer can check a batch's values.
        self.signer = Signer()

    def credential(self, user: str) -> Path | None:
        """The credential file of one process of the run (None on an --insecure bus)."""
        return None if self.security is None else self.security / f"{user}.json"

    def make_security(self) -> None:
        """The run's identities: the given directory (made for this team, by hand or by
        an earlier run) or a new one in the run directory, with TLS for tls/ endpoints."""
        cfg = self.cfg
        if cfg.insecure:
            return
        if cfg.connect and cfg.security is None:
            raise auth.AuthError("joining a router (--connect) needs the security directory "
                                 "it was started with (its users and policy): give "
                                 "--security DIR, or --insecure for an open bus")
        if cfg.security is not None:
            m = auth.meta(cfg.security)
            if m.get("team") != cfg.team or m.get("agents", 0) < self.n:
                raise auth.AuthError(f"{cfg.security} was made for team {m.get('team')!r} "
                                     f"with {m.get('agents')} agents, not team {cfg.team!r} "
                                     f"with {self.n}")
            self.security = Path(cfg.security)
            return
        hosts = [e.split("/", 1)[1].rsplit(":", 1)[0].strip("[]") for e in cfg.listen
                 if e.startswith("tls/")]
        self.security = auth.make(self.run_dir / "security", cfg.team, self.n, hosts=hosts)

    # --- bus ---------------------------------------------------------------------------------

    def open(self) -> None:
        """Start the router (or join --connect) before anything else: a busy port fails
        here, with nothing spawned yet."""
        cfg = self.cfg
        self.make_security()
        self.session, self.endpoint = supervise.open_bus(
            cfg.connect, cfg.port, credentials=self.credential("launcher"),
            security=self.security, listen=cfg.listen)
        self.claim_team()
        self.alive = bus.Liveliness(self.session, cfg.team)
        self.entities = [
            self.session.declare_subscriber(ip.keys.score(cfg.team), self._on_score),
            self.session.declare_subscriber(ip.keys.agent_wildcard(cfg.team, "odom"),
                                            self._on_odom),
        ]
        self.control = bus.publisher(self.session, ip.keys.control(cfg.team), "control")

    def _tokens(self) -> set[tuple[str, int]]:
        found = set()
        for reply in self.session.liveliness().get(ip.keys.alive_wildcard(self.cfg.team),
                                                   timeout=1.0):
            if reply.ok is not None:
                try:
                    found.add(ip.keys.parse_alive_key(str(reply.ok.key_expr))[1:])
                except ValueError:
                    pass
        return found

    def claim_team(self) -> None:
        """TeamBusy if another launch already holds the team on this router: its
        launcher, world or monitor, or an agent we would spawn. Agents started by hand for
        us (--spawn-agents) may be there first. Two launches at the same instant both see
        each other's launcher token and both refuse."""
        cfg, mine = self.cfg, os.getpid()
        ours = set(range(self.n)) if cfg.spawn is None else set(cfg.spawn)

        def clash(tokens):
            return sorted(f"{role} {i}" for role, i in tokens
                          if role in ("world", "monitor") or (role == "launcher" and i != mine)
                          or (role == "agent" and i in ours))

        live = clash(self._tokens())
        if not live:
            self.token = self.session.liveliness().declare_token(
                ip.keys.alive(cfg.team, "launcher", mine))
            live = clash(self._tokens())
        if live:
            raise TeamBusy(f"team {cfg.team!r} is already live on {self.endpoint} "
                           f"({', '.join(live)}): choose another --team")

    def check_children(self, allowed: set[str] = frozenset()) -> None:
        """RunError naming a child that exited (unless its name is allowed to)."""
        for c in self.children:
            if c.name not in allowed and c.proc.poll() is not None:
                tail = c.log.read_text().strip().splitlines()[-3:] if c.log.exists() else []
                raise RunError(f"{c.name} exited with {c.proc.returncode} (log {c.log}): "
                               + " | ".join(tail))


    def wait_ready(self) -> None:
        # Agents started by hand on other machines may take longer than spawned ones.
        timeout = (STARTUP_S + STARTUP_PER_CHILD_S * len(self.children)
                   if self.cfg.spawn is None else self.cfg.timeout)
        missing = self.alive.wait_for(self.expected(), timeout, self.check_children)
        if missing:
            names = ", ".join(f"{r} {i}" for r, i in sorted(missing))
            raise RunError(f"no liveliness token from {names} within {timeout:.0f} s")

    def start(self) -> None:
        cfg = self.cfg
        self.t_start = time.monotonic()
        self.control.put(ip.encode(ip.Control(
            action="start", episode=self.episode, seed=cfg.seed,
            scenario=cfg.scenario.model_dump(), agents=self.n, lockstep=cfg.lockstep,
            order=cfg.order, order_deadline=cfg.order_deadline, planners=cfg.planners,
            world_key=self.signer.public_hex)))

    def wait_done(self, on_tick=None) -> dict:
        """Until the monitor has written the record and exited; returns the record."""
        monitor = self.child("monitor")
        deadline = self.t_start + self.cfg.timeout
        while monitor.proc.poll() is None:
            if time.monotonic() > deadline:
                raise RunError(f"the episode did not finish within --timeout "
                               f"{self.cfg.timeout:g} s{self._stop_for_record()}")
            self.check_children(allowed={c.name for c in self.children
                                         if c.name.startswith("agent-")}
                                | {"monitor", "recorder"})
            if on_tick is not None:
                on_tick()
            time.sleep(0.1)
        path = self.run_dir / "record.jsonl"
        if not path.exists():
            raise RunError(f"the monitor exited with {monitor.proc.returncode} and wrote no "
                           f"record (log {monitor.log})")
        return json.loads(path.read_text().splitlines()[0])

    def _stop_for_record(self) -> str:
        """Stop the episode and let the monitor write its (incomplete) record; returns
        what it says, for the error message."""
        self.send_stop()
        supervise.wait(self.child("monitor").proc, STOP_GRACE_S)
        try:
            record = json.loads((self.run_dir / "record.jsonl").read_text().splitlines()[0])
        except (OSError, ValueError, IndexError):
            return ""
        return ": " + "; ".join(record.get("outcome") or ["no reason recorded"])

    def query_stats(self) -> dict[int, dict]:
        """Every live agent's counters, from its stats queryable."""
        return query_stats(self.session, self.cfg.team, range(self.n))

    def collect_stats(self) -> dict[int, dict]:
        """query_stats into stats.json (agents linger after the episode for this)."""
        stats = self.query_stats()
        (self.run_dir / "stats.json").write_text(json.dumps(stats, indent=2, sort_keys=True))
        return stats

    def send_stop(self) -> None:
        """The stop message; only a stop naming our episode is obeyed."""
        if self.control is not None and not self.session.is_closed():
            try:
                self.control.put(ip.encode(ip.Control(
                    action="stop", episode=self.episode, seed=self.cfg.seed,
                    scenario=self.cfg.scenario.model_dump(), agents=self.n)))
            except Exception:
                pass  # the children still get SIGTERM in stop()

    def close(self) -> None:
        for e in [*self.entities, self.alive, self.control, self.token]:
            if e is not None:
                e.undeclare()
        if self.session is not None:
            self.session.close()

def query_stats(session, team: str, agents) -> dict[int, dict]:
    counters = ip.RejectCounter()
    stats = {}
    for i in agents:
        for reply in session.get(ip.keys.stats(team, i), timeout=2.0):
            if reply.ok is not None:
                msg = ip.safe_decode(reply.ok.payload.to_bytes(), ip.Stats, counters)
                if msg is not None:
                    stats[i] = msg.counters
    return stats


def _raise_interrupt(*_):
    raise KeyboardInterrupt


def run(cfg: RunConfig, console=None, before_start=None, before_stop=None) -> dict:
    """One bus episode; returns the summary. SIGTERM is handled like Ctrl-C: every child
    is stopped before this returns or raises. Hooks for tests and tools: `before_start(team)`
    runs once every token is present, `before_stop(team)` after the record is written,
    while the agents still linger."""
    from rich.console import Console
    from rich.live import Live

    console = console or Console()
    team = Team(cfg)
    # Installed explicitly: a shell starts background jobs with SIGINT ignored.
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        if cfg.insecure:
            console.print("[bold red]WARNING: --insecure: an open bus. Any process that "
                          "reaches the router may publish as any agent, stop the episode "
                          "or read the ground truth.[/]")
        team.open()
        if team.security is not None:
            console.print(f"read-only: aid spy --connect {team.endpoint} --credentials "
                          f"{team.credential('spy')}  (aid swap: --credentials "
                          f"{team.credential('operator')})")
        team.spawn()
        team.wait_ready()
        if cfg.foxglove is not None:  # where to point Foxglove (the port may be any)
            console.print(recorder_ready(team.child("recorder").log))
        if before_start is not None:
            before_start(team)
        team.start()
        if cfg.live:
            with Live(team.progress(), console=console, refresh_per_second=4,
                      transient=True) as live:
                record = team.wait_done(lambda: live.update(team.progress()))
        else:
            record = team.wait_done()
        if before_stop is not None:
            before_stop(team)
        stats = team.collect_stats()
        summary = summarize(team, record, stats)
        summary["peak_memory_mb"] = team.peak_memory_mb()
        summary["shared_memory_mb"] = team.shared_memory_mb()
        (team.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    finally:
        # No second Ctrl-C may cut the cleanup short.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        try:
            team.stop()
            team.close()
        finally:
            signal.signal(signal.SIGINT, old_int)
            signal.signal(signal.SIGTERM, old_term)
    print_summary(summary, console)
    if cfg.record is not None or cfg.foxglove is not None:
        rec = team.child("recorder")
        what = f"recording: {cfg.record}" if cfg.record is not None else "foxglove view"
        console.print(f"{what} (recorder exit {rec.proc.returncode}, log {rec.log})")
    return summary
