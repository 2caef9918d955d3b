"""intent_proto: messages, codec, counters and keys, with real payloads (no mocks)."""

from __future__ import annotations

import subprocess
import sys
import threading

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError

import intent_proto as ip
from intent_proto import keys

# --- helpers ---------------------------------------------------------------------------------


def wire_array(a: np.ndarray, dtype: str | None = None, shape: list | None = None) -> dict:
    """An array map written by hand, so that the tests check the wire format independently."""
    a = np.asarray(a)
    return {
        "dtype": dtype or a.dtype.name,
        "shape": list(a.shape) if shape is None else shape,
        "bytes": np.ascontiguousarray(a).tobytes(),
    }


def raw(type_name: str, body: dict, v: int = 1) -> bytes:
    return msgpack.packb({"v": v, "type": type_name, "body": body}, use_bin_type=True)


def odom_body(**override) -> dict:
    body = {
        "agent": 1,
        "position": wire_array(np.array([0.25, 0.75])),
        "distance": 0.5,
        "remaining": 2.5,
        "done": False,
        "heartbeat": 7,
        "stamp": 1700000000.0,
        "episode": "ep-0",
    }
    body.update(override)
    return body


def intent_body(cov) -> dict:
    return {
        "agent": 0,
        "episode": "ep-0",
        "mean": wire_array(np.array([0.5, 0.5])),
        "cov": wire_array(np.asarray(cov, dtype=np.float64)),
        "waypoints": wire_array(np.array([[0.4, 0.5], [0.6, 0.5]])),
        "distance": 1.0,
        "stamp": 1.0,
        "seq": 3,
    }


def samples() -> list[ip.Message]:
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, size=(5, 2))
    return [
        ip.Control(
            action="start",
            episode="ep-0",
            seed=42,
            scenario={"agents": 3, "budget": 3.0, "mu_th": 0.4, "grid": 30, "noise": 1e-6},
            agents=3,
            lockstep=True,
            planners={0: "greedy", 2: "diffusion:/tmp/ckpt"},
        ),
        ip.Control(action="stop", episode="ep-0", seed=0, scenario={}, agents=1),
        ip.Odom(
            agent=2,
            position=[0.0, 1.0],
            distance=1.25,
            remaining=1.75,
            done=False,
            heartbeat=0,
            stamp=1700000000.5,
            episode="ep-0",
        ),
        ip.MeasurementBatch(
            agent=0, seq=0, episode="ep-0", points=pts, values=rng.normal(size=5), distance=0.3
        ),
        ip.MeasurementBatch(
            agent=0, seq=1, episode="ep-0", points=np.zeros((0, 2)), values=[], distance=0.3
        ),
        ip.Intent(
            agent=1,
            episode="ep-0",
            mean=[0.5, 0.5],
            cov=[[2e-3, 1e-4], [1e-4, 3e-3]],
            waypoints=pts,
            distance=0.7,
            stamp=12.5,
            seq=4,
        ),
        ip.Intent(
            agent=1,
            episode="ep-0",
            mean=[0.5, 0.5],
            cov=np.eye(2) / 28**2,
            waypoints=np.zeros((0, 2)),
            distance=0.0,
            stamp=0.0,
            seq=0,
        ),
        ip.Stats(agent=3, counters={"decoded": 10, "rejected": 2, "rejected.invalid": 2}),
        ip.SwapRequest(checkpoint="/tmp/checkpoints/ft"),
        ip.SwapReply(ok=True, version="3fa9c2e1"),
        ip.SwapReply(ok=False, version="", reason="no model.safetensors"),
        ip.MeasureRequest(agent=0, points=pts),
        ip.MeasureReply(values=rng.normal(size=5)),
        ip.Score(distance=4.5, trace=12.25, measurements=45, stamp=3.0),
        ip.Rollout(
            worker="w-0",
            seq=9,
            version=2,
            payload={
                "obs": rng.normal(size=(4, 3, 8)).astype(np.float32),
                "actions": rng.normal(size=(4, 16)),
                "logp": rng.normal(size=(4,)),
                "mask": np.array([True, False, True, True]),
                "steps": np.arange(4, dtype=np.int32),
                "seeds": [5000, 5001],
                "meta": {"scenario": {"budget": 3.0}, "note": None},
                "return": -1.5,
            },
        ),
        ip.Ack(worker="w-0", seq=9, accepted=False, reason="stale version"),
        ip.PolicyWeights(
            version=3,
            tensors={
                "unet.w": rng.normal(size=(8, 8)).astype(np.float32),
                "unet.b": np.zeros(8, dtype=np.float64),
                "table": np.arange(6, dtype=np.int64).reshape(2, 3),
                "u8": np.arange(3, dtype=np.uint8),
            },
            config={"steps": 10, "fine_tuned": [8, 9]},
        ),
    ]


