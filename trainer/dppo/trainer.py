"""The DPPO trainer's loop: per iteration, publish the policy with the seeds each worker
is to run, collect every seed's rollout, update, commit the state, evaluate, checkpoint
(trainer/dppo/run.py says the protocol)."""

from __future__ import annotations

import copy
import json
import math
import shutil
import time
from pathlib import Path

import numpy as np
import torch
import zenoh

import intent_proto as ip
from agent_node.policy.checkpoint import LoadedPolicy, load_checkpoint
from agent_node.policy.critic import Critic
from belief_service.core.scenario import DPPO_SEEDS
from belief_service.transport import auth, bus, supervise
from trainer.dppo.config import TrainConfig, TrainError, run_name
from trainer.dppo.core import FineTunedChain, Learner
from trainer.dppo.inbox import Inbox
from trainer.dppo.log import plot_curves, progress_bar, progress_line, write_log
from trainer.dppo.rollout import batch_from_payloads, evaluate
from trainer.dppo.state import STATE_FILE, load_state, save_checkpoints, save_state
from trainer.dppo.workers import Workers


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
        if pc.prediction != "eps":
            raise TrainError("--init", f"{cfg.init} is a one-step student (it predicts "
                             f"{pc.prediction}): it has no denoising chain for DPPO to "
                             "fine-tune; fine-tune its teacher, then distil again")
        # The fine-tuned copy starts as the pretrained denoiser (or the init's own ft copy).
        self.ft_denoiser = copy.deepcopy(b.ft_denoiser or b.denoiser)
        self.ft_encoder = (copy.deepcopy(b.ft_encoder or b.encoder)
                           if cfg.dppo.train_encoder else None)
        self.critic = b.critic if b.critic is not None else self.new_critic()
        # The fine-tuned steps of the chain the base's planning samples (DDPM or DDIM).
        self.chain = FineTunedChain.of(b.ddpm, b.planning.sampler, b.planning.steps,
                                       cfg.dppo.ddim_eta)
        self.learner = Learner(b.ddpm, b.encoder, self.ft_denoiser, self.critic, cfg.dppo,
                               pc.action_scale, self.ft_encoder, chain=self.chain)
        self.iteration, self.next_seed, self.elapsed = 0, cfg.first_seed, 0.0
        self.rng = np.random.default_rng(cfg.seed)
        self.history: list[dict] = []
        self.best = math.inf
        self.run = cfg.run or run_name(out)
        if cfg.resume and state_path.exists():
            load_state(self, state_path)
        ip.keys.check_name(self.run, "run")
        self.workers = Workers(out, cfg.init, cfg.workers)
        self.session: zenoh.Session | None = None
        self.inbox: Inbox | None = None
        self.policy_pub: zenoh.Publisher | None = None
        self.endpoint = ""
        self.started = time.monotonic()
        self.bus_opened = self.opened_at = self.last_publish = self.started
        self._weights: dict[str, np.ndarray] = {}
        self._weights_version = -1  # the iteration whose weights _weights holds
        self._counts: dict[str, int] = {}  # the inbox counters at the previous update

    def new_critic(self) -> Critic:
        """A critic whose own encoder starts as a copy of the pretrained actor's: a critic
        learned from scratch on a few hundred decisions an iteration explained none of the
        return's variance in our first run (docs/TRAINING.md)."""
        critic = Critic(self.base.config)
        critic.encoder.load_state_dict(self.base.encoder.state_dict())
        return critic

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
            if self._weights_version != self.iteration:
                self._weights = self.weights()  # once a version: encoding copies them anyway
                self._weights_version = self.iteration
            msg = ip.PolicyWeights(version=self.iteration, tensors=self._weights, config=config)
        self.policy_pub.put(ip.encode(msg))
        self.last_publish = time.monotonic()

    # ---- processes ----
    def open_bus(self) -> None:
        c = self.cfg
        self.security = None
        if not c.connect:
            # Our router: a user a worker slot (and spare slots for workers started by
            # hand), each allowed to put only on its own rollout key. Joining
            # another's router (--connect), its own policy applies; we have no login there.
            self.security = auth.make(c.out / "security", run=self.run,
                                      workers=c.workers + auth.HAND_SLOTS)
        elif c.credentials is not None:  # the workers' logins are beside ours
            self.security = Path(c.credentials).parent
        self.session, self.endpoint = supervise.open_bus(
            c.connect, c.port, credentials=c.credentials, security=self.security,
            max_message=bus.TRAIN_MAX_MESSAGE)
        self.bus_opened = time.monotonic()
        self.inbox = self.make_inbox()
        self.policy_pub = self.session.declare_publisher(ip.keys.policy(self.run),
                                                         congestion_control=bus.BLOCK)

    # Hooks PPO's trainer (trainer/ppo/run.py) overrides: the inbox's payload check, the batch,
    # the state and the checkpoints.
    def make_inbox(self) -> Inbox:
        return Inbox(self.session, self.run, len(self.chain))

    def make_batch(self, payloads: list[dict]):
        return batch_from_payloads(payloads)

    def save_state(self) -> None:
        save_state(self)  # the module's function (trainer/dppo/state.py)

    def save_checkpoints(self, row: dict | None) -> None:
        save_checkpoints(self, row)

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
            self.workers.watch()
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
        prev, self._counts = self._counts, counts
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
                "note": "std floor and log-probs in floor_units; see trainer/dppo/core.py"}

    def wall(self) -> float:
        return self.elapsed + time.monotonic() - self.started

    # ---- the loop ----
    def train(self, echo=print) -> dict:
        c = self.cfg
        for old in sorted((c.out / "rollouts").glob("it*")):  # committed iterations' data
            if old.name < self.iteration_dir().name:
                shutil.rmtree(old, ignore_errors=True)
        self.open_bus()
        try:
            self.workers.start(self.endpoint, self.run, self.security)
            if not self.history:  # the pretrained policy, evaluated the same way
                row = {"iteration": 0, "version": 0, "wall_s": 0.0}
                if c.eval_seeds:
                    self.evaluate(row)
                    echo(f"dppo: iteration 0 (pretrained) eval trace {row['eval_trace']:.2f}")
                self.history.append(row)
                self.save_state()
                self.save_checkpoints(row)
                write_log(self.cfg.out, self.history)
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
                write_log(self.cfg.out, self.history)
                echo(progress_line(row, c.iterations))
            self.publish(stop=True)
        finally:
            try:
                self.workers.stop()
            finally:
                if self.inbox is not None:
                    self.inbox.close()
                if self.session is not None:
                    self.session.close()
        write_log(self.cfg.out, self.history)
        png = plot_curves(c.out)
        summary = {**self.summary(), "best_eval_trace": self.best, "curves": str(png),
                   "counters": self.inbox.counters.snapshot() if self.inbox else {}}
        (c.out / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary
