"""A DPPO run's persistence: train_state.pt, the only commit point (weights, optimizers,
iteration, next seed, RNG states, history), and the last/ and best/ checkpoints."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from agent_node.policy.checkpoint import save_checkpoint
from belief_service.core import atomic
from trainer.dppo.config import TrainError

if TYPE_CHECKING:
    from trainer.dppo.trainer import Trainer

STATE_FILE = "train_state.pt"


def load_state(tr: Trainer, path: Path) -> None:
    st = torch.load(path, map_location="cpu", weights_only=True)
    meta = json.loads(st["meta"])
    if meta["base_version"] != tr.base.version:
        raise TrainError("--init", f"--init {tr.cfg.init} (version {tr.base.version})"
                         f" is not the checkpoint this run started from "
                         f"({meta['base_version']})")
    tr.ft_denoiser.load_state_dict(st["ft_denoiser"])
    tr.critic.load_state_dict(st["critic"])
    if tr.ft_encoder is not None:
        if not st["ft_encoder"]:
            raise TrainError("--train-encoder",
                             "this run did not train the encoder: drop --train-encoder")
        tr.ft_encoder.load_state_dict(st["ft_encoder"])
    tr.learner.load_state_dict(st["learner"])
    torch.set_rng_state(st["torch_rng"])
    tr.rng.bit_generator.state = meta["rng"]
    tr.iteration, tr.next_seed = meta["iteration"], meta["next_seed"]
    tr.history = meta["history"]
    tr.best = math.inf if meta["best"] is None else meta["best"]
    tr.elapsed = meta["elapsed"]
    tr.run = tr.cfg.run or meta["run"]

def save_state(tr: Trainer) -> None:
    """The commit point: everything a resume needs, in one atomically replaced file."""
    meta = {"iteration": tr.iteration, "next_seed": tr.next_seed,
            "rng": tr.rng.bit_generator.state, "history": tr.history,
            "best": tr.best if math.isfinite(tr.best) else None,
            "elapsed": tr.elapsed + time.monotonic() - tr.started, "run": tr.run,
            "base_version": tr.base.version}
    st = {"ft_denoiser": tr.ft_denoiser.state_dict(), "critic": tr.critic.state_dict(),
          "ft_encoder": tr.ft_encoder.state_dict() if tr.ft_encoder else {},
          "learner": tr.learner.state_dict(), "torch_rng": torch.get_rng_state(),
          "meta": json.dumps(meta)}
    atomic.write(tr.cfg.out / STATE_FILE, lambda tmp: torch.save(st, tmp))

def save_checkpoints(tr: Trainer, row: dict | None) -> None:
    kw = {"encoder": tr.base.encoder, "denoiser": tr.base.denoiser,
          "config": tr.base.config, "ft_denoiser": tr.ft_denoiser,
          "ft_encoder": tr.ft_encoder, "critic": tr.critic,
          "training": tr.summary(),
          # the base's planning settings (the environment it was fine-tuned in), if any
          "planning": tr.base.planning if "planning" in tr.base.meta else None}
    evaluation = {}
    if row is not None and "eval_trace" in row:
        evaluation = {"validation": {"seeds": tr.cfg.eval_seeds, "agents":
                                     tr.cfg.scenario.agents,
                                     "trace_mean": row["eval_trace"],
                                     "trace_std": row["eval_std"],
                                     "iteration": row["iteration"]}}
    save_checkpoint(tr.cfg.out / "last", evaluation=evaluation, **kw)
    if evaluation and row["eval_trace"] < tr.best:
        tr.best = row["eval_trace"]
        save_checkpoint(tr.cfg.out / "best", evaluation=evaluation, **kw)
