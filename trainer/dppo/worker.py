"""A DPPO rollout worker: runs team episodes with the trainer's current policy and publishes
them as rollouts. Spawned by `aid train dppo`, or started by hand on any host:

    python -m trainer.dppo.worker --connect tcp/HOST:7447 --run NAME --init CHECKPOINT_DIR

--init is the pretrained checkpoint the run fine-tunes (its frozen part); the trainer
sends only what changes (the fine-tuned denoiser, and the critic) and refuses nothing
silently: a different base checkpoint is an error here.

Loop: take the newest policy message (only between episodes: an episode runs with one
version), run the next assigned seed not yet run for this version, publish the rollout,
keep it until acknowledged, resend it after --resend seconds, and drop it once the
trainer has moved to a newer version (it would be stale). A heartbeat thread publishes a
hello every second: the trainer's view of who is alive and which version each holds.
"""

from __future__ import annotations

import argparse
import copy
import os
import socket
import sys
import threading
import time

import numpy as np
import torch
import zenoh

import intent_proto as ip
from agent_node.policy.checkpoint import LoadedPolicy, load_checkpoint
from belief_service.core.scenario import Scenario
from belief_service.transport import bus
from trainer.dppo.core import DPPOConfig
from trainer.dppo.rollout import collect_episode


def default_name() -> str:
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())
    return f"{host or 'worker'}-{os.getpid()}"


class Worker:
    def __init__(self, session, run: str, name: str, base: LoadedPolicy,
                 resend_s: float = 5.0, log=print):
        self.session, self.run, self.name, self.base = session, run, name, base
        self.resend_s, self.log = resend_s, log
        self.lock = threading.Lock()
        self.counters = ip.RejectCounter()
        self.latest: ip.PolicyWeights | None = None  # newest message, applied between episodes
        self.received = -1  # newest version seen (what hellos report)
        self.version, self.policy, self.assigned = -1, None, []
        self.scenario: Scenario | None = None
        self.dppo: DPPOConfig | None = None
        self.ran: set[tuple[int, int]] = set()  # (version, seed) already run
        self.unacked: dict[int, list] = {}  # seq -> [version, payload bytes, last sent]
        self.seq = 1  # 0 is the hellos'
        self.pub = session.declare_publisher(ip.keys.rollout(run, name),
                                             congestion_control=bus.BLOCK)
        self.subs = [session.declare_subscriber(ip.keys.policy(run), self._on_policy),
                     session.declare_subscriber(ip.keys.ack(run, name), self._on_ack)]

    # ---- callbacks (zenoh threads) ----
    def _on_policy(self, sample: zenoh.Sample) -> None:
        msg = ip.safe_decode(bus.payload_bytes(sample), ip.PolicyWeights, self.counters)
        if msg is not None:
            with self.lock:
                self.latest, self.received = msg, max(self.received, msg.version)

    def _on_ack(self, sample: zenoh.Sample) -> None:
        msg = ip.safe_decode(bus.payload_bytes(sample), ip.Ack, self.counters)
        if msg is not None and msg.worker == self.name:
            with self.lock:
                self.unacked.pop(msg.seq, None)
            self.counters.count(f"ack.{msg.reason or 'accepted'}")

    def hello(self) -> None:
        with self.lock:
            have, pending = self.received, len(self.unacked)
        self.pub.put(ip.encode(ip.Rollout(worker=self.name, seq=0, version=max(have, 0),
                                          payload={"kind": "hello", "have": have,
                                                   "unacked": pending})))

    # ---- main thread ----
    def apply_latest(self) -> bool:
        """Switch to the newest policy message; True when the trainer says stop."""
        with self.lock:
            msg, self.latest = self.latest, None
        if msg is None:
            return False
        cfg = msg.config
        if cfg.get("stop"):
            return True
        if cfg.get("base") != self.base.version:
            raise SystemExit(f"worker {self.name}: the trainer fine-tunes base checkpoint "
                             f"{cfg.get('base')}, --init is {self.base.version}")
        if msg.version != self.version:
            self.policy = self._policy(msg)
            self.version = msg.version
            with self.lock:  # older rollouts would be stale: stop resending them
                for seq in [s for s, u in self.unacked.items() if u[0] < self.version]:
                    del self.unacked[seq]
        self.config = cfg  # what a subclass's collect may need beyond the DPPO settings
        self.scenario = Scenario(**cfg["scenario"])
        self.dppo = DPPOConfig.from_dict(cfg["dppo"])
        self.assigned = list(cfg.get("assign", {}).get(self.name, []))
        return False

    def _policy(self, msg: ip.PolicyWeights) -> LoadedPolicy:
        b = self.base
        groups: dict[str, dict] = {}
        for key, arr in msg.tensors.items():
            prefix, name = key.split(".", 1)
            groups.setdefault(prefix, {})[name] = torch.from_numpy(np.array(arr))
        ft = copy.deepcopy(b.denoiser)
        ft.load_state_dict(groups["ft_denoiser"])
        ft_enc = None
        if "ft_encoder" in groups:
            ft_enc = copy.deepcopy(b.encoder)
            ft_enc.load_state_dict(groups["ft_encoder"])
        return LoadedPolicy(config=b.config, encoder=b.encoder, denoiser=b.denoiser,
                            ft_denoiser=ft.eval(), ft_encoder=ft_enc and ft_enc.eval(),
                            version=f"dppo-v{msg.version}", meta={},
                            planning=b.planning)  # the scoring is part of the environment

    def resend(self) -> None:
        now = time.monotonic()
        with self.lock:
            due = [(s, u) for s, u in self.unacked.items() if now - u[2] > self.resend_s]
            for _, u in due:
                u[2] = now
        for _, u in due:
            self.pub.put(u[1])

    def next_seed(self) -> int | None:
        return next((s for s in self.assigned if (self.version, s) not in self.ran), None)

    def run_one(self, seed: int) -> None:
        t0 = time.monotonic()
        payload = self.collect(seed)
        data = ip.encode(ip.Rollout(worker=self.name, seq=self.seq, version=self.version,
                                    payload=payload))
        with self.lock:
            self.unacked[self.seq] = [self.version, data, time.monotonic()]
        self.pub.put(data)
        self.ran.add((self.version, seed))
        self.log(f"worker {self.name}: seed {seed} v{self.version} seq {self.seq}, "
                 f"{len(payload['rewards'])} decisions, trace {payload['final_trace']:.2f}, "
                 f"{time.monotonic() - t0:.1f} s")
        self.seq += 1

    def collect(self, seed: int) -> dict:
        """One team episode with the current policy -> its rollout payload."""
        return collect_episode(self.policy, self.scenario, seed, self.dppo)

    def loop(self, stop: threading.Event) -> None:
        while not stop.is_set():
            if self.apply_latest():
                self.log(f"worker {self.name}: the trainer is done")
                return
            self.resend()
            seed = self.next_seed() if self.policy is not None else None
            if seed is None:
                stop.wait(0.05)
            else:
                self.run_one(seed)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.pub.undeclare()


