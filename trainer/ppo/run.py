"""`aid train ppo`: IntentMAIPP's pointer policy trained with PPO, on the transport of `aid
train dppo` (trainer/dppo/run.py, trainer/dppo/worker.py): the same router, keys, acknowledged and
persisted rollouts, versions, stale/duplicate handling, --resume, --connect, CSV log,
curves and evaluation on validation seeds. What differs is the learner (trainer/ppo/core.py),
the episodes (trainer/ppo/rollout.py), the state and the checkpoints; those are the
methods overridden here. The trainer sends the whole network each version (it is small).

Out directory: as DPPO's (train_state.pt, rollouts/, last/, best/, train_log.csv,
curves.png, logs/), with intentmaipp checkpoints in last/ and best/.
"""

from __future__ import annotations

import copy
import json
import math
import os
import threading
import time
import types
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

import intent_proto as ip
from agent_node.policy.planning import PlanningConfig
from agent_node.policy.pointer import PointerConfig, PointerNet
from agent_node.policy.pointer_checkpoint import (
    PLANNING,
    LoadedPointer,
    load_pointer,
    save_pointer,
)
from belief_service.core.scenario import parse_seeds
from trainer.dppo import config as dppo_config
from trainer.dppo import inbox as dppo_inbox
from trainer.dppo import run as dppo
from trainer.dppo import state as dppo_state
from trainer.dppo import trainer as dppo_trainer
from trainer.dppo.worker import Worker
from trainer.dppo.workers import Workers
from trainer.ppo.core import Learner, PPOConfig
from trainer.ppo.rollout import batch_from_payloads, check_payload, collect_episode, evaluate

# The reference (REFERENCE.md) and ours for the shared 2-core machine, where a run has
# about an hour: a smaller network, 8 episodes an iteration (~5 s each to collect here),
# fewer epochs on smaller minibatches, a 2x larger step (3e-4 gave approx-KL 0.02 and a
# clip fraction 0.27 in the first iterations), and the shaped reward (the same objective;
# trainer/dppo/rollout.py) so that a short run's critic has something to explain.
SCALES = {
    "cpu": {"pointer": "cpu", "episodes_per_iter": 8, "epochs": 4, "minibatch": 256,
            "lr": 1e-4, "reward": "shaped", "iterations": 600, "max_grad_norm": 1.0},
    "reference": {"pointer": "reference", "episodes_per_iter": 50, "epochs": 8,
                  "minibatch": 512, "lr": 5e-5, "reward": "terminal", "iterations": 100,
                  "max_grad_norm": None},
}


@dataclass
class PPOTrainConfig(dppo_config.TrainConfig):
    """TrainConfig's run, bus and evaluation settings; `init` (optional) is an intentmaipp
    checkpoint to continue from, else a fresh network of `pointer`'s size."""

    ppo: PPOConfig = field(default_factory=PPOConfig)
    pointer: str = "cpu"


def _after_init_seeds(meta: dict, default: int) -> int:
    """A run continued from a trained checkpoint goes on with the training seeds after the
    ones it was trained on (its config's training.seeds "a-b"), so no episode is replayed."""
    try:
        last = max(parse_seeds((meta.get("training") or {}).get("seeds", "")))
    except ValueError:
        return default
    return max(default, last + 1)


class PPOInbox(dppo_inbox.Inbox):
    def check(self, payload: dict) -> None:
        check_payload(payload, self.ft_steps)  # here ft_steps holds the hops of a path


