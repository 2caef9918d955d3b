"""MCAP recordings and the Foxglove view: the recorder fed by hand, then one
real recorded lockstep run (3 agents, rigtree) with a WebSocket client watching it live,
replayed into a fresh monitor and a second recorder."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import intent_proto as ip
from belief_service.transport import bus
from launcher.recording import derived
from launcher.recording.mcap_io import RecordingError, read_raw, record_from_mcap

ROOT = Path(__file__).resolve().parent.parent
BUDGET = 0.8
EPISODE = "e1"


def aid(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "launcher.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def control(action="start") -> ip.Control:
    from belief_service.core.scenario import Scenario

    return ip.Control(action=action, episode=EPISODE, seed=0, agents=2,
                      scenario=Scenario(agents=2, budget=BUDGET).model_dump())


def some_messages() -> list[tuple[str, ip.Message | bytes]]:
    t = "t"
    pts = np.array([[0.2, 0.3], [0.25, 0.35]])
    return [
        (ip.keys.control(t), control()),
        (ip.keys.odom(t, 0), ip.Odom(agent=0, position=np.array([0.25, 0.35]), distance=0.2,
                                     remaining=0.6, done=False, heartbeat=1, stamp=1000.5,
                                     episode=EPISODE)),
        (ip.keys.measurements(t, 0), ip.MeasurementBatch(
            agent=0, seq=0, episode=EPISODE, points=pts, values=np.array([0.5, 0.7]),
            distance=0.2)),
        (ip.keys.intent(t, 0), ip.Intent(agent=0, episode=EPISODE, mean=np.array([0.3, 0.4]),
                                         cov=np.diag([0.01, 0.002]),
                                         waypoints=np.array([[0.3, 0.4], [0.35, 0.45]]),
                                         distance=0.0, stamp=1000.25, seq=0)),
        (ip.keys.intent(t, 1), b"garbage"),  # recorded as it came, counted, no crash
        (ip.keys.score(t), ip.Score(distance=0.2, trace=12.5, measurements=2, stamp=1001.0)),
        ("aid/t/strange", b"\xc1"),  # a key outside the layout, undecodable: no schema
    ]


def fed_recording(path: Path):
    """A recording made by the recorder fed by hand (no bus)."""
    from launcher.recording.recorder import Recorder

    rec = Recorder("t", out=path)
    sent = []
    for k, (key, msg) in enumerate(some_messages()):
        payload = msg if isinstance(msg, bytes) else ip.encode(msg)
        sent.append((key, payload))
        rec._take(key, payload, 2_000_000_000 + k)
        rec.draw(2_000_000_000 + k, force=True)
    return rec, sent, rec.close(["test"])


# --- no bus -----------------------------------------------------------------------------------


def test_recording_is_byte_exact_and_counts_garbage(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "fed.mcap"
    rec, sent, counts = fed_recording(path)
    assert counts["decoded"] == 5 and counts["rejected.not_msgpack"] == 2
    raw = read_raw(path)
    assert [(k, p) for k, _, _, p in raw] == sent  # every payload, as it came, in order
    stamps = {k: pub for k, _, pub, _ in raw}
    assert stamps[ip.keys.odom("t", 0)] == 1000_500_000_000  # the sender's stamp
    assert stamps[ip.keys.control("t")] == 2_000_000_000  # none: the receive time
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        chans = {c.topic: c for c in summary.channels.values()}
        schemas = summary.schemas
        assert summary.chunk_indexes and summary.chunk_indexes[0].compression == "zstd"
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    intent_schema = schemas[chans[ip.keys.intent("t", 1)].schema_id]
    assert intent_schema.name == "aid.Intent" and intent_schema.encoding == "jsonschema"
    body = json.loads(intent_schema.data)["properties"]["body"]
    assert set(body["properties"]) == set(ip.Intent.model_fields)
    assert chans["aid/t/strange"].schema_id == 0
    assert chans[derived.SCENE].message_encoding == "protobuf"
    assert schemas[chans[derived.GP_MEAN].schema_id].name == "foxglove.Grid"
    assert json.loads(meta["aid.recorder"]["counters"]) == counts


def test_derived_channels():
    view = derived.TeamView()
    for _, msg in some_messages():
        if not isinstance(msg, bytes):
            view.take(msg)
    scene = view.scene(2_000_000_000).encode()
    assert b"agent-0" in scene and b"agent-1" in scene and b"map" in scene
    grids = view.grids(0)
    n = view.scenario.grid
    std = np.frombuffer(grids[derived.GP_STD].encode()[-4 * n * n:], "<f4").reshape(n, n)
    # rows along y, columns along x: the smallest std is at the measured points
    y, x = np.unravel_index(np.argmin(std), std.shape)
    assert np.hypot(x / (n - 1) - 0.225, y / (n - 1) - 0.325) < 0.06
    assert json.loads(view.score_json()) == {"distance": 0.2, "trace": 12.5, "measurements": 2}
    # The truth grid is the world's field of the start's seed, on the same layout.
    from belief_service.core.field import Environment

    env = Environment.make(view.scenario, view.control.seed)
    truth = np.frombuffer(grids[derived.TRUTH].encode()[-4 * n * n:], "<f4").reshape(n, n)
    want = env.measure(env.grid).reshape(n, n).T  # grid points are x major; rows along y
    assert np.allclose(truth, want, atol=1e-6)
    other = ip.Odom(agent=0, position=np.array([0.9, 0.9]), distance=0.4, remaining=0.4,
                    done=False, heartbeat=2, stamp=1.0, episode="another")
    view.take(other)  # another episode's message changes nothing
    assert np.allclose(view.positions[0], [0.25, 0.35])


def test_corrupted_files_are_refused_naming_the_file(tmp_path):
    good = tmp_path / "good.mcap"
    fed_recording(good)
    from mcap.reader import make_reader

    with open(good, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(good.read_bytes())
    for k in range(chunk.chunk_start_offset + 80, chunk.chunk_start_offset + 90):
        data[k] ^= 0xFF
    bad = tmp_path / "bad-chunk.mcap"
    bad.write_bytes(bytes(data))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[:300])
    for path in (bad, cut, tmp_path / "missing.mcap"):
        with pytest.raises(RecordingError, match=str(path)):
            read_raw(path)
    from launcher.recording.plot import PlotError, plot_record

    with pytest.raises(PlotError, match="bad-chunk.mcap"):
        plot_record(bad)
    port = bus.free_port()  # nothing listens: the file is refused before connecting
    r = aid("replay", str(bad), "--connect", f"tcp/127.0.0.1:{port}")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and str(bad) in lines[0], r.stderr
    assert "not a readable MCAP recording" in lines[0]


def test_bad_arguments_are_one_line():
    busy = bus.open_router(port := bus.free_port())
    try:
        for args, param in ((["record", "--out", "x.txt"], "--out"),
                            (["run", "--foxglove", str(port)], "--foxglove"),
                            (["replay", "x.mcap", "--rate", "0"], "--rate")):
            r = aid(*args, timeout=60)
            lines = r.stderr.strip().splitlines()
            assert r.returncode == 2 and len(lines) == 1 and f"'{param}'" in lines[0], (args,
                                                                                      r.stderr)
    finally:
        busy.close()


# --- one real recorded run ----------------------------------------------------------------------


class FoxgloveClient:
    """A Foxglove WebSocket protocol client: records advertised channels and the messages
    of every channel it subscribes to."""

    def __init__(self, port: int):
        from websockets.sync.client import connect

        self.conn = connect(f"ws://127.0.0.1:{port}", open_timeout=20,
                            subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"])
        self.ws = self.conn.__enter__()
        self.channels: dict[int, dict] = {}
        self.messages: dict[str, list[bytes]] = {}
        self.subs: dict[int, str] = {}
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self):
        while not self.done.is_set():
            try:
                m = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                return  # closed
            if isinstance(m, str):
                op = json.loads(m)
                if op["op"] == "advertise":
                    new = [c for c in op["channels"] if c["id"] not in self.channels]
                    self.channels.update({c["id"]: c for c in new})
                    subs = [{"id": 100 + c["id"], "channelId": c["id"]} for c in new]
                    self.subs.update({s["id"]: self.channels[s["channelId"]]["topic"]
                                      for s in subs})
                    self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif m[0] == 1:  # message data: opcode, subscription id, log time, payload
                _, sub, _ = struct.unpack("<BIQ", m[:13])
                self.messages.setdefault(self.subs[sub], []).append(m[13:])

    def close(self):
        self.done.set()
        self.thread.join(5)
        self.conn.__exit__(None, None, None)


def recorder_ready(session, team: str, timeout: float = 60.0) -> None:
    alive = bus.Liveliness(session, team)
    deadline = time.monotonic() + timeout
    try:
        while not any(r == "recorder" for r, _ in alive.alive):
            assert time.monotonic() < deadline, "no recorder token"
            time.sleep(0.05)
    finally:
        alive.undeclare()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A lockstep 3-agent run with --record and --foxglove, a WebSocket client on it."""
    from belief_service.core.scenario import Scenario
    from launcher.run import RunConfig, run

    tmp = tmp_path_factory.mktemp("recorded")
    team, live = f"rec{os.getpid()}", bus.free_port()
    cfg = RunConfig(scenario=Scenario(agents=3, budget=BUDGET),
                    planners={i: "rigtree" for i in range(3)}, seed=0, lockstep=True,
                    out=tmp / "run", port=0, team=team, timeout=120, live=False,
                    record=tmp / "team.mcap", foxglove=live)
    seen = {}

    def before_start(t):  # the recorder's token is present, so its server is up
        seen["client"] = FoxgloveClient(live)
        deadline = time.monotonic() + 30
        while len(seen["client"].channels) < len(derived.schemas()):
            assert time.monotonic() < deadline, "channels were not advertised"
            time.sleep(0.05)
        seen["advertised_before_start"] = dict(seen["client"].channels)

    try:
        summary = run(cfg, before_start=before_start)
    finally:
        if "client" in seen:
            seen["client"].close()
    record = json.loads((tmp / "run" / "record.jsonl").read_text().splitlines()[0])
    return {"summary": summary, "record": record, "mcap": cfg.record, "team": team,
            "tmp": tmp, **seen}