def main(argv=None, make_worker=None, prog="python -m trainer.dppo.worker", doc=__doc__) -> int:
    """make_worker(session, args, name) -> Worker: another trainer's worker (trainer/ppo/run.py)
    on the same transport; by default the DPPO worker of --init."""
    ap = argparse.ArgumentParser(prog=prog, description=doc,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", default=bus.endpoint(bus.DEFAULT_PORT),
                    help="router endpoint, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--run", required=True, help="the training run's name (aid/train/<run>/)")
    ap.add_argument("--init", required=make_worker is None,
                    help="the pretrained checkpoint being fine-tuned")
    ap.add_argument("--name", default=None, help="worker name [default: <host>-<pid>]")
    ap.add_argument("--parent", type=int, default=None, help="exit when this process is gone")
    ap.add_argument("--credentials", default=None,
                    help="this worker's credential file (mode 0600) [default: none]")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--resend", type=float, default=5.0, help="seconds before a resend")
    args = ap.parse_args(argv)
    name = args.name or default_name()
    try:
        ip.keys.check_name(args.run, "run")
        ip.keys.check_name(name, "worker")
    except ValueError as e:
        print(f"worker: {e}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    stop = bus.stop_event(args.parent)
    base = load_checkpoint(args.init) if make_worker is None else None
    session = bus.open_client(args.connect, args.credentials,
                              max_message=bus.TRAIN_MAX_MESSAGE)
    worker = (Worker(session, args.run, name, base) if make_worker is None
              else make_worker(session, args, name))

    def heartbeat():
        while not stop.is_set():
            try:
                worker.hello()
            except Exception:  # the session is closing
                return
            stop.wait(1.0)

    threading.Thread(target=heartbeat, daemon=True, name="hello").start()
    print(f"worker {name}: run {args.run} via {args.connect}", flush=True)
    try:
        worker.loop(stop)
    finally:
        stop.set()
        worker.close()
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
