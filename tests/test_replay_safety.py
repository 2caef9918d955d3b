"""`aid replay` of crafted MCAP files: a forged time gap, size bombs, bad and wildcard topics
and a cut file are each refused (or capped) with one clear line, within seconds and under
200 MB, before anything is published; a real recording replays into a secured router with
the replay credential, onto its own team name only."""

from __future__ import annotations

import io
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import zstandard
from test_security import Listener

import intent_proto as ip
from belief_service.transport import auth, bus
from launcher.recording.mcap_io import RecordingError
from launcher.recording.replay import MAX_GAP_S, check_topic, load

ROOT = Path(__file__).resolve().parent.parent
MAGIC = b"\x89MCAP0\r\n"


# `aid ARGS` that writes its own peak memory (VmHWM: this process's, not inherited from
# the forking test process as ru_maxrss is) to the file named first.
PEAK = """
import atexit, runpy, sys
out = sys.argv.pop(1)
def peak():
    hwm = [x for x in open("/proc/self/status") if x.startswith("VmHWM:")][0].split()[1]
    open(out, "w").write(hwm)
atexit.register(peak)
sys.argv[0] = "aid"
runpy.run_module("launcher.cli", run_name="__main__")
"""


def aid(*args, timeout=60):
    """`aid ARGS`: (the completed process, seconds, its peak memory in MB)."""
    with tempfile.NamedTemporaryFile() as peak:
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-c", PEAK, peak.name, *args], cwd=ROOT,
                           capture_output=True, text=True, timeout=timeout)
        took = time.monotonic() - t0
        return r, took, int(Path(peak.name).read_text() or 0) / 1024


def odom(t: float = 1.0) -> bytes:
    return ip.encode(ip.Odom(agent=0, position=np.array([0.5, 0.5]), distance=0.1,
                             remaining=2.9, done=False, heartbeat=1, stamp=t, episode="e"))


def recording(path: Path, messages: list[tuple[str, int, bytes]]) -> Path:
    """An MCAP file with raw channels, written by the mcap package's writer."""
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        channels: dict[str, int] = {}
        for topic, log_ns, data in messages:
            if topic not in channels:
                channels[topic] = w.register_channel(topic=topic, message_encoding="msgpack",
                                                     schema_id=0)
            w.add_message(channel_id=channels[topic], log_time=log_ns, publish_time=log_ns,
                          data=data, sequence=0)
        w.finish()
    return path


def record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def string(s: str) -> bytes:
    return struct.pack("<I", len(s)) + s.encode()


def bomb(path: Path, declared: int, real: int) -> Path:
    """A hand-made file: one chunk that declares `declared` bytes and holds a zstd stream
    of `real` zero bytes (a few KB on disk)."""
    out = io.BytesIO()
    with zstandard.ZstdCompressor(level=1).stream_writer(out, closefd=False) as w:
        block = bytes(1 << 20)
        for _ in range(real >> 20):
            w.write(block)
    channel = record(0x04, struct.pack("<HH", 1, 0) + string("aid/t/control")
                     + string("msgpack") + struct.pack("<I", 0))
    data = out.getvalue()
    chunk = (struct.pack("<QQQI", 0, 0, declared, 0) + string("zstd")
             + struct.pack("<Q", len(data)) + data)
    path.write_bytes(MAGIC + record(0x01, string("") + string("")) + channel + record(0x06, chunk)
                     + record(0x02, bytes(20)) + MAGIC)
    return path


def refused(path: Path, *extra: str) -> str:
    """`aid replay` of `path` towards a port where nothing listens: exit 2, one line that
    names the file, quickly and in little memory; nothing can have been published."""
    port = bus.free_port()
    r, took, peak_mb = aid("replay", str(path), "--connect", f"tcp/127.0.0.1:{port}", *extra)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and str(path) in lines[0], r.stderr
    assert "cannot connect" not in lines[0]  # refused before the bus was opened
    assert took < 20 and peak_mb < 200, (took, peak_mb)
    return lines[0]


def test_topics_must_be_concrete_keys_of_a_team():
    assert check_topic("aid/t/agent/0/intent") == "t"
    for topic, why in (("", "empty topic"), ("aid//b", "empty chunk"), ("aid/t/", "empty"),
                       ("x?y=1", "not a concrete"), ("aid/aid/**", "not a concrete"),
                       ("aid/t/agent/*/intent", "not a concrete"), ("aid/t/$*", "concrete"),
                       ("other/t/x", "not a team key"), ("aid/train/x", "reserved")):
        with pytest.raises(ValueError, match=why):
            check_topic(topic)


