"""Behaviour cloning of the diffusion policy on expert demonstrations.

AdamW with warm-up and cosine decay, an EMA of the weights (what gets evaluated and
saved), several noise draws per encoded observation (the encoder is the expensive part),
random sign flips of the Laplacian eigenvectors, periodic evaluation through the bench
engine on validation seeds keeping the best, a CSV log, --resume and --max-minutes.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from agent_node.policy.checkpoint import load_checkpoint, save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.ddpm import DDPM
from agent_node.policy.encoder import EncoderInput, ObservationEncoder
from agent_node.policy.observation import WITH_INTEREST, margin_beta
from agent_node.policy.planning import PlanningConfig
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.core import atomic
from trainer.expert_data import ExpertData

PRESETS = {"cpu": PolicyConfig.cpu, "reference": PolicyConfig.reference,
           "tiny": PolicyConfig.tiny}


@dataclass
class BCConfig:
    preset: str = "cpu"
    steps: int = 20000
    batch: int = 256
    n_noise: int = 4  # noise draws per encoded observation
    lr: float = 3e-4
    weight_decay: float = 1e-6
    warmup: int = 500
    ema_decay: float = 0.995
    eval_every: int = 1000
    eval_seeds: list[int] = field(default_factory=lambda: list(range(100, 116)))
    eval_agents: int = 3
    val_fraction: float = 0.05
    seed: int = 0
    device: str = "cpu"
    max_minutes: float | None = None
    # How the checkpoint plans (its evaluations too); None: no block, the paper's setting.
    planning: PlanningConfig | None = None
    init: Path | None = None  # start from this checkpoint's encoder and denoiser
    # Keep init's encoder as it is and train the denoiser alone: every observation is encoded
    # once, so a step costs the U-Net's work only (the encoder is ~all of a step's cost).
    freeze_encoder: bool = False
    # The policy sees each node's interest margin (6 node features); an init of 5 starts
    # with a zero weight on it: the same function, from which training learns to use it.
    interest: bool = False


def preset_config(preset: str, interest: bool = False) -> PolicyConfig:
    cfg = PRESETS[preset]()
    return replace(cfg, node_features=WITH_INTEREST) if interest else cfg


def init_encoder_state(start, cfg: BCConfig) -> dict:
    """The encoder weights to start from: init's, or with `interest`, init's of 5 node
    features with a zero column for the interest margin (the function unchanged)."""
    want = preset_config(cfg.preset, cfg.interest)
    state = start.encoder.state_dict()
    if start.config == want:
        return state
    if cfg.interest and replace(start.config, node_features=WITH_INTEREST) == want:
        if cfg.freeze_encoder:
            raise ValueError("--interest on an init of 5 node features trains the encoder: "
                             "drop --freeze-encoder")
        w = state["graph.node_embed.weight"]
        state["graph.node_embed.weight"] = torch.cat([w, w.new_zeros(len(w), 1)], dim=1)
        return state
    raise ValueError(f"--init {cfg.init} is not of preset {cfg.preset!r}"
                     + (" (with the interest margin or without)" if cfg.interest else ""))


def lr_at(step: int, cfg: BCConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


@torch.no_grad()
def ema_update(pairs, step: int, max_decay: float) -> None:
    """EMA of the weights (what gets evaluated and saved), its decay ramping up early."""
    decay = min(max_decay, (1 + step) / (10 + step))
    for model, ema in pairs:
        for p, q in zip(model.parameters(), ema.parameters(), strict=True):
            q.mul_(decay).add_(p.detach(), alpha=1 - decay)


class Batches:
    """Model inputs for sample indices: frames, per-episode roadmap tensors, actions."""

    def __init__(self, data: ExpertData, policy: PolicyConfig, mu_th: float, device: str):
        self.data, self.policy, self.mu_th, self.device = data, policy, mu_th, device
        # A policy of 6 node features sees the interest margin, at the data's beta.
        self.beta = margin_beta(policy.node_features,
                                float(data.config.get("scenario", {}).get("beta", 1.0)))

    def __call__(self, idx: np.ndarray, rng: np.random.Generator | None = None):
        d = self.data
        nodes, agent = d.frames(idx, self.mu_th, self.beta)
        ep = d.episode[idx]
        pos = d.pos_enc[ep].astype(np.float32)
        if rng is not None:  # eigenvector signs are arbitrary: teach the model so
            pos = pos * rng.choice([-1.0, 1.0], size=(len(idx), 1, pos.shape[-1])).astype(
                np.float32)
        inp = EncoderInput(torch.from_numpy(nodes), torch.from_numpy(pos),
                           torch.from_numpy(agent),
                           torch.from_numpy(d.neighbors[ep].astype(np.int64))).to(self.device)
        return inp, self.actions(idx)

    def actions(self, idx: np.ndarray) -> torch.Tensor:
        """x0: the normalised, clamped actions of samples idx."""
        x0 = torch.from_numpy(self.data.actions[idx] / self.policy.action_scale).to(self.device)
        return x0.clamp(-self.policy.clip_sample, self.policy.clip_sample)


VAL_SAMPLES = 1024  # held-out samples the validation loss is measured on


def spread(idx: np.ndarray, limit: int = VAL_SAMPLES) -> np.ndarray:
    """At most `limit` of the sorted indices idx, evenly spaced over all of them: every
    held-out episode is in the validation loss, not only the first (an episode of a large
    team, or of a search's elites, holds more than `limit` samples on its own)."""
    if len(idx) <= limit:
        return idx
    return idx[np.linspace(0, len(idx) - 1, limit).round().astype(int)]


def held_out(data: ExpertData, seed: int, fraction: float = 0.05,
             rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) sample indices: whole episodes held out for the validation loss
    (at most 1,024 samples, spread over all of them), drawn from `rng` (default_rng(seed)
    if not given)."""
    rng = np.random.default_rng(seed) if rng is None else rng
    n_ep = len(data.seeds)
    val_eps = set(rng.choice(n_ep, size=max(1, int(n_ep * fraction)), replace=False))
    is_val = np.isin(data.episode, list(val_eps))
    return np.flatnonzero(~is_val), spread(np.flatnonzero(is_val))


def evaluate(ckpt_dir: Path, seeds: list[int], agents: int) -> dict:
    """Mean final trace of the checkpoint's team on validation seeds (the bench engine)."""
    from agent_node.core.episode import run_episode
    from agent_node.planners.diffusion import DiffusionPlanner
    from belief_service.core.scenario import Scenario

    policy = load_checkpoint(ckpt_dir)  # with the planning block it was saved with
    sc = Scenario(agents=agents)
    traces, times = [], []
    for s in seeds:
        planners = [DiffusionPlanner(policy, "diffusion") for _ in range(agents)]
        rec = run_episode(sc, s, planners, "diffusion").record
        traces.append(rec["final_trace"])
        times.append(rec["wall_time_s"])
    return {"seeds": f"{seeds[0]}-{seeds[-1]}", "agents": agents,
            "trace_mean": float(np.mean(traces)), "trace_std": float(np.std(traces)),
            "time_mean_s": float(np.mean(times))}


def check_belief_seen(data_config: dict, planning: PlanningConfig | None) -> None:
    """The checkpoint must plan seeing the belief its data stored (aid collect
    --belief-seen), or its network would read another input than it learnt on."""
    stored = data_config.get("belief_seen", "own")
    planned = (planning or PlanningConfig()).belief_seen
    if stored != planned:
        raise ValueError(f"the data stores the {stored!r} belief but the planning block sees "
                         f"{planned!r}: give --planning belief_seen={stored}")


def train_bc(data_dir: Path | list[Path], out: Path, cfg: BCConfig, resume: bool = False,
             progress=None) -> dict:
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    data = ExpertData.load(data_dir)
    check_belief_seen(data.config, cfg.planning)
    mu_th = float(data.config.get("scenario", {}).get("mu_th", 0.4))
    policy_cfg = preset_config(cfg.preset, cfg.interest)
    out.mkdir(parents=True, exist_ok=True)

    n_ep = len(data.seeds)
    train_idx, val_idx = held_out(data, cfg.seed, cfg.val_fraction, rng)

    encoder = ObservationEncoder(policy_cfg).to(cfg.device)
    denoiser = ConditionalUnet1D.from_config(policy_cfg).to(cfg.device)
    if cfg.init is not None:  # a warm start: the features of another expert's clone
        start = load_checkpoint(cfg.init)
        state = init_encoder_state(start, cfg)
        encoder.load_state_dict(state)
        denoiser.load_state_dict(start.denoiser.state_dict())
    ddpm = DDPM.from_config(policy_cfg, cfg.device)
    if cfg.freeze_encoder and cfg.init is None:
        raise ValueError("freeze_encoder needs init: the encoder to keep")
    encoder.requires_grad_(not cfg.freeze_encoder)
    params = ([] if cfg.freeze_encoder else list(encoder.parameters())) + list(
        denoiser.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema_enc, ema_den = copy.deepcopy(encoder), copy.deepcopy(denoiser)
    step, best, started = 0, math.inf, time.time()
    state_file = out / "train_state.pt"
    if resume and state_file.exists():
        st = torch.load(state_file, map_location=cfg.device, weights_only=True)
        encoder.load_state_dict(st["encoder"])
        denoiser.load_state_dict(st["denoiser"])
        ema_enc.load_state_dict(st["ema_encoder"])
        ema_den.load_state_dict(st["ema_denoiser"])
        opt.load_state_dict(st["optimizer"])
        step, best = int(st["step"]), float(st["best"])
        started -= float(st.get("wall_s", 0.0))  # wall time counts across resumes
        rng = np.random.default_rng(cfg.seed + step)
    batches = Batches(data, policy_cfg, mu_th, cfg.device)
    if cfg.freeze_encoder:
        conditions = encode_all(encoder, batches, data)
    log_path = out / "train_log.csv"
    new_log = not (resume and log_path.exists())
    log = open(log_path, "w" if new_log else "a", newline="")
    writer = csv.writer(log)
    if new_log:
        writer.writerow(["step", "wall_s", "lr", "loss", "val_loss", "eval_trace", "best"])
    deadline = time.time() + 60 * cfg.max_minutes if cfg.max_minutes else None
    summary = {"samples": len(data), "episodes": n_ep, "expert": data.config.get("expert"),
               "preset": cfg.preset,
               "config": cfg.__dict__ | {"eval_seeds": cfg.eval_seeds, "init": cfg.init and str(
                   cfg.init), "planning": cfg.planning and cfg.planning.to_dict()}}
    losses: list[float] = []
    try:
        while step < cfg.steps:
            encoder.train()
            denoiser.train()
            idx = rng.choice(train_idx, size=cfg.batch)
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg)
            if cfg.freeze_encoder:
                cond, x0 = conditions(idx)
            else:
                inp, x0 = batches(idx, rng)
                cond = encoder(inp)
            loss = ddpm.training_loss(denoiser, x0, cond, n_noise=cfg.n_noise)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            ema_update(((denoiser, ema_den),) if cfg.freeze_encoder else
                       ((encoder, ema_enc), (denoiser, ema_den)), step, cfg.ema_decay)
            step += 1
            losses.append(loss.item())
            if progress is not None:
                progress(step, losses[-1])
            # Out of time: checkpoint and evaluate what was trained, then stop.
            out_of_time = deadline is not None and time.time() > deadline
            if step % cfg.eval_every == 0 or step == cfg.steps or out_of_time:
                best = _checkpoint(out, step, started, best, losses, cfg, policy_cfg, summary,
                                   ema_enc, ema_den, ddpm, batches, val_idx, writer, log)
                losses = []
                state = {"encoder": encoder.state_dict(), "denoiser": denoiser.state_dict(),
                         "ema_encoder": ema_enc.state_dict(),
                         "ema_denoiser": ema_den.state_dict(),
                         "optimizer": opt.state_dict(), "step": step, "best": best,
                         "wall_s": time.time() - started}
                # Atomic: a kill mid-save must not leave a state that --resume cannot read.
                atomic.write(state_file, lambda tmp, st=state: torch.save(st, tmp))
            if out_of_time:
                break
    finally:
        log.close()
    summary.update({"steps": step, "best_eval_trace": best,
                    "wall_time_s": time.time() - started})
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


@torch.no_grad()
def encode_all(encoder, batches: Batches, data: ExpertData, chunk: int = 256):
    """The frozen encoder's condition for every sample, each distinct observation encoded
    once (an elite sample repeats its decision's observation), as a lookup: idx -> (cond, x0).
    """
    encoder.eval()
    key = np.column_stack([data.episode, data.prev, data.agent, data.position,
                           data.remaining]).astype(np.float64)
    first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)[1:]
    rows = []
    for i in range(0, len(first), chunk):
        inp, _ = batches(first[i:i + chunk])
        rows.append(encoder(inp))
    table, inverse = torch.cat(rows), torch.from_numpy(inverse.reshape(-1))

    def lookup(idx: np.ndarray):
        return table[inverse[torch.from_numpy(idx)]], batches.actions(idx)
    return lookup