def reason_of(payload, expect=None) -> str:
    with pytest.raises(ip.DecodeError) as info:
        ip.decode(payload, expect)
    assert info.value.reason in ip.REASONS
    return info.value.reason


# --- round trips -----------------------------------------------------------------------------


def test_every_message_type_has_a_sample():
    assert {type(m).__name__ for m in samples()} == set(ip.MESSAGE_TYPES)


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    payload = ip.encode(msg)
    assert isinstance(payload, bytes)
    back = ip.decode(payload)
    assert back == msg
    assert ip.decode(payload, type(msg)) == msg
    assert ip.decode(bytearray(payload), (ip.Ack, type(msg))) == msg
    assert ip.decode(memoryview(payload)) == msg
    for name in type(msg).model_fields:  # decoded arrays cannot be written to
        value = getattr(back, name)
        if isinstance(value, np.ndarray):
            assert not value.flags.writeable
    msg.model_dump_json()  # arrays serialise to JSON for logs and records


def test_envelope_on_the_wire():
    msg = samples()[2]
    envelope = msgpack.unpackb(ip.encode(msg))
    assert envelope.keys() == {"v", "type", "body"}
    assert envelope["v"] == 1 and envelope["type"] == "Odom"
    assert envelope["body"]["position"] == {
        "dtype": "float64",
        "shape": [2],
        "bytes": np.array([0.0, 1.0], dtype="<f8").tobytes(),
    }
    # a hand-written payload decodes too
    assert ip.decode(raw("Odom", odom_body())).position.tolist() == [0.25, 0.75]


def test_control_planner_keys_stay_ints():
    msg = ip.decode(ip.encode(samples()[0]), ip.Control)
    assert msg.planners == {0: "greedy", 2: "diffusion:/tmp/ckpt"}


def test_big_endian_arrays_are_sent_little_endian():
    tensors = {"w": np.arange(4, dtype=">f8")}
    msg = ip.PolicyWeights(version=0, tensors=tensors, config={})
    back = ip.decode(ip.encode(msg))
    assert back.tensors["w"].tolist() == [0.0, 1.0, 2.0, 3.0]
    assert back.tensors["w"].dtype == np.float64


def test_messages_are_frozen_and_own_their_arrays():
    points = np.array([[0.1, 0.2]])
    msg = ip.MeasureRequest(agent=0, points=points)
    points[0, 0] = 0.9
    assert msg.points[0, 0] == 0.1
    with pytest.raises(ValueError):
        msg.points[0, 0] = 0.5
    with pytest.raises(ValidationError):
        msg.agent = 3


# --- model validation ------------------------------------------------------------------------


def test_models_validate():
    good = samples()[2].model_dump()
    with pytest.raises(ValidationError):
        ip.Odom(**{**good, "position": [np.nan, 0.5]})
    with pytest.raises(ValidationError):
        ip.Odom(**{**good, "position": [0.5, 1.01]})
    with pytest.raises(ValidationError):
        ip.Odom(**{**good, "position": [0.5, 0.5, 0.5]})
    with pytest.raises(ValidationError):
        ip.Odom(**{**good, "distance": float("inf")})
    with pytest.raises(ValidationError):
        ip.Odom(**{**good, "remaining": -0.1})
    with pytest.raises(ValidationError):
        ip.Odom(**{**good, "heartbeat": -1})
    with pytest.raises(ValidationError):
        ip.Odom(**{**good, "extra": 1})
    # the border of the map, within the tolerance
    ip.Odom(**{**good, "position": [-1e-7, 1 + 1e-7]})
    with pytest.raises(ValidationError):
        ip.MeasurementBatch(
            agent=0, seq=0, episode="e", points=[[0.1, 0.1]], values=[1.0, 2.0], distance=0
        )
    with pytest.raises(ValidationError):
        ip.Control(action="pause", episode="e", seed=0, scenario={}, agents=1)
    with pytest.raises(ValidationError):
        ip.Control(action="start", episode="e", seed=0, scenario={}, agents=0)
    with pytest.raises(ValidationError):  # planner for an agent that does not exist
        ip.Control(action="start", episode="e", seed=0, scenario={}, agents=2, planners={2: "x"})
    with pytest.raises(ValidationError):
        ip.Control(action="start", episode="e", seed=0, scenario={"mu": np.nan}, agents=1)
    with pytest.raises(ValidationError):
        ip.Ack(worker="a/b", seq=0, accepted=True)