@pytest.mark.slow
def test_recording_holds_every_message_the_monitor_counted(recorded):
    record, team = recorded["record"], recorded["team"]
    assert recorded["summary"]["complete"]
    raw = read_raw(recorded["mcap"])
    by_type: dict[str, list] = {}
    for key, _, _, payload in raw:
        msg = ip.decode(payload)  # every one decodes ...
        kind = key.rsplit("/", 1)[-1]
        expected = {"control": ip.Control, "odom": ip.Odom, "measurements": ip.MeasurementBatch,
                    "intent": ip.Intent, "score": ip.Score}[kind]
        assert type(msg) is expected, key  # ... to the model of its key
        if kind in ("odom", "measurements", "intent"):
            assert key == ip.keys.agent_key(team, msg.agent, kind)
        by_type.setdefault(type(msg).__name__, []).append(msg)
    counted = record["monitor_counters"]
    for name in ("Control", "MeasurementBatch", "Odom"):
        assert len(by_type[name]) >= counted[f"decoded.{name}"] > 0, name
    batches = {(m.agent, m.seq): m for m in by_type["MeasurementBatch"]}
    assert len(batches) == len(by_type["MeasurementBatch"]) == len(record["decisions"])
    # one message a decision: each batch carries its decision's intent, none goes alone
    assert "Intent" not in by_type
    assert all(m.intent is not None and m.intent.seq == m.seq for m in batches.values())
    assert sum(len(m.values) for m in batches.values()) == len(record["measurements"])
    assert by_type["Score"][-1].trace == record["final_trace"]
    # the record `aid plot` draws, rebuilt from the messages
    rebuilt = record_from_mcap(recorded["mcap"])
    assert rebuilt["measurements"] == record["measurements"]
    assert [(d["agent"], d["distance"]) for d in rebuilt["decisions"]] == \
        [(d["agent"], d["distance"]) for d in record["decisions"]]
    assert rebuilt["final_trace"] == record["final_trace"]
    assert [p[-1] for p in rebuilt["paths"]] == [p[-1] for p in record["paths"]]
    from launcher.recording.plot import plot_record

    png = plot_record(recorded["mcap"], out=recorded["tmp"] / "from-mcap.png", dpi=30)
    assert png.stat().st_size > 10_000


