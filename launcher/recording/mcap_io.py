"""MCAP files of a team: writing them, reading them back, and the record they hold.

A recording (the `mcap` package's writer: chunked, zstd-compressed, CRCs on) holds

- one channel per bus key (`aid/<team>/agent/1/intent`, ...), message encoding `msgpack`:
  each message is the payload exactly as it came off the bus (the intent_proto envelope
  `{v, type, body}`), so a replay is byte-exact; undecodable payloads are there too. The
  channel's schema (encoding `jsonschema`, name `aid.<Type>`) is the envelope with the
  pydantic model's JSON schema as its body. Log time: when the recorder received it;
  publish time: the sender's `stamp` where the message has one (Odom, Intent, Score),
  else the log time.
- the derived channels of launcher.recording.derived in Foxglove's schemas (protobuf) and JSON.
- a metadata record `aid.recorder`: team, command, message counts.

Foxglove opens such a file and draws the derived channels; it cannot decode msgpack (not
one of its encodings), so the raw channels show up there as undecodable topics.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import intent_proto as ip

RAW_ENCODING = "msgpack"
RAW_SCHEMA_PREFIX = "aid."
# key segment -> the message that key carries (the key layout of intent_proto.keys)
KEY_TYPES = {"control": "Control", "odom": "Odom", "measurements": "MeasurementBatch",
             "intent": "Intent", "score": "Score", "stats": "Stats", "swap": "SwapRequest",
             "measure": "MeasureRequest", "rollout": "Rollout", "ack": "Ack",
             "policy": "PolicyWeights"}


class RecordingError(ValueError):
    """A file that cannot be read as a recording; the message names the file."""


def key_type(key: str) -> str | None:
    """The message type name a bus key carries, from its layout (None: unknown)."""
    parts = key.split("/")
    for seg in (parts[-1], parts[-2] if len(parts) > 1 else ""):
        if seg in KEY_TYPES:
            return KEY_TYPES[seg]
    return None


def envelope_schema(type_name: str) -> bytes:
    model = ip.MESSAGE_TYPES[type_name]
    return json.dumps({
        "title": f"{RAW_SCHEMA_PREFIX}{type_name}", "type": "object",
        "description": "intent_proto msgpack envelope (launcher/recording/mcap_io.py); numpy "
                       "arrays are maps {dtype, shape, bytes}",
        "properties": {"v": {"const": ip.PROTOCOL_VERSION},
                       "type": {"const": type_name},
                       "body": model.model_json_schema(mode="serialization")},
        "required": ["v", "type", "body"]}).encode()


def stamp_ns(msg: ip.Message | None, default: int) -> int:
    stamp = getattr(msg, "stamp", None)
    return int(stamp * 1e9) if stamp is not None else default


class McapSink:
    """The recording being written. Not thread-safe: one thread writes."""

    def __init__(self, path: Path, derived_schemas: dict[str, tuple[str, str, bytes, str]]):
        from mcap.writer import CompressionType, Writer

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.file = open(path, "wb")  # noqa: SIM115 (closed in finish)
        self.writer = Writer(self.file, chunk_size=256 * 1024,
                             compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="aid launcher.recording.mcap_io")
        self.channels: dict[str, int] = {}
        self.sequence: dict[int, int] = {}
        self.schemas: dict[str, int] = {}
        self.messages = 0
        for topic, (name, enc, data, msg_enc) in derived_schemas.items():
            sid = self.writer.register_schema(name=name, encoding=enc, data=data)
            self.channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding=msg_enc, schema_id=sid)

    def _raw_channel(self, key: str, msg: ip.Message | None) -> int:
        cid = self.channels.get(key)
        if cid is None:
            name = key_type(key) or (type(msg).__name__ if msg is not None else None)
            sid = 0  # no schema: a key outside the layout whose first payload was garbage
            if name in ip.MESSAGE_TYPES:
                sid = self.schemas.get(name)
                if sid is None:
                    sid = self.schemas[name] = self.writer.register_schema(
                        name=f"{RAW_SCHEMA_PREFIX}{name}", encoding="jsonschema",
                        data=envelope_schema(name))
            cid = self.channels[key] = self.writer.register_channel(
                topic=key, message_encoding=RAW_ENCODING, schema_id=sid,
                metadata={"source": "zenoh", "codec": "intent_proto v1"})
        return cid

    def raw(self, key: str, payload: bytes, log_ns: int, msg: ip.Message | None) -> None:
        self._add(self._raw_channel(key, msg), payload, log_ns, stamp_ns(msg, log_ns))

    def derived(self, topic: str, data: bytes, log_ns: int) -> None:
        self._add(self.channels[topic], data, log_ns, log_ns)

    def _add(self, cid: int, data: bytes, log_ns: int, pub_ns: int) -> None:
        seq = self.sequence[cid] = self.sequence.get(cid, 0) + 1
        self.writer.add_message(channel_id=cid, log_time=log_ns, data=data,
                                publish_time=pub_ns, sequence=seq)
        self.messages += 1

    def finish(self, metadata: dict[str, str]) -> None:
        self.writer.add_metadata("aid.recorder", metadata)
        self.writer.finish()
        self.file.close()


# --- reading -------------------------------------------------------------------------------------


def read_raw(path: Path) -> list[tuple[str, int, int, bytes]]:
    """Every recorded bus payload as (key, log time ns, publish time ns, payload), in log
    time order. The whole file is read (and every chunk's CRC checked) before anything is
    returned, so a corrupted file is refused whole: RecordingError naming the file."""
    from mcap.reader import make_reader

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    out = []
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            for _schema, channel, message in reader.iter_messages(log_time_order=True):
                if channel.message_encoding == RAW_ENCODING:
                    out.append((channel.topic, message.log_time, message.publish_time,
                                bytes(message.data)))
    except Exception as e:  # CRC mismatch, bad zstd frame, truncated record, not MCAP, ...
        reason = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise RecordingError(f"{path}: not a readable MCAP recording ({type(e).__name__}: "
                             f"{reason})") from None
    return out


def decoded(path: Path) -> list[tuple[str, int, ip.Message]]:
    """(key, log time ns, message) of every recorded payload that decodes."""
    out = []
    for key, log_ns, _pub, data in read_raw(path):
        try:
            out.append((key, log_ns, ip.decode(data)))
        except ip.DecodeError:
            pass
    return out


def record_from_messages(messages: list[tuple[str, int, ip.Message]]) -> dict:
    """The record `aid plot` draws, rebuilt from the bus messages of one episode (the first
    start message's): measurements and decisions from the batches in the decision order,
    intents from the intents, paths from the start point through each batch's measurement
    points to the move's end (from the odometry), the trace from the scores.

    What the bus does not carry differs from the run directory's record: a path's vertices
    between measurement points, the executed part of a plan (the bus intent holds only the
    waypoints not yet executed; the end of the move is put in front of them), planning
    times and wall time."""
    from belief_service.core.field import start_point
    from belief_service.core.record import episode_record, planner_label
    from belief_service.core.scenario import EPS

    ctl = next((m for _, _, m in messages if isinstance(m, ip.Control) and m.action == "start"),
               None)
    if ctl is None:
        raise RecordingError("the recording holds no episode start (control) message")
    mine = [m for _, _, m in messages if getattr(m, "episode", None) == ctl.episode]
    batches: dict[tuple[int, int], ip.MeasurementBatch] = {}
    intents: dict[tuple[int, int], ip.Intent] = {}
    odom: dict[int, list] = {j: [] for j in range(ctl.agents)}
    for m in mine:
        if isinstance(m, ip.MeasurementBatch) and m.agent < ctl.agents:
            batches.setdefault((m.agent, m.seq), m)
            if m.intent is not None:  # the decision's intent travels in its batch
                intents.setdefault((m.agent, m.seq), m.intent)
        elif isinstance(m, ip.Intent):
            intents.setdefault((m.agent, m.seq), m)
        elif isinstance(m, ip.Odom) and m.agent < ctl.agents:
            odom[m.agent].append(m)
    steps = []  # (decision distance, agent, seq, batch)
    for j in range(ctl.agents):
        before = 0.0
        for seq in range(max((s for a, s in batches if a == j), default=-1) + 1):
            b = batches.get((j, seq))
            if b is None:
                break  # a gap: what follows cannot be placed
            steps.append((before, j, seq, b))
            before = b.distance
    steps.sort(key=lambda s: (s[0], s[1]))
    # Odometry after a decision carries where its move ended.
    ends = {(j, round(o.distance, 9)): o.position.tolist() for j in odom for o in odom[j]}
    start = start_point(ctl.seed).tolist()
    paths = {j: [start] for j in range(ctl.agents)}
    decisions, intent_log, measurements = [], [], []
    for before, j, seq, b in steps:
        decisions.append({"agent": j, "distance": before, "seconds": None, "timings": {}})
        end = ends.get((j, round(b.distance, 9)))
        # The path through the measurement points (taken along it) to the move's end.
        for xy in b.points.tolist() + ([end] if end is not None else []):
            if np.linalg.norm(np.subtract(xy, paths[j][-1])) > 1e-9:
                paths[j].append(xy)
        measurements += [[j, float(x), float(y), float(v)]
                         for (x, y), v in zip(b.points, b.values, strict=True)]
        it = intents.get((j, seq))
        if it is not None:
            wp = ([end] if end is not None else []) + it.waypoints.tolist()
            intent_log.append({"agent": j, "distance": before, "mean": it.mean.tolist(),
                               "cov": it.cov.tolist(), "waypoints": wp})
    scores = [m for _, _, m in messages if isinstance(m, ip.Score)]
    curve = [[s.distance, s.trace] for s in scores]
    specs = {j: ctl.planners.get(j, "?") for j in range(ctl.agents)}
    return episode_record(
        seed=ctl.seed, planner=planner_label(specs), agents=ctl.agents,
        scenario=ctl.scenario, trace_curve=curve, wall_time_s=None, decisions=decisions,
        paths=[paths[j] for j in range(ctl.agents)], intents=intent_log,
        measurements=measurements,
        stuck_agents=[j for before, j, _, b in steps if b.distance - before <= EPS],
        planners=specs, episode=ctl.episode, lockstep=ctl.lockstep,
        distances=[max([0.0] + [b.distance for (a, _), b in batches.items() if a == j])
                   for j in range(ctl.agents)])


def record_from_mcap(path: Path) -> dict:
    return record_from_messages(decoded(path))