@pytest.mark.parametrize(
    "cov",
    [
        [[1e-3, 2e-4], [1e-4, 1e-3]],  # not symmetric
        [[1e-3, 0.0], [0.0, -1e-3]],  # not positive definite
        [[1.0, 2.0], [2.0, 1.0]],  # symmetric, indefinite
        [[0.0, 0.0], [0.0, 0.0]],
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],  # wrong shape
    ],
)
def test_bad_covariance(cov):
    with pytest.raises(ValidationError) as info:
        ip.Intent(
            agent=0, episode="e", mean=[0.5, 0.5], cov=cov, waypoints=[], distance=0, stamp=0, seq=0
        )
    assert [e["loc"] for e in info.value.errors()] == [("cov",)]


def test_covariance_symmetry_tolerance_is_relative():
    cov = np.array([[2e-3, 1e-4], [1e-4 * (1 + 1e-12), 3e-3]])
    msg = ip.Intent(
        agent=0, episode="e", mean=[0.5, 0.5], cov=cov, waypoints=[], distance=0, stamp=0, seq=0
    )
    assert msg.waypoints.shape == (0, 2)


@pytest.mark.parametrize("bad", [np.array(["abcde"]), np.array([{}], dtype=object)])
def test_dtype_whitelist_in_models(bad):
    with pytest.raises(ValidationError):
        ip.PolicyWeights(version=0, tensors={"w": bad})
    with pytest.raises(ValidationError):
        ip.Rollout(worker="w", seq=0, version=0, payload={"x": bad})
    with pytest.raises(ValidationError):
        ip.MeasureReply(values=bad)


def test_free_form_payload_rejects_non_finite_and_odd_values():
    for payload in ({"x": np.array([1.0, np.inf])}, {"x": [float("nan")]}, {"x": object()}):
        with pytest.raises(ValidationError):
            ip.Rollout(worker="w", seq=0, version=0, payload=payload)


# --- rejection reasons -----------------------------------------------------------------------


def test_not_msgpack():
    rng = np.random.default_rng(1)
    assert reason_of(b"\xc1" + rng.bytes(64)) == "not_msgpack"  # 0xc1 is never valid msgpack
    good = ip.encode(samples()[2])
    assert reason_of(good[:-5]) == "not_msgpack"  # truncated
    assert reason_of(good + b"\x00") == "not_msgpack"  # trailing data
    assert reason_of(b"") == "not_msgpack"
    assert reason_of("a string") == "not_msgpack"
    assert reason_of(None) == "not_msgpack"
    assert reason_of(12) == "not_msgpack"
    assert reason_of(msgpack.packb(msgpack.Timestamp(1, 0))) == "not_msgpack"  # ext type


def test_bad_envelope():
    assert reason_of(msgpack.packb([1, "Odom", {}])) == "bad_envelope"
    assert reason_of(msgpack.packb({"v": 1, "type": "Odom"})) == "bad_envelope"
    assert reason_of(msgpack.packb({"v": 1, "type": "Odom", "body": {}, "x": 0})) == "bad_envelope"
    assert reason_of(msgpack.packb({"v": 1, "type": "Odom", "body": [1]})) == "bad_envelope"
    assert reason_of(msgpack.packb(7)) == "bad_envelope"