@pytest.mark.slow
def test_recording_leaves_the_trace_unchanged(recorded):
    """Lockstep is the engine's episode exactly, so a recorded run must match it."""
    from launcher.benches.bench import run_one

    engine = run_one("rigtree", 3, 0, {"budget": BUDGET})  # one thread (conftest), as agents
    assert recorded["record"]["final_trace"] == engine["final_trace"]
    assert recorded["record"]["measurements"] == engine["measurements"]


@pytest.mark.slow
def test_live_server_advertises_and_delivers_scenes(recorded):
    topics = {c["topic"]: c for c in recorded["advertised_before_start"].values()}
    assert set(topics) == set(derived.schemas())
    assert topics[derived.SCENE]["schemaName"] == "foxglove.SceneUpdate"
    assert topics[derived.SCENE]["encoding"] == "protobuf"
    got = recorded["client"].messages
    scenes = got.get(derived.SCENE, [])
    assert len(scenes) >= 2, {t: len(m) for t, m in got.items()}
    assert all(b"agent-0" in s and b"agent-2" in s for s in scenes)
    assert len(got.get(derived.GP_MEAN, [])) >= 2
    scores = [json.loads(m) for m in got.get(derived.SCORE, [])]
    assert scores and scores[-1]["trace"] == pytest.approx(recorded["record"]["final_trace"])