@pytest.mark.parametrize("topic", ["", "aid/t//control", "x?y=1", "aid/aid/**"])
def test_a_bad_topic_refuses_the_file_naming_the_message(tmp_path, topic):
    path = recording(tmp_path / "bad.mcap", [("aid/t/agent/0/odom", 1, odom()),
                                             (topic, 2, odom())])
    line = refused(path)
    assert f"message 2 has topic {topic!r}" in line


def test_size_bombs_are_refused_before_they_are_read_whole(tmp_path):
    line = refused(bomb(tmp_path / "declared.mcap", declared=1 << 30, real=1 << 20))
    assert "declares 1073741824 bytes" in line
    line = refused(bomb(tmp_path / "lying.mcap", declared=1 << 20, real=64 << 20))
    assert "decompresses to more" in line
    assert (tmp_path / "lying.mcap").stat().st_size < 100_000
    big = recording(tmp_path / "big.mcap", [("aid/t/control", 1, bytes(2 << 20))])
    assert "over the bus cap" in refused(big)


def test_a_cut_file_is_refused(tmp_path):
    good = recording(tmp_path / "good.mcap", [("aid/t/agent/0/odom", k, odom()) for k in
                                              range(50)])
    data = good.read_bytes()
    for n in (len(data) - 8, len(data) // 2, 40):
        cut = tmp_path / f"cut{n}.mcap"
        cut.write_bytes(data[:n])
        assert "truncated" in refused(cut) or "footer" in refused(cut)


def test_a_forged_gap_is_capped_and_said(tmp_path):
    path = recording(tmp_path / "gap.mcap", [("aid/t/agent/0/odom", 0, odom()),
                                             ("aid/t/agent/0/odom", 2**63, odom(2.0)),
                                             ("aid/t/agent/0/odom", 2**63 + 10**8, odom(3.0))])
    plan = load(path)
    assert [w for _, w, _ in plan.messages] == [0.0, MAX_GAP_S, pytest.approx(0.1)]
    assert plan.capped == 1 and plan.team == "t-replay"
    assert {k for k, _, _ in plan.messages} == {"aid/t-replay/agent/0/odom"}
    r, took, _ = aid("replay", str(path), "--port", "auto", "--max-gap", "0.5", "--team", "t")
    assert r.returncode == 0, r.stderr
    assert "1 gap(s) capped to 0.5 s" in r.stdout and took < 20
    assert r.stdout.strip().splitlines()[-1] == f"replayed 3 messages from {path}"


def test_replay_into_a_secured_router_with_the_replay_credential(tmp_path):
    team = f"sec{bus.free_port()}"
    sec = auth.make(tmp_path / "security", team, agents=1)
    msgs = [(f"aid/{team}/agent/0/measurements", 10**9 * k, odom(k)) for k in range(3)]
    path = recording(tmp_path / "run.mcap", msgs)
    port = bus.free_port()
    router = bus.open_router(port, security=sec)
    spy = Listener(bus.endpoint(port), sec / "spy.json", "aid/**")
    try:
        time.sleep(0.5)
        cred = str(sec / "replay.json")
        r, _, _ = aid("replay", str(path), "--connect", bus.endpoint(port), "--credentials",
                   cred, "--rate", "10", "--delay", "0.5")
        assert r.returncode == 0, r.stderr
        assert f"onto team '{team}-replay'" in r.stdout
        # The live team's own keys are not the replay user's: the router drops them.
        r, _, _ = aid("replay", str(path), "--connect", bus.endpoint(port), "--credentials",
                   cred, "--rate", "10", "--team", team)
        assert r.returncode == 0, r.stderr
        time.sleep(0.5)
        got = spy.keys()
    finally:
        spy.close()
        router.close()
    assert [k for k, _ in got] == [f"aid/{team}-replay/agent/0/measurements"] * 3
    assert [p for _, p in got] == [m[2] for m in msgs]


def test_load_refuses_a_recording_of_two_teams(tmp_path):
    path = recording(tmp_path / "two.mcap", [("aid/a/control", 1, b"x"),
                                             ("aid/b/control", 2, b"y")])
    with pytest.raises(RecordingError, match="message 2 is of team 'b'"):
        load(path)