def test_bad_version():
    assert reason_of(raw("Odom", odom_body(), v=2)) == "bad_version"
    assert reason_of(raw("Odom", odom_body(), v=0)) == "bad_version"
    assert reason_of(msgpack.packb({"v": "1", "type": "Odom", "body": {}})) == "bad_version"
    assert reason_of(msgpack.packb({"v": True, "type": "Odom", "body": {}})) == "bad_version"


def test_unknown_and_unexpected_type():
    assert reason_of(raw("Pickle", {})) == "unknown_type"
    assert reason_of(raw("Message", {})) == "unknown_type"
    assert reason_of(msgpack.packb({"v": 1, "type": 3, "body": {}})) == "unknown_type"
    odom = ip.encode(samples()[2])
    assert reason_of(odom, ip.Intent) == "unexpected_type"
    assert reason_of(odom, (ip.Intent, ip.MeasurementBatch)) == "unexpected_type"


@pytest.mark.parametrize(
    "position",
    [
        {"dtype": "object", "shape": [2], "bytes": b"\x00" * 16},
        {"dtype": "O", "shape": [2], "bytes": b"\x00" * 16},
        {"dtype": "<U5", "shape": [1], "bytes": "abcde".encode("utf-32-le")},
        {"dtype": "float16", "shape": [2], "bytes": b"\x00" * 4},
        {"dtype": "float64", "shape": [3], "bytes": b"\x00" * 16},  # byte count mismatch
        {"dtype": "float64", "shape": [-2], "bytes": b"\x00" * 16},
        {"dtype": "float64", "shape": [2.0], "bytes": b"\x00" * 16},
        {"dtype": "float64", "shape": 2, "bytes": b"\x00" * 16},
        {"dtype": "float64", "shape": [2], "bytes": "0" * 16},
        {"dtype": "float64", "shape": [0, 2**62, 2**62], "bytes": b""},
        {"dtype": "bool", "shape": [2], "bytes": b"\x01\x02"},
    ],
)
def test_bad_array(position):
    assert reason_of(raw("Odom", odom_body(position=position))) == "bad_array"


@pytest.mark.parametrize(
    "body",
    [
        odom_body(position=wire_array(np.array([np.nan, 0.5]))),  # NaN position
        odom_body(position=wire_array(np.array([0.5, np.inf]))),
        odom_body(position=wire_array(np.array([1.5, 0.5]))),  # off the map
        odom_body(position=wire_array(np.array([0.5, -0.01]))),
        odom_body(position=wire_array(np.array([0.5, 0.5, 0.5]))),  # wrong shape
        odom_body(position=wire_array(np.array([[0.5, 0.5]]))),
        odom_body(position=wire_array(np.array([True, False]))),  # bools are not coordinates
        odom_body(distance=float("nan")),
        odom_body(stamp=float("-inf")),
        odom_body(agent=-1),
        odom_body(extra=1),
        {k: v for k, v in odom_body().items() if k != "episode"},  # missing field
        {**odom_body(), 5: "int key"},
    ],
)
def test_invalid_odom(body):
    assert reason_of(raw("Odom", body), ip.Odom) == "invalid"


@pytest.mark.parametrize(
    "cov",
    [
        [[1e-3, 2e-4], [1e-4, 1e-3]],  # not symmetric
        [[1e-3, 0.0], [0.0, -1e-3]],  # not positive definite
        [[1.0, 2.0], [2.0, 1.0]],
        [[np.nan, 0.0], [0.0, 1.0]],
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
    ],
)
def test_invalid_intent_covariance(cov):
    with pytest.raises(ip.DecodeError) as info:
        ip.decode(raw("Intent", intent_body(cov)), ip.Intent)
    assert info.value.reason == "invalid" and info.value.detail.startswith("cov: ")
    assert ip.decode(raw("Intent", intent_body(np.eye(2) * 1e-3))).cov[0, 0] == 1e-3


def test_invalid_measurements_off_map_and_mismatched():
    body = {
        "agent": 0,
        "seq": 0,
        "episode": "e",
        "points": wire_array(np.array([[0.2, 0.2], [0.2, 1.2]])),
        "values": wire_array(np.array([1.0, 2.0])),
        "distance": 0.0,
    }
    assert reason_of(raw("MeasurementBatch", body)) == "invalid"
    body["points"] = wire_array(np.array([[0.2, 0.2]]))
    assert reason_of(raw("MeasurementBatch", body)) == "invalid"