@pytest.mark.slow
def test_replay_reproduces_the_run(recorded, tmp_path):
    """`aid replay --team` onto a fresh router: a monitor there ends on the recorded final trace,
    and `aid record` there writes the same payloads again, byte for byte."""
    team = recorded["team"]
    port = bus.free_port()
    endpoint = bus.endpoint(port)
    router = bus.open_router(port)
    procs = []
    try:
        alive = bus.Liveliness(router, team)
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "belief_service.monitor", "--team", team, "--connect",
             endpoint, "--out", str(tmp_path / "mon")], cwd=ROOT, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL))
        again = tmp_path / "again.mcap"
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "launcher.cli", "record", "--connect", endpoint, "--team",
             team, "--out", str(again)], cwd=ROOT, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True))
        assert not alive.wait_for({("monitor", 0)}, 60)
        recorder_ready(router, team)
        r = aid("replay", str(recorded["mcap"]), "--connect", endpoint, "--rate", "2",
                "--team", team)  # onto the recorded team's name (default: <team>-replay)
        assert r.returncode == 0, r.stderr
        n = len(read_raw(recorded["mcap"]))
        assert r.stdout.strip().splitlines()[-1] == f"replayed {n} messages from {recorded['mcap']}"
        assert procs[0].wait(60) == 0
        procs[1].send_signal(2)  # Ctrl-C ends `aid record`; the file is finished
        assert procs[1].wait(60) == 0, procs[1].stderr.read()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        router.close()
    replayed = json.loads((tmp_path / "mon" / "record.jsonl").read_text())
    assert replayed["complete"]
    assert replayed["final_trace"] == recorded["record"]["final_trace"]
    assert replayed["measurements"] == recorded["record"]["measurements"]
    def per_key(path):  # the new monitor publishes scores there too: left out
        keys: dict[str, list[bytes]] = {}
        for k, _, _, p in read_raw(path):
            if not k.endswith("/score"):
                keys.setdefault(k, []).append(p)
        return keys

    got, sent = per_key(again), per_key(recorded["mcap"])
    assert got.keys() == sent.keys()
    for key in sent:
        if key.endswith("/odom"):  # sent with DROP, as the agents do, and the routers keep
            it = iter(sent[key])  # one a millisecond an agent (a heartbeat beside a move's)
            assert all(p in it for p in got[key]) and len(got[key]) >= 0.75 * len(sent[key])
        else:  # BLOCK: every payload, byte for byte, in order
            assert got[key] == sent[key], key


def test_a_stray_stop_does_not_end_a_launched_recording():
    """The recorder takes control as the team does. A stop naming another
    episode, or a second start, is counted and ignored; its own episode's stop ends it."""
    from belief_service.core.scenario import Scenario
    from launcher.recording.recorder import Recorder

    def control(action, episode):
        return ip.encode(ip.Control(action=action, episode=episode, seed=0, agents=2,
                                    scenario=Scenario(agents=2).model_dump()))

    key = ip.keys.control("t")
    launched = Recorder("t", exit_on_stop=True, episode="e1")
    by_hand = Recorder("t", exit_on_stop=True)
    for rec in (launched, by_hand):
        rec._take(key, control("start", "e1"), 1)
        rec._take(key, control("stop", "e9"), 2)
        assert not rec.team_stopped
    launched._take(key, control("start", "e2"), 3)
    assert launched.view.control.episode == "e1"
    launched._take(key, control("stop", "e1"), 4)
    assert launched.team_stopped
    counts = launched.counters.snapshot()
    assert counts["rejected.stray_stop"] == 1 and counts["rejected.second_start"] == 1
    by_hand._take(key, control("start", "e2"), 3)  # by hand it follows the next episode
    by_hand._take(key, control("stop", "e1"), 4)
    assert not by_hand.team_stopped
    by_hand._take(key, control("stop", "e2"), 5)
    assert by_hand.team_stopped
