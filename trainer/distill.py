"""Distilling a diffusion policy's denoiser into a narrower U-Net.

Most of an `aid` decision is U-Net calls, so a narrower U-Net is the direct way to a
cheaper decision. The student keeps the teacher's encoder (shared, frozen) and learns the
teacher's noise prediction at noised expert actions: eps_s(x_k, k, c) ~ eps_t(x_k, k, c),
k uniform over the whole schedule, so every sampler the checkpoint offers stays usable.
The teacher's output is a lower-variance target than the drawn noise (behaviour
cloning's), and with the encoder frozen the condition of every sample is computed once:
a step costs one teacher and one student pass over the batch. The student checkpoint
keeps the teacher's planning block, and is evaluated (and kept at its best) through the
bench engine like `aid train bc`'s.

With target "chain" the student learns the teacher's whole sampler instead (knowledge
distillation, Luhman & Luhman 2021): from the noise x a candidate starts with (pure noise
at step K-1, or for the planner's warm candidates a guess noised to its warm_level), it
predicts in one call the action that the teacher's deterministic DDIM chain makes of x.
So it predicts x0, not the noise (PolicyConfig.prediction "x0"), and plans with sampler
"direct": one network call a decision instead of the chain's S. The guesses of the warm
draws are the expert's own actions, standing in for the previous decision's plan.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from agent_node.policy.checkpoint import load_checkpoint, save_checkpoint
from agent_node.policy.planning import PlanningConfig
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.core import atomic
from trainer.bc import (  # lr_at reads steps, warmup, lr
    Batches,
    check_belief_seen,
    ema_update,
    encode_all,
    evaluate,
    lr_at,
    spread,
)
from trainer.expert_data import ExpertData


@dataclass
class DistillConfig:
    channels: tuple[int, ...] = (16, 32)  # the student's U-Net widths
    steps: int = 2000
    batch: int = 256  # observations a step
    n_noise: int = 4  # (k, eps) draws per observation
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup: int = 100
    ema_decay: float = 0.995
    eval_every: int = 500
    eval_seeds: list[int] = field(default_factory=lambda: list(range(100, 120)))
    eval_agents: int = 3
    val_fraction: float = 0.05
    seed: int = 0
    device: str = "cpu"
    max_minutes: float | None = None
    target: str = "noise"  # "noise": the teacher's eps; "chain": its sampler's output
    init: str | None = None  # a checkpoint with the student's channels to start from


TARGETS = ("noise", "chain")


def conditions(cache: Path, teacher, data: ExpertData, mu_th: float, is_val: np.ndarray,
               device: str):
    """Training and held-out (cond, x0), encoded once and cached beside the run: a resume
    reuses them when the teacher and the samples are the same (encoding takes minutes)."""
    key = {"teacher": teacher.version, "samples": len(data), "val": int(is_val.sum()),
           "val_rows": "spread"}  # an older cache held the first 1,024 rows
    if cache.exists():
        st = torch.load(cache, map_location=device, weights_only=True)
        if st.get("key") == key:
            return st["cond"], st["x0"], st["val_cond"], st["val_x0"]
    lookup = encode_all(teacher.encoder, Batches(data, teacher.config, mu_th, device), data)
    cond, x0 = lookup(np.flatnonzero(~is_val))
    val_cond, val_x0 = lookup(spread(np.flatnonzero(is_val)))
    blob = {"key": key, "cond": cond, "x0": x0, "val_cond": val_cond, "val_x0": val_x0}
    atomic.write(cache, lambda tmp: torch.save(blob, tmp))
    return cond, x0, val_cond, val_x0


def noised(ddpm, x0: torch.Tensor, n_noise: int, generator: torch.Generator | None = None):
    """n_noise (x_k, k, eps) draws for every row of x0, k uniform over the schedule."""
    x0 = x0.repeat_interleave(n_noise, dim=0)
    k = torch.randint(0, ddpm.n_steps, (len(x0),), device=x0.device, generator=generator)
    eps = torch.randn(x0.shape, device=x0.device, dtype=x0.dtype, generator=generator)
    return ddpm.add_noise(x0, eps, k), k, eps


@torch.no_grad()
def val_losses(ddpm, teacher, student, cond, x0, n_noise: int = 4) -> tuple[float, float]:
    """(student - teacher MSE, student - drawn noise MSE) on held-out samples, fixed draws."""
    student.eval()
    g = torch.Generator(device=x0.device).manual_seed(0)
    x_k, k, eps = noised(ddpm, x0, n_noise, g)
    c = cond.repeat_interleave(n_noise, dim=0)
    pred = student(x_k, k, c)
    return float(F.mse_loss(pred, teacher(x_k, k, c))), float(F.mse_loss(pred, eps))


def check_chain_teacher(planning: PlanningConfig) -> None:
    """ValueError unless the teacher samples a deterministic DDIM chain (target "chain")."""
    if planning.sampler != "ddim" or planning.eta != 0.0:
        raise ValueError("target 'chain' distils a deterministic DDIM chain: the teacher "
                         f"plans with sampler {planning.sampler!r}, eta {planning.eta}")


def check_init(init_channels: tuple[int, ...], channels: tuple[int, ...], init) -> None:
    """ValueError unless the --init checkpoint's U-Net has the student's widths."""
    if tuple(init_channels) != tuple(channels):
        raise ValueError(f"init {init} has U-Net channels {tuple(init_channels)}, the "
                         f"student {tuple(channels)}")


class ChainTargets:
    """Training draws for target "chain": (x, k, target) with x the noise a candidate starts
    from at step k and target what the teacher's DDIM chain makes of it. A `warm` share of
    the draws starts from the expert action noised to the warm level, as the planner's warm
    candidates start from the previous plan."""

    def __init__(self, ddpm, teacher, planning: PlanningConfig):
        check_chain_teacher(planning)
        self.ddpm, self.teacher, self.steps = ddpm, teacher, planning.steps
        self.level = planning.warm_level
        self.warm = planning.warm_candidates / planning.candidates

    def __call__(self, x0: torch.Tensor, cond: torch.Tensor, n_noise: int,
                 generator: torch.Generator | None = None):
        x0 = x0.repeat_interleave(n_noise, dim=0)
        cond = cond.repeat_interleave(n_noise, dim=0)
        n_warm = int(round(self.warm * len(x0)))
        cold = len(x0) - n_warm
        noise = torch.randn(x0.shape, device=x0.device, dtype=x0.dtype, generator=generator)
        top = self.ddpm.n_steps - 1
        x = torch.cat([noise[:cold], self.ddpm.add_noise(x0[cold:], noise[cold:], self.level)])
        k = torch.full((len(x0),), top, device=x0.device, dtype=torch.long)
        k[cold:] = self.level
        parts = [self.ddpm.ddim_from(self.teacher, x[:cold], top, cond[:cold], self.steps)]
        if n_warm:
            parts.append(self.ddpm.ddim_from(self.teacher, x[cold:], self.level, cond[cold:],
                                             self.steps))
        return x, k, cond, torch.cat(parts)


@torch.no_grad()
def val_chain(targets: ChainTargets, student, cond, x0, n_noise: int = 4) -> float:
    """Held-out MSE between the student's one-call action and the teacher chain's."""
    student.eval()
    g = torch.Generator(device=x0.device).manual_seed(0)
    x, k, c, target = targets(x0, cond, n_noise, g)
    return float(F.mse_loss(student(x, k, c), target))


def distill(teacher_dir: Path, data_dir: Path | list[Path], out: Path, cfg: DistillConfig,
            resume: bool = False, progress=None) -> dict:
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    teacher = load_checkpoint(teacher_dir, cfg.device)
    if teacher.ft_denoiser is not None or teacher.ft_encoder is not None:
        raise ValueError(f"{teacher_dir} is fine-tuned (it samples with two denoisers); "
                         "distil a behaviour-cloned checkpoint")
    if cfg.target not in TARGETS:
        raise ValueError(f"target must be one of {', '.join(TARGETS)}, got {cfg.target!r}")
    chain = cfg.target == "chain"
    if teacher.config.prediction != "eps":
        raise ValueError(f"{teacher_dir} predicts {teacher.config.prediction}: distil a "
                         "noise-predicting checkpoint")
    student_cfg = dataclasses.replace(teacher.config, unet_channels=tuple(cfg.channels),
                                      prediction="x0" if chain else "eps")
    student = ConditionalUnet1D.from_config(student_cfg).to(cfg.device)
    if cfg.init:
        start = load_checkpoint(Path(cfg.init), cfg.device)
        check_init(start.config.unet_channels, cfg.channels, cfg.init)
        student.load_state_dict(start.denoiser.state_dict())
    ema = copy.deepcopy(student)
    planning = teacher.planning if "planning" in teacher.meta else None  # keep "no block"
    ddpm = teacher.ddpm
    targets = ChainTargets(ddpm, teacher.denoiser, teacher.planning) if chain else None
    if chain:  # the student samples in one call, its warm candidates where the teacher's were
        planning = dataclasses.replace(teacher.planning, sampler="direct", steps=None)
    data = ExpertData.load(data_dir)
    check_belief_seen(data.config, teacher.planning)  # the student keeps the teacher's block
    mu_th = float(data.config.get("scenario", {}).get("mu_th", 0.4))
    out.mkdir(parents=True, exist_ok=True)

    # Whole episodes held out, as in behaviour cloning; every condition computed once.
    n_ep = len(data.seeds)
    val_eps = rng.choice(n_ep, size=max(1, int(n_ep * cfg.val_fraction)), replace=False)
    is_val = np.isin(data.episode, val_eps)
    t0 = time.time()
    cond, x0, val_cond, val_x0 = conditions(out / "conditions.pt", teacher, data, mu_th,
                                            is_val, cfg.device)
    encode_s = time.time() - t0

    # The teacher's own behaviour-cloning loss: the floor the student's val_noise nears.
    _, teacher_noise = (None, None) if chain else val_losses(
        ddpm, teacher.denoiser, teacher.denoiser, val_cond, val_x0)
    opt = torch.optim.AdamW(student.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, best, started = 0, math.inf, time.time()
    state_file = out / "train_state.pt"
    if resume and state_file.exists():
        st = torch.load(state_file, map_location=cfg.device, weights_only=True)
        student.load_state_dict(st["student"])
        ema.load_state_dict(st["ema"])
        opt.load_state_dict(st["optimizer"])
        step, best = int(st["step"]), float(st["best"])
        started -= float(st.get("wall_s", 0.0))  # wall time counts across resumes
    # Draws depend on the step reached, so a resumed run does not replay its first batches.
    rng = np.random.default_rng(cfg.seed + 1 + step)
    gen = torch.Generator(device=cfg.device).manual_seed(cfg.seed + step)
    log_path = out / "train_log.csv"
    new_log = not (resume and log_path.exists())
    log = open(log_path, "w" if new_log else "a", newline="")
    writer = csv.writer(log)
    if new_log:
        writer.writerow(["step", "wall_s", "lr", "loss", "val_distill", "val_noise",
                         "eval_trace", "best"])
    deadline = time.time() + 60 * cfg.max_minutes if cfg.max_minutes else None
    summary = {"method": "distill", "teacher": str(teacher_dir),
               "teacher_version": teacher.version,
               "data": (str(data_dir) if isinstance(data_dir, (str, Path))
                        else [str(d) for d in data_dir]),
               "samples": len(data), "episodes": n_ep, "expert": data.config.get("expert"),
               "student_parameters": sum(p.numel() for p in student.parameters()),
               "teacher_parameters": sum(p.numel() for p in teacher.denoiser.parameters()),
               "encode_s": round(encode_s, 1), "teacher_val_noise": teacher_noise,
               "config": cfg.__dict__ | {"channels": list(cfg.channels)}}
    losses: list[float] = []
    try:
        while step < cfg.steps:
            student.train()
            idx = torch.from_numpy(rng.integers(0, len(x0), size=cfg.batch)).to(cfg.device)
            if chain:
                x_k, k, c, target = targets(x0[idx], cond[idx], cfg.n_noise, gen)
            else:
                x_k, k, _ = noised(ddpm, x0[idx], cfg.n_noise, gen)
                c = cond[idx].repeat_interleave(cfg.n_noise, dim=0)
                with torch.no_grad():
                    target = teacher.denoiser(x_k, k, c)
            loss = F.mse_loss(student(x_k, k, c), target)
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(student.parameters(), 1.0)
            opt.step()
            ema_update(((student, ema),), step, cfg.ema_decay)
            step += 1
            losses.append(loss.item())
            if progress is not None:
                progress(step, losses[-1])
            out_of_time = deadline is not None and time.time() > deadline
            if step % cfg.eval_every == 0 or step == cfg.steps or out_of_time:
                vd, vn = ((val_chain(targets, ema, val_cond, val_x0), None) if chain
                          else val_losses(ddpm, teacher.denoiser, ema, val_cond, val_x0))
                training = {**summary, "steps": step, "wall_time_s": time.time() - started,
                            "train_loss": float(np.mean(losses)), "val_distill": vd,
                            "val_noise": vn}
                kw = dict(encoder=teacher.encoder, denoiser=ema, config=student_cfg,
                          training=training, planning=planning)
                save_checkpoint(out / "last", **kw)
                ev = evaluate(out / "last", cfg.eval_seeds, cfg.eval_agents) \
                    if cfg.eval_seeds else None
                score = ev["trace_mean"] if ev else vd
                if score < best:
                    best = score
                    save_checkpoint(out / "best", **kw,
                                    evaluation={"validation": ev} if ev else {})
                writer.writerow([step, round(time.time() - started, 1), lr_at(step, cfg),
                                 training["train_loss"], vd, "" if vn is None else vn,
                                 ev["trace_mean"] if ev else "", best])
                log.flush()
                losses = []
                state = {"student": student.state_dict(), "ema": ema.state_dict(),
                         "optimizer": opt.state_dict(), "step": step, "best": best,
                         "wall_s": time.time() - started}
                atomic.write(state_file, lambda tmp, st=state: torch.save(st, tmp))
            if out_of_time:
                break
    finally:
        log.close()
    summary.update({"steps": step, "best_eval_trace": best,
                    "wall_time_s": time.time() - started})
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
