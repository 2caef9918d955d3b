"""The recorder: a bus process that writes a team's messages to MCAP and/or serves the
derived channels live to Foxglove.

    python -m launcher.recording.recorder --team T --connect tcp/127.0.0.1:7447 --out FILE.mcap
    python -m launcher.recording.recorder --team T --foxglove 8765          # live view only

It subscribes to `aid/<team>/**`; zenoh callbacks only stamp and queue the payload, one
thread decodes, writes and draws, so a slow disk or a drawing never holds up the bus. The
derived channels (launcher.recording.derived) are drawn at most `--hz` times a second, and once more
at the end. An undecodable payload is recorded on its channel as it came and counted
(`malformed.<reason>`); it never stops the recorder. It declares the liveliness token
`aid/<team>/alive/recorder/<pid>` once subscribed, so `aid run` can wait for it before the
start, and ends on SIGTERM/SIGINT, when its parent goes, after `--duration`, or (with
`--exit-on-stop`) after the team's stop message; the file is then finished (summary and
index written) before it exits.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import sys
import threading
import time
from pathlib import Path

import intent_proto as ip
from launcher.recording import derived

log = logging.getLogger("recorder")
DEFAULT_HZ = 4.0
# The queue between zenoh's threads and the writer: past either bound a message is dropped
# and counted (dropped.queue), so a flood or a stalled disk cannot grow the recorder
# without end. A 3-agent run queues a few hundred at most.
QUEUE_MESSAGES = 100_000
QUEUE_BYTES = 256 << 20


class LiveSink:
    """The Foxglove WebSocket server (foxglove-sdk) with the derived channels."""

    def __init__(self, port: int, host: str = "127.0.0.1"):
        import foxglove

        self.context = foxglove.Context()
        self.channels = {
            topic: foxglove.Channel(topic, schema=foxglove.Schema(name=name, encoding=enc,
                                                                  data=data),
                                    message_encoding=msg_enc, context=self.context)
            for topic, (name, enc, data, msg_enc) in derived.schemas().items()}
        self.server = foxglove.start_server(name="aid", host=host, port=port,
                                            context=self.context)
        self.port = self.server.port  # a property

    def derived(self, topic: str, data: bytes, log_ns: int) -> None:
        self.channels[topic].log(data, log_time=log_ns)

    def close(self) -> None:
        self.server.stop()


class Recorder:
    """Queue in, MCAP and Foxglove out. `put` is called from zenoh's threads; `run` on one."""

    def __init__(self, team: str, out: Path | None = None, live_port: int | None = None,
                 hz: float = DEFAULT_HZ, exit_on_stop: bool = False,
                 episode: str | None = None):
        from belief_service.transport.control import ControlGate
        from launcher.recording.mcap_io import McapSink

        self.team, self.hz, self.exit_on_stop = team, hz, exit_on_stop
        self.control_key = ip.keys.control(team)
        self.queue: queue.Queue = queue.Queue(maxsize=QUEUE_MESSAGES)
        self._queued_bytes = 0
        self._bytes_lock = threading.Lock()
        self.counters = ip.RejectCounter()
        # A recorder the launcher started takes control as every process of the team does:
        # its episode's start and stop only. By hand it follows each new start. Either way
        # only the stop of the episode it follows ends an --exit-on-stop recording.
        self.gate = ControlGate(self.counters, episode) if episode is not None else None
        self.view = derived.TeamView()
        # The server first: a busy port fails before a file is created.
        self.live = LiveSink(live_port) if live_port is not None else None
        try:
            self.file = McapSink(out, derived.schemas()) if out is not None else None
        except Exception:
            if self.live is not None:
                self.live.close()
            raise
        self.sinks = [s for s in (self.file, self.live) if s is not None]
        self.team_stopped = False
        self.last_draw = 0.0
        self._last_score = None  # the score last drawn (only a new one is drawn again)

    def put(self, key: str, payload: bytes) -> None:
        """zenoh's threads: queue it, or drop and count it when the queue is full."""
        with self._bytes_lock:
            if self._queued_bytes + len(payload) > QUEUE_BYTES:
                self.counters.count("dropped.queue")
                return
            try:
                self.queue.put_nowait((key, payload, time.time_ns()))
            except queue.Full:
                self.counters.count("dropped.queue")
                return
            self._queued_bytes += len(payload)

    def _next(self, timeout: float | None) -> tuple[str, bytes, int]:
        item = self.queue.get(timeout=timeout) if timeout else self.queue.get_nowait()
        with self._bytes_lock:
            self._queued_bytes -= len(item[1])
        return item

    def _take(self, key: str, payload: bytes, log_ns: int) -> None:
        msg = None
        try:
            msg = ip.decode(payload)
            self.counters.ok(type(msg).__name__)
        except ip.DecodeError as e:
            self.counters.reject(e.reason)
        except Exception:  # the codec promises DecodeError; a recorder trusts no one
            self.counters.reject("invalid")
        if self.file is not None:
            self.file.raw(key, payload, log_ns, msg)
        if isinstance(msg, ip.Control):  # recorded whatever it says, obeyed only if ours
            if key == self.control_key:
                self._control(msg)
        elif msg is not None:
            self.view.take(msg)

    def _control(self, msg: ip.Control) -> None:
        if self.gate is not None:
            action = self.gate.take(msg)  # a refusal is counted there
            if action == "start":
                self.gate.latch(msg)
                self.view.take(msg)
            self.team_stopped |= action == "stop"
        elif msg.action == "start":
            self.view.take(msg)
        elif self.view.control is not None and msg.episode == self.view.control.episode:
            self.team_stopped = True
        else:
            self.counters.reject("stray_stop")

    def draw(self, now_ns: int, force: bool = False) -> None:
        """The derived channels, if something changed (and not more often than hz)."""
        v = self.view
        if v.control is None or not self.sinks:
            return
        if not force and time.monotonic() - self.last_draw < 1.0 / self.hz:
            return
        self.last_draw = time.monotonic()
        out = []
        if v.scene_dirty:
            out.append((derived.SCENE, v.scene(now_ns).encode()))
        if v.grid_dirty:
            out += [(t, g.encode()) for t, g in v.grids(now_ns).items()]
        score = v.score_json()
        if score is not None and score != self._last_score:
            out.append((derived.SCORE, score))
            self._last_score = score
        v.scene_dirty = v.grid_dirty = False
        for topic, data in out:
            for sink in self.sinks:
                sink.derived(topic, data, now_ns)
        self.counters.count("derived", len(out))

    def run(self, stop: threading.Event, deadline: float | None = None) -> None:
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            try:
                key, payload, t = self._next(0.05)
                self._take(key, payload, t)
            except queue.Empty:
                pass
            self._safe_draw(time.time_ns())
            if self.exit_on_stop and self.team_stopped:
                break
        while True:  # what is already queued is recorded too
            try:
                self._take(*self._next(None))
            except queue.Empty:
                break
        self._safe_draw(time.time_ns(), force=True)

    def _safe_draw(self, now_ns: int, force: bool = False) -> None:
        try:
            self.draw(now_ns, force)
        except Exception as e:  # a drawing bug must not lose the recording
            self.counters.count("draw_errors")
            log.error("drawing the derived channels failed: %r", e)

    def close(self, command: list[str]) -> dict:
        counts = self.counters.snapshot()
        if self.file is not None:
            self.file.finish({"team": self.team, "command": json.dumps(command),
                              "counters": json.dumps(counts)})
        if self.live is not None:
            self.live.close()
        return counts