@torch.no_grad()
def val_loss(ddpm, encoder, denoiser, batches, idx) -> float:
    encoder.eval()
    denoiser.eval()
    g = torch.Generator(device=ddpm.betas.device).manual_seed(0)
    total = 0.0
    for i in range(0, len(idx), 256):
        inp, x0 = batches(idx[i:i + 256])
        total += float(ddpm.training_loss(denoiser, x0, encoder(inp), n_noise=4,
                                          generator=g)) * len(x0)
    return total / max(1, len(idx))


def _checkpoint(out, step, started, best, losses, cfg, policy_cfg, summary, ema_enc, ema_den,
                ddpm, batches, val_idx, writer, log) -> float:
    vl = val_loss(ddpm, ema_enc, ema_den, batches, val_idx)
    training = {**summary, "steps": step, "wall_time_s": time.time() - started,
                "train_loss": float(np.mean(losses)) if losses else None, "val_loss": vl}
    save_checkpoint(out / "last", encoder=ema_enc, denoiser=ema_den, config=policy_cfg,
                    training=training, planning=cfg.planning)
    ev = evaluate(out / "last", cfg.eval_seeds, cfg.eval_agents) if cfg.eval_seeds else None
    score = ev["trace_mean"] if ev else vl
    if score < best:
        best = score
        save_checkpoint(out / "best", encoder=ema_enc, denoiser=ema_den, config=policy_cfg,
                        training=training, evaluation={"validation": ev} if ev else {},
                        planning=cfg.planning)
    writer.writerow([step, round(time.time() - started, 1), lr_at(step, cfg),
                     training["train_loss"], vl, ev["trace_mean"] if ev else "", best])
    log.flush()
    return best
