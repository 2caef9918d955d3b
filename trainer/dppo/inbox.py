"""The trainer's end of the rollout and ack keys: which seeds of the iteration are in, who
is alive and holds which policy version, and the acknowledgement of every rollout (written
to disk first, so an ack is never lost work). Callbacks run on zenoh's threads."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import zenoh

import intent_proto as ip
from belief_service.core import atomic
from belief_service.transport import bus
from trainer.dppo.rollout import check_payload


class Inbox:
    """The trainer's end of the rollout and ack keys (callbacks run on zenoh's threads)."""

    def __init__(self, session, run: str, ft_steps: int):
        self.session, self.run, self.ft_steps = session, run, ft_steps
        self.lock = threading.Lock()
        self.counters = ip.RejectCounter()
        self.heard: dict[str, float] = {}  # worker -> last time heard (monotonic)
        self.have: dict[str, int] = {}  # worker -> the policy version it holds (hello)
        self.version, self.seeds, self.dir = -1, set(), None
        self.received: dict[int, str] = {}  # seed -> rollout id "worker:seq"
        self.ids: set[str] = set()  # acknowledged rollout ids of the current iteration
        self.assigned: dict[int, str] = {}  # seed -> worker
        self.acks: dict[str, object] = {}
        self.sub = session.declare_subscriber(ip.keys.rollout_wildcard(run), self._on_rollout)

    def open(self, version: int, seeds: list[int], directory: Path) -> None:
        """Start collecting `seeds` for `version`; rollouts already on disk (a resumed
        iteration) count as received and acknowledged."""
        directory.mkdir(parents=True, exist_ok=True)
        received, ids = {}, set()
        for f in sorted(directory.glob("*.msg")):
            msg = ip.decode(f.read_bytes(), ip.Rollout)
            seed = int(msg.payload["seed"])
            if msg.version == version and seed in seeds and seed not in received:
                received[seed] = f"{msg.worker}:{msg.seq}"
                ids.add(received[seed])
        with self.lock:
            self.version, self.seeds, self.dir = version, set(seeds), directory
            self.received, self.ids, self.assigned = received, ids, {}

    def missing(self) -> list[int]:
        with self.lock:
            return sorted(self.seeds - set(self.received))

    def live(self, timeout: float) -> list[str]:
        now = time.monotonic()
        with self.lock:
            return sorted(w for w, t in self.heard.items() if now - t < timeout)

    def lacking(self, timeout: float) -> list[str]:
        """Live workers that do not hold the current version."""
        live = set(self.live(timeout))
        with self.lock:
            return sorted(w for w in live if self.have.get(w, -1) != self.version)

    def assign(self, timeout: float) -> bool:
        """Give each missing seed whose worker is gone (or that has none) to the live
        worker with the fewest; True when the assignment changed."""
        live = self.live(timeout)
        if not live:
            return False
        with self.lock:
            missing = sorted(self.seeds - set(self.received))
            load = {w: 0 for w in live}
            for s in missing:
                if self.assigned.get(s) in load:
                    load[self.assigned[s]] += 1
            orphans = [s for s in missing if self.assigned.get(s) not in load]
            for s in orphans:
                w = min(live, key=lambda w: (load[w], w))
                self.assigned[s], load[w] = w, load[w] + 1
            return bool(orphans)

    def assignment(self) -> dict[str, list[int]]:
        with self.lock:
            out: dict[str, list[int]] = {}
            for s in sorted(self.seeds - set(self.received)):
                if s in self.assigned:
                    out.setdefault(self.assigned[s], []).append(s)
            return out

    def _on_rollout(self, sample: zenoh.Sample) -> None:
        data = bus.payload_bytes(sample)
        msg = ip.safe_decode(data, ip.Rollout, self.counters)
        if msg is None:
            return
        if str(sample.key_expr).rsplit("/", 1)[-1] != msg.worker:
            self.counters.reject("wrong_key")
            return
        with self.lock:
            self.heard[msg.worker] = time.monotonic()
            if msg.payload.get("kind") == "hello":
                self.have[msg.worker] = int(msg.payload.get("have", -1))
                return
            accepted, reason = self._accept(msg, data)
        self.counters.count(f"ack.{reason or 'accepted'}")
        self._ack(msg.worker, msg.seq, accepted, reason)

    def _accept(self, msg: ip.Rollout, data: bytes) -> tuple[bool, str]:
        """Under the lock: persist before acknowledging, so an ack is never lost work."""
        rid = f"{msg.worker}:{msg.seq}"
        if rid in self.ids:
            return True, "duplicate"  # its ack was lost: say yes again, count it once
        if msg.version != self.version:
            return False, "stale"  # not on-policy for this update
        seed = msg.payload.get("seed")
        if seed not in self.seeds or seed in self.received:
            return False, "seed-done"
        try:
            self.check(msg.payload)
        except ValueError:
            return False, "invalid"
        atomic.write_bytes(self.dir / f"{seed}-{msg.worker}-{msg.seq}.msg", data)
        self.received[seed] = rid
        self.ids.add(rid)
        return True, ""

    def check(self, payload: dict) -> None:
        """ValueError unless the payload is a well-formed rollout (PPO's inbox overrides)."""
        check_payload(payload, self.ft_steps)

    def _ack(self, worker: str, seq: int, accepted: bool, reason: str) -> None:
        pub = self.acks.get(worker)
        if pub is None:
            pub = self.acks[worker] = self.session.declare_publisher(
                ip.keys.ack(self.run, worker), congestion_control=bus.BLOCK)
        pub.put(ip.encode(ip.Ack(worker=worker, seq=seq, accepted=accepted, reason=reason)))

    def close(self) -> None:
        self.sub.undeclare()
        for pub in self.acks.values():
            pub.undeclare()
