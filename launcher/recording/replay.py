"""`aid replay FILE.mcap`: the recorded bus payloads published again on their keys.

Every payload of the file's raw channels (launcher.recording.mcap_io) goes out byte for byte, at its
recorded log time relative to the first (divided by `rate`), with the congestion control
of its key kind, so `aid spy`, a monitor or another recorder see the run again. It goes out
under a team name of its own (`<recorded team>-replay` unless told otherwise), so that a
recording never lands on a live team by accident; the replay user of a security directory
may publish only there (belief_service.transport.auth).

A recording is untrusted input. Before the bus is opened the whole file is checked and
nothing is published if any part fails: every record's size and every message's against
the bus cap before it is read whole (launcher.recording.mcap_scan), the CRCs, and every topic, which
must be a concrete key of one team (no wildcard, no empty chunk, no `?`): a wildcard
topic once stopped a live run. A gap between messages is capped (`max_gap`) and the
caps are reported, so a forged timestamp cannot hold the replay for centuries.
"""

from __future__ import annotations

import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from intent_proto import keys
from launcher.recording.mcap_io import RecordingError, read_raw

MAX_GAP_S = 5.0  # the longest wait between two messages, after the rate
_CHUNK = re.compile(r"[A-Za-z0-9_.-]+")  # one chunk of a concrete key we publish on


@dataclass
class Plan:
    """What a replay publishes: (key, seconds after the previous message, payload)."""

    messages: list[tuple[str, float, bytes]]
    source_team: str | None
    team: str | None
    capped: int = 0  # gaps cut to max_gap
    longest_gap_s: float = 0.0  # the longest recorded gap, before the cap and the rate

    def describe(self, max_gap: float) -> str:
        cap = (f"; {self.capped} gap(s) capped to {max_gap:g} s (the longest recorded: "
               f"{self.longest_gap_s:.3g} s)" if self.capped else "")
        onto = f" onto team {self.team!r}" if self.team != self.source_team else ""
        return f"replaying {len(self.messages)} messages of team {self.source_team!r}{onto}{cap}"


def _kind(key: str) -> str:
    from belief_service.transport import bus

    last = key.rsplit("/", 1)[-1]
    return last if last in bus.CONGESTION else "control"  # the rest: BLOCK, nothing lost


def check_topic(topic: str) -> str:
    """The team of a recorded topic `aid/<team>/...`; ValueError saying what is wrong with
    it otherwise (it must be a concrete key: zenoh would publish a wildcard as one)."""
    if not topic:
        raise ValueError("an empty topic")
    chunks = topic.split("/")
    if "" in chunks:
        raise ValueError("an empty chunk (a leading, trailing or double '/')")
    bad = next((c for c in chunks if not _CHUNK.fullmatch(c)), None)
    if bad is not None:
        raise ValueError(f"chunk {bad!r} is not a concrete key chunk (letters, digits, "
                         "'_', '-', '.'; no wildcard, '$', '?' or '#')")
    if len(chunks) < 3 or chunks[0] != keys.ROOT:
        raise ValueError(f"not a team key {keys.ROOT}/<team>/...")
    keys.check_team(chunks[1])
    return chunks[1]


def load(path: Path, keyexpr: str | None = None, team: str | None = None, rate: float = 1.0,
         max_gap: float = MAX_GAP_S) -> Plan:
    """The recording's payloads (those whose key matches `keyexpr`), checked whole, on the
    keys of `team` (None: `<recorded team>-replay`). RecordingError naming the file (and
    the message) if any part of it cannot be replayed."""
    from belief_service.transport import bus
    from launcher.recording.mcap_scan import ScanError, scan

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    try:
        scan(path, max_message=bus.TEAM_MAX_MESSAGE)
    except ScanError as e:
        raise RecordingError(str(e)) from None
    messages = read_raw(path)
    source = None
    for n, (topic, *_rest) in enumerate(messages, 1):
        try:
            recorded = check_topic(topic)
        except ValueError as e:
            raise RecordingError(f"{path}: message {n} has topic {topic!r}: {e}") from None
        if source is not None and recorded != source:
            raise RecordingError(f"{path}: message {n} is of team {recorded!r}, the first of "
                                 f"team {source!r}: a recording of one team is replayed")
        source = recorded
    if keyexpr is not None:
        import zenoh

        want = zenoh.KeyExpr(keyexpr)
        messages = [m for m in messages if want.intersects(zenoh.KeyExpr(m[0]))]
    target = team if team is not None else (f"{source}-replay" if source else None)
    plan = Plan([], source, target)
    previous = None
    for topic, log_ns, _pub, data in messages:
        gap = 0.0 if previous is None else max(log_ns - previous, 0) / 1e9
        previous = log_ns
        plan.longest_gap_s = max(plan.longest_gap_s, gap)
        wait = gap / rate
        if wait > max_gap:
            plan.capped += 1
            wait = max_gap
        rest = topic.split("/", 2)[2]
        plan.messages.append((f"{keys.ROOT}/{target}/{rest}", wait, data))
    return plan


def replay(plan: Plan, session, loop: bool = False, stop: threading.Event | None = None,
           on_message=None) -> int:
    """Publish a `load`-ed plan on `session` with its timing; returns how many went out."""
    from belief_service.transport import bus

    stop = stop or threading.Event()
    publishers = {}
    sent = 0
    try:
        while plan.messages and not stop.is_set():
            due = time.monotonic()
            for key, wait, data in plan.messages:
                due += wait
                delay = due - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    return sent
                pub = publishers.get(key)
                if pub is None:
                    pub = publishers[key] = bus.publisher(session, key, _kind(key))
                pub.put(data)
                sent += 1
                if on_message is not None:
                    on_message(key, data)
            if not loop:
                break
    finally:
        for pub in publishers.values():
            pub.undeclare()
    return sent


def replay_until_stopped(plan: Plan, session, loop: bool, delay: float = 0.0) -> int:
    """`aid replay`: after `delay` seconds, `replay` until the end (or forever with loop)
    or SIGINT/SIGTERM; the session is closed at the end. Returns how many went out."""
    import signal

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        return 0 if stop.wait(delay) else replay(plan, session, loop, stop)
    finally:
        session.close()