def test_oversize():
    # over the cap of what the receiver expects: refused before unpacking
    assert reason_of(b"\x00" * (ip.SMALL_CAP + 1), ip.Odom) == "oversize"
    # a well-formed Odom envelope over its own cap, with no expect
    padded = raw("Odom", odom_body(pad=b"x" * ip.SMALL_CAP))
    assert ip.SMALL_CAP < len(padded) < ip.LARGE_CAP
    assert reason_of(padded) == "oversize"
    assert reason_of(padded, (ip.Odom, ip.Rollout)) == "oversize"
    # rollouts and weights have the large cap
    assert reason_of(b"\x00" * (ip.LARGE_CAP + 1)) == "oversize"
    big = ip.Rollout(worker="w", seq=0, version=0, payload={"x": np.zeros(20_000)})
    assert ip.decode(ip.encode(big), ip.Rollout) == big
    # the sender learns of an oversize message at once
    many = np.full((4000, 2), 0.5)
    batch = ip.MeasurementBatch(
        agent=0, seq=0, episode="e", points=many, values=np.zeros(4000), distance=0
    )
    with pytest.raises(ValueError, match="cap"):
        ip.encode(batch)


def test_decode_error_carries_reason_and_detail():
    with pytest.raises(ip.DecodeError) as info:
        ip.decode(raw("Odom", odom_body(distance=-1.0)))
    assert info.value.reason == "invalid"
    assert "distance" in info.value.detail
    assert str(info.value).startswith("invalid: ")
    assert isinstance(info.value, ValueError)


# --- safe_decode and the counter -------------------------------------------------------------


def test_safe_decode_counts():
    counter = ip.RejectCounter()
    odom = ip.encode(samples()[2])
    assert ip.safe_decode(odom, ip.Odom, counter) == samples()[2]
    assert ip.safe_decode(odom, ip.Intent, counter) is None
    assert ip.safe_decode(b"\xc1", None, counter) is None
    assert ip.safe_decode(odom, "not a type", counter) is None  # even a bug is just counted
    assert counter.count("fused") == 1
    assert counter.count("fused", 2) == 3
    assert counter.get("never") == 0
    assert counter.snapshot() == {
        "decoded": 1,
        "decoded.Odom": 1,
        "fused": 3,
        "rejected": 3,
        "rejected.invalid": 1,
        "rejected.not_msgpack": 1,
        "rejected.unexpected_type": 1,
    }