class StartError(RuntimeError):
    """The recorder could not start; `param` names what to blame (--connect, --foxglove,
    --out)."""

    def __init__(self, param: str, message: str):
        super().__init__(message)
        self.param = param


def serve(connect: str, team: str, out: Path | None = None, live_port: int | None = None,
          hz: float = DEFAULT_HZ, duration: float | None = None, exit_on_stop: bool = False,
          stop: threading.Event | None = None, on_ready=None, command=None,
          credentials=None, episode: str | None = None) -> dict:
    """Record and/or serve one team until `stop` (or the duration, or the team's stop);
    returns {out, messages, foxglove, counters}. StartError if it cannot start."""
    from belief_service.transport import bus

    stop = stop or threading.Event()
    try:
        session = bus.open_client(connect, credentials)
    except bus.BusError as e:
        raise StartError("--connect", str(e)) from None
    try:
        rec = Recorder(team, out, live_port, hz, exit_on_stop, episode)
    except OSError as e:
        session.close()
        raise StartError("--out", f"cannot write {out}: {e}") from None
    except Exception as e:  # foxglove-sdk: the port is taken
        session.close()
        raise StartError("--foxglove", f"cannot serve on 127.0.0.1:{live_port}: {e}") from None
    sub = session.declare_subscriber(f"{ip.keys.ROOT}/{team}/**",
                                     lambda s: rec.put(str(s.key_expr), bus.payload_bytes(s)))
    info = {"out": str(out) if out else None,
            "foxglove": f"ws://127.0.0.1:{rec.live.port}" if rec.live else None}
    if on_ready is not None:  # before the token: whoever waits for it can read this
        on_ready(info)
    token = session.liveliness().declare_token(ip.keys.alive(team, "recorder", os.getpid()))
    deadline = None if duration is None else time.monotonic() + duration
    try:
        rec.run(stop, deadline)
    finally:
        token.undeclare()
        sub.undeclare()
        session.close()
        counts = rec.close(command or sys.argv)
    return {**info, "messages": rec.file.messages if rec.file else 0, "counters": counts}


def main(argv=None) -> int:
    from belief_service.transport import bus

    parser = argparse.ArgumentParser(prog="python -m launcher.recording.recorder",
                                     description="Record a team to MCAP / serve it to Foxglove.")
    parser.add_argument("--out", type=Path, default=None, help="MCAP file to write")
    parser.add_argument("--foxglove", type=int, default=None, metavar="PORT",
                        help="serve the derived channels on ws://127.0.0.1:PORT (0: any)")
    parser.add_argument("--hz", type=float, default=DEFAULT_HZ,
                        help="at most this many drawings of the derived channels a second")
    parser.add_argument("--duration", type=float, default=None, help="stop after seconds")
    parser.add_argument("--exit-on-stop", action="store_true",
                        help="end after the team's stop message")
    bus.common_args(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s recorder %(message)s")
    stop = bus.stop_event(args.parent)
    try:
        done = serve(args.connect, args.team, args.out, args.foxglove, args.hz, args.duration,
                     args.exit_on_stop, stop,
                     lambda info: print(json.dumps({"event": "ready", **info}), flush=True),
                     credentials=args.credentials, episode=args.episode)
    except StartError as e:
        log.error("%s: %s", e.param, e)
        return 1
    import resource

    cpu = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"event": "done", **done, "cpu_s": round(cpu.ru_utime + cpu.ru_stime, 3)}),
          flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