class PPOTrainer(dppo_trainer.Trainer):
    def __init__(self, cfg: PPOTrainConfig):
        self.cfg, out = cfg, cfg.out
        out.mkdir(parents=True, exist_ok=True)
        state = out / dppo_state.STATE_FILE
        if state.exists() and not cfg.resume:
            raise dppo_config.TrainError("--resume", f"{out} already holds a run ({state.name});"
                                         " use --resume or another --out")
        torch.manual_seed(cfg.seed)
        if cfg.init is not None:
            start = load_pointer(cfg.init)
            self.net, self.planning = copy.deepcopy(start.net), start.planning
            self.base_version = start.version
            first_seed = _after_init_seeds(start.meta, cfg.first_seed)
        else:
            self.net = PointerNet(getattr(PointerConfig, cfg.pointer)())
            self.planning, self.base_version = PLANNING, f"scratch-{cfg.pointer}"
            first_seed = cfg.first_seed
        self.base = types.SimpleNamespace(version=self.base_version)
        self.learner = Learner(self.net, cfg.ppo, cfg.scenario.mu_th)
        self.iteration, self.next_seed, self.elapsed = 0, first_seed, 0.0
        self.first_seed = first_seed
        self.rng = np.random.default_rng(cfg.seed)
        self.history: list[dict] = []
        self.best = math.inf
        self.run = cfg.run or dppo_config.run_name(out)
        if cfg.resume and state.exists():
            self._load_state(state)
        ip.keys.check_name(self.run, "run")
        self.workers = Workers(out, None, cfg.workers, module="trainer.ppo.run")
        self.session = self.inbox = self.policy_pub = None
        self.endpoint = ""
        self.started = time.monotonic()
        self.bus_opened = self.opened_at = self.last_publish = self.started
        self._weights, self._weights_version, self._counts = {}, -1, {}

    # ---- state ----
    def _load_state(self, path: Path) -> None:
        st = torch.load(path, map_location="cpu", weights_only=True)
        meta = json.loads(st["meta"])
        if meta["base_version"] != self.base_version:
            raise dppo_config.TrainError("--init", f"this run started from {meta['base_version']}, "
                                  f"not {self.base_version}: give the same --init (or none)")
        if meta["pointer"] != self.net.cfg.to_dict():
            raise dppo_config.TrainError("--scale", "this run trains a network of "
                                         f"{meta['pointer']}: resume it with the same --scale")
        self.net.load_state_dict(st["net"])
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
                "elapsed": self.wall(), "run": self.run, "base_version": self.base_version,
                "pointer": self.net.cfg.to_dict()}
        st = {"net": self.net.state_dict(), "learner": self.learner.state_dict(),
              "torch_rng": torch.get_rng_state(), "meta": json.dumps(meta)}
        path = self.cfg.out / dppo_state.STATE_FILE
        tmp = path.with_name(f".{path.name}.tmp")
        torch.save(st, tmp)
        os.replace(tmp, path)

    # ---- policy and transport ----
    def policy(self) -> LoadedPointer:
        return LoadedPointer(self.net.cfg, self.net, f"ppo-v{self.iteration}", {},
                             self.planning)

    def weights(self) -> dict[str, np.ndarray]:
        return {f"net.{k}": v.detach().cpu().numpy() for k, v in self.net.state_dict().items()}

    def publish(self, stop: bool = False) -> None:
        c = self.cfg
        config = {"run": self.run, "iteration": self.iteration, "base": self.base_version,
                  "scenario": c.scenario.model_dump(), "dppo": {}, "ppo": c.ppo.to_dict(),
                  "pointer": self.net.cfg.to_dict(), "planning": self.planning.to_dict(),
                  "assign": self.inbox.assignment(), "stop": stop}
        tensors = {}
        if not stop:
            if self._weights_version != self.iteration:
                self._weights, self._weights_version = self.weights(), self.iteration
            tensors = self._weights
        self.policy_pub.put(ip.encode(ip.PolicyWeights(version=self.iteration,
                                                       tensors=tensors, config=config)))
        self.last_publish = time.monotonic()

    def make_inbox(self) -> PPOInbox:
        return PPOInbox(self.session, self.run, self.net.cfg.hops)

    def make_batch(self, payloads: list[dict]):
        return batch_from_payloads(payloads)

    # ---- evaluation and outputs ----
    def evaluate(self, row: dict) -> None:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # the workers collect on the other cores meanwhile
        try:
            ev = evaluate(self.policy(), self.cfg.scenario, self.cfg.eval_seeds)
        finally:
            torch.set_num_threads(threads)
        row.update({"eval_trace": ev["trace_mean"], "eval_std": ev["trace_std"],
                    "eval_traces": ev["traces"]})

    def summary(self) -> dict:
        c = self.cfg
        done = [h for h in self.history if "decisions" in h]
        return {"method": "ppo", "scale": c.scale, "pointer": self.net.cfg.to_dict(),
                "parameters": sum(p.numel() for p in self.net.parameters()),
                "iterations": self.iteration, "episodes_per_iter": c.episodes_per_iter,
                "episodes": sum(h["episodes"] for h in done),
                "decisions": sum(h["decisions"] for h in done),
                "optimizer_updates": self.learner.updates, "agents": c.scenario.agents,
                "seeds": f"{self.first_seed}-{self.next_seed - 1}",
                "init": None if c.init is None else str(c.init),
                "base_version": self.base_version, "ppo": c.ppo.to_dict(),
                "scenario": c.scenario.model_dump(), "wall_time_s": self.wall(),
                "machine": os.environ.get("AID_MACHINE", "")}

    def save_checkpoints(self, row: dict | None) -> None:
        evaluation = {}
        if row is not None and "eval_trace" in row:
            evaluation = {"validation": {"seeds": self.cfg.eval_seeds,
                                         "agents": self.cfg.scenario.agents,
                                         "trace_mean": row["eval_trace"],
                                         "trace_std": row["eval_std"],
                                         "iteration": row["iteration"]}}
        kw = {"training": self.summary(), "planning": self.planning}
        save_pointer(self.cfg.out / "last", self.net, evaluation=evaluation, **kw)
        if evaluation and row["eval_trace"] < self.best:
            self.best = row["eval_trace"]
            save_pointer(self.cfg.out / "best", self.net, evaluation=evaluation, **kw)


