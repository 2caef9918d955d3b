"""`aid train dppo`: the DPPO trainer process, its rollout workers, and its bus side.

One trainer (this process) and W rollout workers (`python -m trainer.worker`, spawned here
with subprocess, never forked with a session open; more may join from other hosts). Per
iteration n the trainer publishes the policy of version n with the seeds each worker is to
run, on `aid/train/<run>/policy`. Workers publish one rollout a team episode on
`aid/train/<run>/rollout/<worker>`; the trainer writes each accepted one to disk, then
acknowledges it on `aid/train/<run>/ack/<worker>` (a worker resends what is not
acknowledged). A rollout of another version is "stale": dropped, counted, acked with
accepted=false. A resent one (same worker and seq) is acked again, not counted twice.
Once every seed of the iteration is in, PPO updates the fine-tuned denoiser and the critic,
the new state is committed (train_state.pt, the only commit point), and version n+1 goes out.

Out directory:
    train_state.pt   resume state: weights, optimizers, iteration, next seed, RNG, history
    rollouts/itNNNNN/ the acknowledged rollouts of the current iteration (raw messages)
    last/, best/     checkpoints (DESIGN.md) with ft_denoiser and critic; best by eval trace
    train_log.csv    one row an iteration; curves.png (matplotlib) at the end
    logs/            one log per spawned worker

Hellos: a worker also publishes a tiny rollout with payload {"kind": "hello"} every second
on its rollout key; that is how the trainer learns who is alive and who lacks the policy.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

import intent_proto as ip
from agent_node.policy.checkpoint import LoadedPolicy, load_checkpoint, save_checkpoint
from agent_node.policy.critic import Critic
from belief_service import bus
from belief_service.scenario import DPPO_SEEDS, Scenario
from trainer.dppo_core import DPPOConfig, Learner
from trainer.rollout import batch_from_payloads, check_payload, evaluate

# Batching and step sizes: the reference's (REFERENCE.md), and ours for a 2-core CPU, where
# ~150 iterations of 6 episodes must show learning: 20x the actor lr and 5x the clip, and
# the shaped reward (same objective; with the terminal one the critic explained nothing).
SCALES = {
    "cpu": {"episodes_per_iter": 6, "epochs": 4, "minibatch": 128, "iterations": 150,
            "actor_lr": 2e-4, "clip_base": 5e-3, "clip_final": 5e-2, "reward": "shaped"},
    "reference": {"episodes_per_iter": 50, "epochs": 10, "minibatch": 128, "iterations": 500,
                  "actor_lr": 1e-5, "clip_base": 1e-3, "clip_final": 1e-2,
                  "reward": "terminal"},
}
STATE_FILE = "train_state.pt"
LOG_FILE = "train_log.csv"
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
               "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")
COLUMNS = ["iteration", "version", "wall_s", "episodes", "decisions", "reward_mean",
           "agent_return", "train_trace", "eval_trace", "eval_std", "approx_kl", "clipfrac",
           "ratio_mean", "ratio_min", "ratio_max", "first_ratio_dev", "first_approx_kl",
           "explained_variance", "pg_loss", "v_loss_first_epoch", "v_loss_last_epoch",
           "logprob_gap", "stale", "duplicates", "collect_s", "update_s", "iter_s",
           "actor_updated", "minibatches", "kl_stop"]


@dataclass
class TrainConfig:
    init: Path
    out: Path
    scenario: Scenario
    dppo: DPPOConfig = field(default_factory=DPPOConfig)
    scale: str = "cpu"
    iterations: int = 50
    episodes_per_iter: int = 6
    workers: int = 2  # spawned here; 0: only workers started by hand (--connect)
    run: str | None = None  # key segment aid/train/<run>/; default: the out dir's name
    port: int = bus.DEFAULT_PORT  # our router's port on 127.0.0.1 (0: a free one)
    connect: str | None = None  # join this router instead of starting one
    eval_every: int = 10  # iterations between evaluations (0: only before and at the end)
    eval_seeds: list[int] = field(default_factory=lambda: list(range(100, 130)))
    max_minutes: float | None = None
    resume: bool = False
    threads: int = 2
    seed: int = 0  # minibatch order and the critic's initialisation
    first_seed: int = DPPO_SEEDS.start
    worker_timeout_s: float = 15.0  # a worker silent this long loses its seeds to others
    start_grace_s: float = 20.0  # wait this long for all spawned workers before assigning
    live: bool | None = None  # rich progress (default: when stdout is a tty)


class TrainError(RuntimeError):
    """A run that cannot go on; `param` names the flag to change."""

    def __init__(self, param: str, message: str):
        super().__init__(message)
        self.param = param


def run_name(out: Path) -> str:
    name = "".join(c if c.isalnum() or c in "-_" else "-" for c in out.resolve().name)
    return name or "dppo"


def atomic_bytes(path: Path, data: bytes) -> None:
    """Write then rename: a crash leaves the old file or the new one, never half of one."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