def test_counter_is_thread_safe():
    counter = ip.RejectCounter()

    def work():
        for _ in range(2000):
            counter.ok("Odom")
            counter.reject("invalid")

    threads = [threading.Thread(target=work) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert counter.get("decoded") == counter.get("rejected.invalid") == 16000


def _mutate(rng: np.random.Generator, payload: bytes) -> bytes:
    data = bytearray(payload)
    kind = rng.integers(6)
    if kind == 0:  # flip a few bits
        for i in rng.integers(0, len(data), size=rng.integers(1, 6)):
            data[i] ^= 1 << int(rng.integers(8))
    elif kind == 1:  # overwrite a few bytes
        for i in rng.integers(0, len(data), size=rng.integers(1, 6)):
            data[i] = int(rng.integers(256))
    elif kind == 2:  # truncate
        data = data[: rng.integers(0, len(data))]
    elif kind == 3:  # insert junk
        i = int(rng.integers(0, len(data) + 1))
        data[i:i] = rng.bytes(int(rng.integers(1, 16)))
    elif kind == 4:  # random bytes
        data = bytearray(rng.bytes(int(rng.integers(0, 200))))
    # kind 5: unchanged, a valid payload
    return bytes(data)


def test_safe_decode_never_raises_on_fuzz():
    rng = np.random.default_rng(2024)
    valid = [ip.encode(m) for m in samples()]
    valid += [raw("Intent", intent_body(np.eye(2) * 1e-3)), raw("Odom", odom_body())]
    counter = ip.RejectCounter()
    fed = 1000
    decoded = 0
    for _ in range(fed):
        payload = _mutate(rng, valid[rng.integers(len(valid))])
        expect = [None, ip.Odom, (ip.Intent, ip.MeasurementBatch)][rng.integers(3)]
        msg = ip.safe_decode(payload, expect, counter)
        decoded += msg is not None
    snap = counter.snapshot()
    assert snap.get("decoded", 0) == decoded
    assert snap.get("decoded", 0) + snap.get("rejected", 0) == fed
    reasons = {k.split(".", 1)[1]: v for k, v in snap.items() if k.startswith("rejected.")}
    assert sum(reasons.values()) == snap.get("rejected", 0)
    assert set(reasons) <= set(ip.REASONS)
    assert 0 < decoded < fed and len(reasons) >= 4  # the fuzz reached past the first checks


# --- keys ------------------------------------------------------------------------------------


def test_keys():
    assert keys.control("t1") == "aid/t1/control"
    assert keys.odom("t1", 0) == "aid/t1/agent/0/odom"
    assert keys.measurements("t1", 2) == "aid/t1/agent/2/measurements"
    assert keys.intent("t1", np.int64(3)) == "aid/t1/agent/3/intent"
    assert keys.stats("t1", 4) == "aid/t1/agent/4/stats"
    assert keys.swap("t1", 5) == "aid/t1/agent/5/swap"
    assert keys.world_measure("t1") == "aid/t1/world/measure"
    assert keys.score("t1") == "aid/t1/score"
    assert keys.alive("t1", "agent", 2) == "aid/t1/alive/agent/2"
    assert keys.alive("t1", "world", 0) == "aid/t1/alive/world/0"
    assert keys.rollout("run-1", "w_3") == "aid/train/run-1/rollout/w_3"
    assert keys.rollout_wildcard("run-1") == "aid/train/run-1/rollout/*"
    assert keys.ack("run-1", "w_3") == "aid/train/run-1/ack/w_3"
    assert keys.policy("run-1") == "aid/train/run-1/policy"
    assert keys.agent_wildcard("t1", "intent") == "aid/t1/agent/*/intent"
    assert keys.alive_wildcard("t1") == "aid/t1/alive/**"


@pytest.mark.parametrize("team", ["", "a b", "a/b", "a*", "é", "train", None, 3])
def test_bad_team(team):
    with pytest.raises(ValueError, match="team"):
        keys.control(team)


@pytest.mark.parametrize("agent_id", [-1, 1.0, "1", True, None])
def test_bad_id(agent_id):
    with pytest.raises(ValueError, match="id"):
        keys.odom("t", agent_id)


def test_bad_names_and_kinds():
    with pytest.raises(ValueError, match="kind"):
        keys.agent_wildcard("t", "pose")
    with pytest.raises(ValueError, match="role"):
        keys.alive("t", "", 0)
    with pytest.raises(ValueError, match="worker"):
        keys.rollout("r", "w/1")
    with pytest.raises(ValueError, match="run"):
        keys.policy("**")


def test_parse_agent_key():
    for kind in keys.AGENT_KINDS:
        key = keys.agent_key("team_A", 12, kind)
        assert keys.parse_agent_key(key) == ("team_A", 12, kind)
    assert keys.parse_alive_key(keys.alive("t", "monitor", 0)) == ("t", "monitor", 0)


@pytest.mark.parametrize(
    "key",
    [
        "",
        "aid/t/agent/0",
        "aid/t/agent/0/odom/x",
        "xyz/t/agent/0/odom",
        "aid/t/world/0/odom",
        "aid/t/agent/-1/odom",
        "aid/t/agent/01/odom",
        "aid/t/agent/+1/odom",
        "aid/t/agent/a/odom",
        "aid/t/agent/*/odom",
        "aid/t/agent/0/pose",
        "aid/a b/agent/0/odom",
        "aid//agent/0/odom",
        "aid/train/agent/0/odom",
    ],
)
def test_parse_agent_key_rejects(key):
    with pytest.raises(ValueError, match="bad key"):
        keys.parse_agent_key(key)


def test_imports_nothing_heavy():
    code = (
        "import sys, intent_proto; "
        "bad = {'zenoh', 'torch', 'belief_service', 'agent_node', 'launcher', 'trainer'}; "
        "print(sorted(bad & {m.split('.')[0] for m in sys.modules}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