def train_ppo(cfg: PPOTrainConfig, echo=print) -> dict:
    torch.set_num_threads(cfg.threads)
    if threading.current_thread() is threading.main_thread():
        import signal

        signal.signal(signal.SIGTERM, dppo._stop_on_sigterm)
    # the loop's progress lines are DPPO's; say which trainer speaks
    return PPOTrainer(cfg).train(lambda s: echo(s.replace("dppo", "ppo", 1)))


# --------------------------------------------------------------------------- the worker
class PPOWorker(Worker):
    """DPPO's worker (policy messages, acks, resends, hellos), collecting intentmaipp
    episodes with the whole network each version carries."""

    def __init__(self, session, run: str, name: str, **kw):
        super().__init__(session, run, name, types.SimpleNamespace(version=None), **kw)

    def apply_latest(self) -> bool:
        with self.lock:
            msg = self.latest
        if msg is not None:  # the network comes whole: any run's base is acceptable
            self.base.version = msg.config.get("base")
        return super().apply_latest()

    def _policy(self, msg: ip.PolicyWeights) -> LoadedPointer:
        cfg = PointerConfig.from_dict(msg.config["pointer"])
        net = PointerNet(cfg)
        net.load_state_dict({k.split(".", 1)[1]: torch.from_numpy(np.array(v))
                             for k, v in msg.tensors.items()})
        return LoadedPointer(cfg, net.eval(), f"ppo-v{msg.version}", {},
                             PlanningConfig.from_dict(msg.config["planning"]))

    def collect(self, seed: int) -> dict:
        return collect_episode(self.policy, self.scenario, seed,
                               PPOConfig.from_dict(self.config["ppo"]))


def worker_main(argv=None) -> int:
    from trainer.dppo.worker import main

    return main(argv, make_worker=lambda session, args, name: PPOWorker(session, args.run,
                                                                        name),
                prog="python -m trainer.ppo.run",
                doc="A PPO rollout worker of `aid train ppo` (see trainer/dppo/worker.py).")


if __name__ == "__main__":
    raise SystemExit(worker_main())