# --------------------------------------------------------------------------- bus side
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

    def _on_rollout(self, sample) -> None:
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
        atomic_bytes(self.dir / f"{seed}-{msg.worker}-{msg.seq}.msg", data)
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


# --------------------------------------------------------------------------- the trainer
class Trainer:
    def __init__(self, cfg: TrainConfig):
        self.cfg, out = cfg, cfg.out
        out.mkdir(parents=True, exist_ok=True)
        state_path = out / STATE_FILE
        if state_path.exists() and not cfg.resume:
            raise TrainError("--resume", f"{out} already holds a run ({STATE_FILE}); use "
                             "--resume or another --out")
        torch.manual_seed(cfg.seed)
        self.base = load_checkpoint(cfg.init)
        b, pc = self.base, self.base.config
        # The fine-tuned copy starts as the pretrained denoiser (or the init's own ft copy).
        self.ft_denoiser = copy.deepcopy(b.ft_denoiser or b.denoiser)
        self.ft_encoder = (copy.deepcopy(b.ft_encoder or b.encoder)
                           if cfg.dppo.train_encoder else None)
        self.critic = b.critic if b.critic is not None else self.new_critic()
        self.learner = Learner(b.ddpm, b.encoder, self.ft_denoiser, self.critic, cfg.dppo,
                               pc.action_scale, self.ft_encoder)
        self.iteration, self.next_seed, self.elapsed = 0, cfg.first_seed, 0.0
        self.rng = np.random.default_rng(cfg.seed)
        self.history: list[dict] = []
        self.best = math.inf
        self.run = cfg.run or run_name(out)
        if cfg.resume and state_path.exists():
            self._load_state(state_path)
        ip.keys.check_name(self.run, "run")
        self.children: list[tuple[int, subprocess.Popen]] = []
        self.respawns = 0
        self.session = self.inbox = self.policy_pub = None
        self.started = time.monotonic()

    def new_critic(self) -> Critic:
        """A critic whose own encoder starts as a copy of the pretrained actor's: a critic
        learned from scratch on a few hundred decisions an iteration explained none of the
        return's variance in our first run (README, DPPO)."""
        critic = Critic(self.base.config)
        critic.encoder.load_state_dict(self.base.encoder.state_dict())
        return critic

    # ---- state ----
    def _load_state(self, path: Path) -> None:
        st = torch.load(path, map_location="cpu", weights_only=True)
        meta = json.loads(st["meta"])
        if meta["base_version"] != self.base.version:
            raise TrainError("--init", f"--init {self.cfg.init} (version {self.base.version})"
                             f" is not the checkpoint this run started from "
                             f"({meta['base_version']})")
        self.ft_denoiser.load_state_dict(st["ft_denoiser"])
        self.critic.load_state_dict(st["critic"])
        if self.ft_encoder is not None:
            if not st["ft_encoder"]:
                raise TrainError("--train-encoder",
                                 "this run did not train the encoder: drop --train-encoder")
            self.ft_encoder.load_state_dict(st["ft_encoder"])
        self.learner.load_state_dict(st["learner"])
        torch.set_rng_state(st["torch_rng"])
        self.rng.bit_generator.state = meta["rng"]
        self.iteration, self.next_seed = meta["iteration"], meta["next_seed"]
        self.history = meta["history"]
        self.best = math.inf if meta["best"] is None else meta["best"]
        self.elapsed = meta["elapsed"]
        self.run = self.cfg.run or meta["run"]

    def save_state(self) -> None:
        """The commit point: everything a resume needs, in one atomically replaced file."""
        meta = {"iteration": self.iteration, "next_seed": self.next_seed,
                "rng": self.rng.bit_generator.state, "history": self.history,
                "best": self.best if math.isfinite(self.best) else None,
                "elapsed": self.elapsed + time.monotonic() - self.started, "run": self.run,
                "base_version": self.base.version}
        st = {"ft_denoiser": self.ft_denoiser.state_dict(), "critic": self.critic.state_dict(),
              "ft_encoder": self.ft_encoder.state_dict() if self.ft_encoder else {},
              "learner": self.learner.state_dict(), "torch_rng": torch.get_rng_state(),
              "meta": json.dumps(meta)}
        path = self.cfg.out / STATE_FILE
        tmp = path.with_name(f".{STATE_FILE}.tmp")
        torch.save(st, tmp)
        os.replace(tmp, path)

    # ---- policy ----
    def policy(self) -> LoadedPolicy:
        """The fine-tuned policy as the bench runs it (ft steps by the fine-tuned copy)."""
        b = self.base
        return LoadedPolicy(config=b.config, encoder=b.encoder, denoiser=b.denoiser,
                            ft_denoiser=self.ft_denoiser, ft_encoder=self.ft_encoder,
                            critic=self.critic, version=f"dppo-v{self.iteration}", meta={},
                            planning=b.planning)

    def weights(self) -> dict[str, np.ndarray]:
        mods = {"ft_denoiser": self.ft_denoiser, "critic": self.critic,
                "ft_encoder": self.ft_encoder}
        return {f"{p}.{k}": v.detach().cpu().numpy() for p, m in mods.items() if m is not None
                for k, v in m.state_dict().items()}

    def publish(self, stop: bool = False) -> None:
        c = self.cfg
        config = {"run": self.run, "iteration": self.iteration, "base": self.base.version,
                  "scenario": c.scenario.model_dump(), "dppo": c.dppo.to_dict(),
                  "assign": self.inbox.assignment(), "stop": stop}
        if stop:
            msg = ip.PolicyWeights(version=self.iteration, tensors={}, config=config)
        else:
            if getattr(self, "_weights_version", None) != self.iteration:
                self._weights = self.weights()  # once a version: encoding copies them anyway
                self._weights_version = self.iteration
            msg = ip.PolicyWeights(version=self.iteration, tensors=self._weights, config=config)
        self.policy_pub.put(ip.encode(msg))
        self.last_publish = time.monotonic()

    # ---- processes ----
    def open_bus(self) -> None:
        c = self.cfg
        if c.connect:
            self.session, self.endpoint = bus.open_client(c.connect), c.connect
        else:
            port = c.port or bus.free_port()
            self.session, self.endpoint = bus.open_router(port), bus.endpoint(port)
        self.bus_opened = time.monotonic()
        self.inbox = self.make_inbox()
        self.policy_pub = self.session.declare_publisher(ip.keys.policy(self.run),
                                                         congestion_control=bus.BLOCK)

    def make_inbox(self) -> Inbox:
        return Inbox(self.session, self.run, self.base.config.ft_steps)

    def worker_command(self) -> list[str]:
        """The spawned worker's command line (PPO's trainer runs its own worker)."""
        return [sys.executable, "-m", "trainer.worker", "--connect", self.endpoint, "--run",
                self.run, "--init", str(Path(self.cfg.init).resolve()), "--parent",
                str(os.getpid())]

    def spawn(self, slot: int) -> None:
        logs = self.cfg.out / "logs"
        logs.mkdir(exist_ok=True)
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **{v: "1" for v in THREAD_VARS}}
        cmd = self.worker_command()
        with open(logs / f"worker-{slot}.log", "a") as f:
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        self.children.append((slot, proc))

    def watch_children(self) -> None:
        """A spawned worker that died is replaced (its seeds go to the others meanwhile)."""
        for slot, proc in list(self.children):
            if proc.poll() is not None:
                self.respawns += 1
                if self.respawns > 3 * max(1, self.cfg.workers):
                    raise TrainError("--workers",
                                     f"workers keep dying (see {self.cfg.out / 'logs'})")
                self.children.remove((slot, proc))
                self.spawn(slot)

    def stop_children(self) -> None:
        deadline = time.monotonic() + 3.0
        for _, p in self.children:
            try:
                p.wait(timeout=max(0.01, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for _, p in self.children:
                if p.poll() is None:
                    try:
                        os.killpg(p.pid, sig)
                    except (ProcessLookupError, PermissionError):
                        pass
            for _, p in self.children:
                try:
                    p.wait(timeout=2.0)
                except subprocess.TimeoutExpired:
                    pass

    # ---- one iteration ----
    def seeds(self) -> list[int]:
        s = list(range(self.next_seed, self.next_seed + self.cfg.episodes_per_iter))
        if s[-1] not in DPPO_SEEDS:
            raise TrainError("--iterations", f"the DPPO training seeds {DPPO_SEEDS.start}-"
                             f"{DPPO_SEEDS.stop - 1} are used up (next {self.next_seed})")
        return s

    def iteration_dir(self) -> Path:
        return self.cfg.out / "rollouts" / f"it{self.iteration:05d}"

    def open_iteration(self, assign: bool = True) -> None:
        """Publish the iteration's policy; seeds go to the live workers at once, except
        right after a (re)start, where `collect` first waits for the spawned ones."""
        self.inbox.open(self.iteration, self.seeds(), self.iteration_dir())
        self.opened_at = time.monotonic()
        if assign:
            self.inbox.assign(self.cfg.worker_timeout_s)
        self.publish()

    def out_of_time(self) -> bool:
        m = self.cfg.max_minutes
        return m is not None and time.monotonic() - self.started > 60 * m

    def collect(self, progress) -> bool:
        """Until every seed of the iteration is in; False if time ran out first."""
        c, first = self.cfg, time.monotonic()
        expected = max(1, c.workers)
        while missing := self.inbox.missing():
            if self.out_of_time():
                return False
            self.watch_children()
            live = self.inbox.live(c.worker_timeout_s)
            # Right after a (re)start, wait for every spawned worker (and two heartbeats,
            # so that running remote workers are heard too) before handing out seeds.
            ready = len(live) >= expected and time.monotonic() - self.bus_opened > 2.0
            if (ready or time.monotonic() - first > c.start_grace_s) and \
                    self.inbox.assign(c.worker_timeout_s):
                self.publish()
            elif self.inbox.lacking(c.worker_timeout_s) and \
                    time.monotonic() - self.last_publish > 2.0:
                self.publish()  # a late joiner, or one that missed the last message
            progress(c.episodes_per_iter - len(missing))
            time.sleep(0.05)
        progress(c.episodes_per_iter)
        return True

    def update(self, collect_s: float) -> dict:
        files = sorted(self.iteration_dir().glob("*.msg"))
        with self.inbox.lock:
            received = dict(self.inbox.received)
        msgs = [m for m in (ip.decode(f.read_bytes(), ip.Rollout) for f in files)
                if received.get(m.payload["seed"]) == f"{m.worker}:{m.seq}"]
        msgs.sort(key=lambda m: m.payload["seed"])  # arrival order must not matter
        payloads = [dict(m.payload) for m in msgs]
        batch = self.make_batch(payloads)
        t0 = time.monotonic()
        stats = self.learner.update(batch, self.iteration, self.rng)
        counts = self.inbox.counters.snapshot()
        prev = getattr(self, "_counts", {})
        self._counts = counts
        row = {"iteration": self.iteration + 1, "version": self.iteration + 1,
               "episodes": len(payloads),
               "seeds": [int(p["seed"]) for p in payloads],
               "rollouts": [f"{m.worker}:{m.seq}" for m in msgs],
               "reward_mean": float(batch.rewards[batch.dones].mean()),
               "agent_return": float(batch.rewards.sum() / batch.dones.sum()),
               "train_trace": float(np.mean([p["final_trace"] for p in payloads])),
               "stale": counts.get("ack.stale", 0) - prev.get("ack.stale", 0),
               "duplicates": counts.get("ack.duplicate", 0) - prev.get("ack.duplicate", 0),
               "collect_s": collect_s, "update_s": time.monotonic() - t0, **stats}
        return row

    def make_batch(self, payloads: list[dict]):
        return batch_from_payloads(payloads)

    def evaluate(self, row: dict) -> None:
        # One thread: the workers are collecting on the other cores meanwhile, and an
        # oversubscribed torch pool ran the evaluation 4x slower than the bench.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            ev = evaluate(self.policy(), self.cfg.scenario, self.cfg.eval_seeds)
        finally:
            torch.set_num_threads(threads)
        row.update({"eval_trace": ev["trace_mean"], "eval_std": ev["trace_std"],
                    "eval_traces": ev["traces"]})

    def eval_due(self) -> bool:
        c = self.cfg
        if not c.eval_seeds:
            return False
        return (c.eval_every > 0 and self.iteration % c.eval_every == 0) or \
            self.iteration >= c.iterations

    # ---- outputs ----
    def summary(self) -> dict:
        c = self.cfg
        return {"method": "dppo", "scale": c.scale, "iterations": self.iteration,
                "episodes_per_iter": c.episodes_per_iter, "epochs": c.dppo.epochs,
                "minibatch_decisions": c.dppo.minibatch, "agents": c.scenario.agents,
                "seeds": f"{c.first_seed}-{self.next_seed - 1}", "init": str(c.init),
                "base_version": self.base.version, "dppo": c.dppo.to_dict(),
                "scenario": c.scenario.model_dump(), "wall_time_s": self.wall(),
                "note": "std floor and log-probs in floor_units; see trainer/dppo_core.py"}

    def wall(self) -> float:
        return self.elapsed + time.monotonic() - self.started

    def save_checkpoints(self, row: dict | None) -> None:
        kw = {"encoder": self.base.encoder, "denoiser": self.base.denoiser,
              "config": self.base.config, "ft_denoiser": self.ft_denoiser,
              "ft_encoder": self.ft_encoder, "critic": self.critic,
              "training": self.summary(),
              # the base's planning settings (the environment it was fine-tuned in), if any
              "planning": self.base.planning if "planning" in self.base.meta else None}
        evaluation = {}
        if row is not None and "eval_trace" in row:
            evaluation = {"validation": {"seeds": self.cfg.eval_seeds, "agents":
                                         self.cfg.scenario.agents,
                                         "trace_mean": row["eval_trace"],
                                         "trace_std": row["eval_std"],
                                         "iteration": row["iteration"]}}
        save_checkpoint(self.cfg.out / "last", evaluation=evaluation, **kw)
        if evaluation and row["eval_trace"] < self.best:
            self.best = row["eval_trace"]
            save_checkpoint(self.cfg.out / "best", evaluation=evaluation, **kw)

    def write_log(self) -> None:
        with open(self.cfg.out / LOG_FILE, "w", newline="") as f:  # rewritten: idempotent
            w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
            w.writeheader()
            for row in self.history:
                w.writerow({k: row.get(k, "") for k in COLUMNS})

    # ---- the loop ----
    def train(self, echo=print) -> dict:
        c = self.cfg
        for old in sorted((c.out / "rollouts").glob("it*")):  # committed iterations' data
            if old.name < self.iteration_dir().name:
                shutil.rmtree(old, ignore_errors=True)
        self.open_bus()
        try:
            for slot in range(c.workers):
                self.spawn(slot)
            if not self.history:  # the pretrained policy, evaluated the same way
                row = {"iteration": 0, "version": 0, "wall_s": 0.0}
                if c.eval_seeds:
                    self.evaluate(row)
                    echo(f"dppo: iteration 0 (pretrained) eval trace {row['eval_trace']:.2f}")
                self.history.append(row)
                self.save_state()
                self.save_checkpoints(row)
                self.write_log()
            if self.iteration < c.iterations:
                self.open_iteration(assign=False)
            last_commit = time.monotonic()
            while self.iteration < c.iterations and not self.out_of_time():
                with progress_bar(c, self.iteration) as progress:
                    if not self.collect(progress):
                        break
                row = self.update(time.monotonic() - self.opened_at)
                self.iteration += 1
                self.next_seed += c.episodes_per_iter
                row["wall_s"] = self.wall()
                self.history.append(row)
                self.save_state()  # commit: the iteration's rollouts are no longer needed
                shutil.rmtree(self.cfg.out / "rollouts" / f"it{self.iteration - 1:05d}",
                              ignore_errors=True)
                if self.iteration < c.iterations:
                    self.open_iteration()  # workers collect while we evaluate
                if self.eval_due():
                    self.evaluate(row)
                    self.save_state()
                self.save_checkpoints(row)
                row["iter_s"] = time.monotonic() - last_commit  # the whole cycle, eval included
                last_commit = time.monotonic()
                self.write_log()
                echo(progress_line(row, c.iterations))
            self.publish(stop=True)
        finally:
            try:
                self.stop_children()
            finally:
                if self.inbox is not None:
                    self.inbox.close()
                if self.session is not None:
                    self.session.close()
        self.write_log()
        png = plot_curves(c.out)
        summary = {**self.summary(), "best_eval_trace": self.best, "curves": str(png),
                   "counters": self.inbox.counters.snapshot() if self.inbox else {}}
        (c.out / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary


class progress_bar:
    """rich progress over the iteration's episodes when stdout is a tty; silent otherwise."""

    def __init__(self, cfg: TrainConfig, iteration: int):
        self.live = sys.stdout.isatty() if cfg.live is None else cfg.live
        self.total, self.iteration = cfg.episodes_per_iter, iteration

    def __enter__(self):
        if not self.live:
            return lambda n: None
        from rich.progress import Progress

        self.prog = Progress(transient=True)
        self.prog.start()
        task = self.prog.add_task(f"iteration {self.iteration + 1}: episodes", total=self.total)
        return lambda n: self.prog.update(task, completed=n)

    def __exit__(self, *exc):
        if self.live:
            self.prog.stop()


def progress_line(row: dict, total: int) -> str:
    ev = f"  eval {row['eval_trace']:.2f}" if "eval_trace" in row else ""
    return (f"dppo it {row['iteration']}/{total}  return {row['agent_return']:.3f}  "
            f"train trace {row['train_trace']:.1f}{ev}  kl {row['approx_kl']:.2e}  "
            f"clip {row['clipfrac']:.3f}  ev {row['explained_variance']:.2f}  ratio "
            f"{row['ratio_mean']:.4f} [{row['ratio_min']:.4f}, {row['ratio_max']:.4f}]  "
            f"v_loss {row['v_loss_last_epoch']:.3f}  stale {row['stale']}  "
            f"collect {row['collect_s']:.1f}s update {row['update_s']:.1f}s "
            f"iteration {row['iter_s']:.1f}s"
            + ("" if row["actor_updated"] else "  (critic warm-up)")
            + (f"  (KL stop after {row['minibatches']} minibatches)" if row.get("kl_stop")
               else ""))


def plot_curves(out: Path) -> Path:
    """curves.png from train_log.csv: reward, traces, KL/clip fraction, EV and ratios."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(out / LOG_FILE)))

    def col(name):
        pts = [(float(r["iteration"]), float(r[name])) for r in rows if r.get(name) not in
               ("", None)]
        return ([p[0] for p in pts], [p[1] for p in pts])

    fig, ax = plt.subplots(2, 2, figsize=(10, 7))
    if col("agent_return")[0]:
        ax[0, 0].plot(*col("agent_return"), ".-")
        ax[0, 0].set_title("mean return per agent (training episodes)")
    else:  # logs written before agent_return was
        ax[0, 0].plot(*col("reward_mean"), ".-")
        ax[0, 0].set_title("mean reward at each agent's last decision")
    ax[0, 1].plot(*col("train_trace"), ".-", label="training episodes")
    ax[0, 1].plot(*col("eval_trace"), "o-", label="evaluation (validation seeds)")
    ax[0, 1].set_title("final covariance trace")
    ax[0, 1].legend()
    ax[1, 0].plot(*col("approx_kl"), ".-", label="approx. KL")
    ax[1, 0].plot(*col("clipfrac"), ".-", label="clip fraction")
    ax[1, 0].set_yscale("symlog", linthresh=1e-6)
    ax[1, 0].legend()
    ax[1, 1].plot(*col("explained_variance"), ".-", label="explained variance")
    ax[1, 1].plot(*col("ratio_min"), ".-", label="ratio min")
    ax[1, 1].plot(*col("ratio_max"), ".-", label="ratio max")
    ax[1, 1].legend()
    for a in ax.flat:
        a.set_xlabel("iteration")
    fig.tight_layout()
    path = out / "curves.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def _stop_on_sigterm(signum, frame):
    raise KeyboardInterrupt  # `kill` stops the workers and the router like Ctrl-C does


def train_dppo(cfg: TrainConfig, echo=print) -> dict:
    torch.set_num_threads(cfg.threads)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _stop_on_sigterm)
    return Trainer(cfg).train(echo)
