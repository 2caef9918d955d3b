"""`aid train dppo`'s settings: the scales (the reference's and ours), the run's
configuration and the error that names the flag to change."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from belief_service.core.scenario import DPPO_SEEDS, Scenario
from belief_service.transport import bus
from trainer.dppo.core import DPPOConfig

# Batching and step sizes: the reference's (docs/DESIGN.md), and ours for a 2-core CPU, where
# ~150 iterations of 6 episodes must show learning: 20x the actor lr and 5x the clip, and
# the shaped reward (same objective; with the terminal one the critic explained nothing).
SCALES = {
    "cpu": {"episodes_per_iter": 6, "epochs": 4, "minibatch": 128, "iterations": 150,
            "actor_lr": 2e-4, "clip_base": 5e-3, "clip_final": 5e-2, "reward": "shaped"},
    "reference": {"episodes_per_iter": 50, "epochs": 10, "minibatch": 128, "iterations": 500,
                  "actor_lr": 1e-5, "clip_base": 1e-3, "clip_final": 1e-2,
                  "reward": "terminal"},
}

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
    credentials: Path | None = None  # our login there (its trainer.json; workers' beside it)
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


# A DPPOConfig ValueError names its field; the flag that sets it.
FLAGS = (("std_floor", "--std-floor"), ("floor_units", "--floor-units"), ("reward", "--reward"),
         ("clip", "--clip-base"), ("target_kl", "--target-kl"),
         ("logprob", "--logprob-elements"))
# Values a scale presets (None given: the preset's).
PRESET_DPPO = ("actor_lr", "reward", "clip_base", "clip_final", "epochs", "minibatch")
PRESET_RUN = ("iterations", "episodes_per_iter")


def make_config(init: Path, out: Path, scenario: Scenario, scale: str = "cpu", **values
                ) -> TrainConfig:
    """A run's TrainConfig: `values` are DPPOConfig or TrainConfig fields; the scale's
    preset fills the ones it sets that are None. TrainError naming the flag of a value
    DPPOConfig refuses."""
    if scale not in SCALES:
        raise TrainError("--scale", f"unknown scale {scale!r} (choose from {', '.join(SCALES)})")
    preset = SCALES[scale]
    for k in (*PRESET_DPPO, *PRESET_RUN):
        if values.get(k) is None:
            values[k] = preset[k]
    dppo_fields = set(DPPOConfig.__dataclass_fields__)
    try:
        dppo = DPPOConfig(**{k: v for k, v in values.items() if k in dppo_fields})
    except ValueError as e:
        raise TrainError(next((f for k, f in FLAGS if k in str(e)), "--reward"), str(e)) from None
    return TrainConfig(init=init, out=out, scenario=scenario, dppo=dppo, scale=scale,
                       **{k: v for k, v in values.items() if k not in dppo_fields})
