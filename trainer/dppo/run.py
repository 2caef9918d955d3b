"""`aid train dppo`: the DPPO trainer process, its rollout workers, and its bus side.

One trainer (this process) and W rollout workers (`python -m trainer.dppo.worker`, spawned here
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
    last/, best/     checkpoints (docs/DESIGN.md) with ft_denoiser and critic; best by eval trace
    train_log.csv    one row an iteration; curves.png (matplotlib) at the end
    logs/            one log per spawned worker

The parts, one concern a module: dppo_config (scales, TrainConfig, TrainError),
dppo_inbox (the rollout and ack keys), dppo_workers (the spawned workers), dppo_state
(train_state.pt and the checkpoints), dppo_log (CSV, progress, curves), dppo_trainer (the
loop); this module is the entry point and its signal handling.

Hellos: a worker also publishes a tiny rollout with payload {"kind": "hello"} every second
on its rollout key; that is how the trainer learns who is alive and who lacks the policy.
"""

from __future__ import annotations

import signal
import threading

import torch

from trainer.dppo.config import SCALES, TrainConfig, TrainError, make_config
from trainer.dppo.trainer import Trainer

__all__ = ["SCALES", "TrainConfig", "TrainError", "make_config", "train_dppo"]


def _stop_on_sigterm(signum, frame):
    raise KeyboardInterrupt  # `kill` stops the workers and the router like Ctrl-C does


def train_dppo(cfg: TrainConfig, echo=print) -> dict:
    torch.set_num_threads(cfg.threads)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _stop_on_sigterm)
    return Trainer(cfg).train(echo)
