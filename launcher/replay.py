"""`aid replay FILE.mcap`: the recorded bus payloads published again on their keys.

Every payload of the file's raw channels (launcher.mcap_io) goes out byte for byte on its
key, at its recorded log time relative to the first (divided by `rate`), with the
congestion control of its key kind, so `aid spy`, a monitor or another recorder see the
run again. The whole file is read and checked before the first message goes out: a file
with a corrupted chunk is refused, nothing is half-replayed.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from launcher.mcap_io import read_raw


def _kind(key: str) -> str:
    from belief_service import bus

    last = key.rsplit("/", 1)[-1]
    return last if last in bus.CONGESTION else "control"  # the rest: BLOCK, nothing lost


def load(path: Path, keyexpr: str | None = None) -> list[tuple[str, int, int, bytes]]:
    """The recording's payloads (those whose key matches `keyexpr`); RecordingError naming
    the file if any part of it cannot be read."""
    messages = read_raw(path)
    if keyexpr is not None:
        import zenoh

        want = zenoh.KeyExpr(keyexpr)
        messages = [m for m in messages if want.intersects(zenoh.KeyExpr(m[0]))]
    return messages


def replay(messages: list[tuple[str, int, int, bytes]], session, rate: float = 1.0,
           loop: bool = False, stop: threading.Event | None = None, on_message=None) -> int:
    """Publish `load`-ed payloads on `session` with their timing; returns how many went out."""
    from belief_service import bus

    stop = stop or threading.Event()
    publishers = {}
    sent = 0
    try:
        while messages and not stop.is_set():
            t0_log, t0 = messages[0][1], time.monotonic()
            for key, log_ns, _pub, data in messages:
                wait = t0 + (log_ns - t0_log) / 1e9 / rate - time.monotonic()
                if wait > 0 and stop.wait(wait):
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


def replay_until_stopped(messages: list[tuple[str, int, int, bytes]], session, rate: float,
                         loop: bool, delay: float = 0.0) -> int:
    """`aid replay`: after `delay` seconds, `replay` until the end (or forever with loop)
    or SIGINT/SIGTERM; the session is closed at the end. Returns how many went out."""
    import signal

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        return 0 if stop.wait(delay) else replay(messages, session, rate, loop, stop)
    finally:
        session.close()
