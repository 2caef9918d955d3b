"""DPPO (Ren et al., "Diffusion Policy Policy Optimization") on the AID policy: the loss and
one PPO update. Pure torch/numpy; the bus lives in trainer/dppo/run.py.

The diffusion MDP (docs/DESIGN.md "Training"): every one of the last K' = ft_steps
denoising steps is an action x^{k-1} ~ N(mu(x^k, k, s), sigma_k^2). The frozen pretrained
denoiser runs the first K - K' steps, the fine-tuned copy `ft_denoiser` the last K'. The
environment's action is the executed candidate's whole chain; best-of-5 by predicted trace
is part of the environment.

Index convention: i = 0..K'-1 over the fine-tuned steps, i = 0 the noisiest (k = K'-1),
i = K'-1 the step that outputs the action (k = 0). `chains[:, i]` is the input of step i and
`chains[:, i + 1]` its output, in model units (raw delta / action_scale).

Units of the std floor (why it is an option): the reference samples raw deltas (~0.1 long)
with a floor of 0.1, as large as a step. Our model works in raw / action_scale = raw / 0.1,
so the same floor in world units is 1.0 in model units: above every posterior std of the
schedule (0.34 at k = 9, 0.9965 at k = 19), so every step, frozen ones included, would add
unit noise and the pretrained denoiser would see inputs unlike any it was trained on. The
default (`floor_units="model"`) is DPPO's own setting on normalised actions, floor 0.1 in
model units (= 0.01 raw): it raises only k = 0 and k = 1 (posterior std 0 and 0.076), as the
reference's floor does relative to the same schedule. `floor_units="raw"` gives the floor in
world units (0.1 reproduces the reference's exploration noise per step, 1.0 model units).
Log-probabilities are measured in the floor's units, so the [-5, 2] clamp sits where DPPO's
does relative to the floor (the densities differ by the Jacobian log(1/action_scale)).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor

from agent_node.policy.critic import Critic
from agent_node.policy.ddpm import DDPM, log_prob
from agent_node.policy.encoder import EncoderInput, ObservationEncoder
from agent_node.policy.unet import ConditionalUnet1D


@dataclass
class DPPOConfig:
    gamma: float = 0.999  # GAE discount per decision
    gae_lambda: float = 0.95
    denoise_gamma: float = 0.99  # advantage of step i discounted by gamma^(K'-1-i)
    clip_base: float = 1e-3  # PPO clip of the noisiest fine-tuned step
    clip_final: float = 1e-2  # ... of the last step (the one that outputs the action)
    clip_rate: float = 3.0  # exponential interpolation rate between the two
    std_floor: float = 0.1  # sampling and log-prob std floor, in `floor_units`
    floor_units: str = "model"  # "model" (DPPO on normalised actions) | "raw" (world units)
    logprob_min: float = -5.0  # per-element clamp of the log-probabilities
    logprob_max: float = 2.0
    logprob_elements: str = "executed"  # "executed": the first T_a waypoints; "all": all 8
    execute_waypoints: int = 2  # T_a
    actor_lr: float = 1e-5
    critic_lr: float = 1e-4
    epochs: int = 4
    minibatch: int = 128  # decisions per minibatch (each brings its K' denoising steps)
    critic_warmup: int = 2  # iterations in which only the critic learns
    max_grad_norm: float | None = None  # DPPO's option; the reference facts name none
    # DPPO's and CleanRL's early stop: the iteration's remaining minibatches are skipped once
    # one shows an approx-KL above this (None: never)
    target_kl: float | None = None
    train_encoder: bool = False  # fine-tune a copy of the actor's encoder too
    # "terminal": r_f at each agent's last decision only (docs/DESIGN.md). "shaped": the same
    # objective as potential-based shaping (Ng et al. 1999): every decision is paid the drop
    # of Phi = -5 sqrt(Tr(P)/Tr(P_0)) of the team belief since the agent's previous decision.
    # The rewards of a trajectory sum to r_f minus Phi at its first decision, a constant of
    # the start state, so the optimal policy is unchanged while the return no longer carries
    # the trace already reached, which the critic would otherwise have to explain.
    reward: str = "terminal"
    # DDIM chains (a checkpoint planning with sampler "ddim"): the noise scale of the
    # fine-tuned steps while fine-tuning, DPPO's own setting for DDIM (eta = 1); the bench
    # keeps sampling with the checkpoint's eta.
    ddim_eta: float = 1.0

    def __post_init__(self) -> None:
        if self.floor_units not in ("model", "raw"):
            raise ValueError(f"floor_units must be 'model' or 'raw', got {self.floor_units!r}")
        if self.logprob_elements not in ("executed", "all"):
            raise ValueError("logprob_elements must be 'executed' or 'all', "
                             f"got {self.logprob_elements!r}")
        if self.reward not in ("terminal", "shaped"):
            raise ValueError(f"reward must be 'terminal' or 'shaped', got {self.reward!r}")
        if not 0 < self.clip_base <= self.clip_final:
            raise ValueError(f"clip coefficients need 0 < clip_base <= clip_final, got "
                             f"{self.clip_base} and {self.clip_final}")
        if self.target_kl is not None and self.target_kl <= 0:
            raise ValueError(f"target_kl must be > 0, got {self.target_kl}")
        if self.std_floor <= 0:
            raise ValueError(f"std_floor must be > 0, got {self.std_floor}")
        if not 0 <= self.ddim_eta <= 1:
            raise ValueError(f"ddim_eta must be in [0, 1], got {self.ddim_eta}")

    def min_std(self, action_scale: float) -> float:
        """The floor in model units, as DDPM.sample and step_mean_std take it."""
        return self.std_floor / action_scale if self.floor_units == "raw" else self.std_floor

    def logprob_shift(self, action_scale: float) -> float:
        """Added to each element's model-unit log density to measure it in the floor's units."""
        return -math.log(action_scale) if self.floor_units == "raw" else 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DPPOConfig:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


# --------------------------------------------------------------------------- the MDP's terms
def clip_coefs(n_steps: int, cfg: DPPOConfig) -> Tensor:
    """Per-step PPO clip, base at i = 0 (noisiest) to final at i = n-1, exponential in i."""
    if n_steps == 1:
        return torch.tensor([cfg.clip_final])
    t = torch.arange(n_steps, dtype=torch.float64) / (n_steps - 1)
    grow = (torch.exp(cfg.clip_rate * t) - 1) / (math.exp(cfg.clip_rate) - 1)
    return (cfg.clip_base + (cfg.clip_final - cfg.clip_base) * grow).float()


def denoise_discount(n_steps: int, gamma: float) -> Tensor:
    """gamma^(K'-1-i): the step that outputs the action is not discounted."""
    return torch.tensor([gamma ** (n_steps - 1 - i) for i in range(n_steps)], dtype=torch.float32)


def element_log_prob(x: Tensor, mean: Tensor, std: Tensor, cfg: DPPOConfig,
                     action_scale: float) -> Tensor:
    """Log density of each element, in the floor's units, clamped per element, averaged over
    the executed elements: (..., T, A) -> (...)."""
    lp = log_prob(x, mean, std, clamp=None) + cfg.logprob_shift(action_scale)
    lp = lp.clamp(cfg.logprob_min, cfg.logprob_max)
    if cfg.logprob_elements == "executed":
        lp = lp[..., : cfg.execute_waypoints, :]
    return lp.mean(dim=(-1, -2))


@dataclass(frozen=True)
class FineTunedChain:
    """The steps DPPO optimises: those of the sampler's chain with k < ft_steps, noisiest
    first (`ks`), each landing on `k_prevs`; `sampler` "ddpm" (consecutive steps, the
    DDPM posterior) or "ddim" (the DDIM step with noise `eta`)."""

    sampler: str
    ks: tuple[int, ...]
    k_prevs: tuple[int, ...]
    eta: float = 1.0

    @classmethod
    def of(cls, ddpm: DDPM, sampler: str = "ddpm", steps: int | None = None,
           eta: float = 1.0) -> FineTunedChain:
        ks, k_prevs = ddpm.chain_steps(sampler, steps)
        n = ddpm.ft_count(sampler, steps)
        return cls(sampler, tuple(ks[-n:]), tuple(k_prevs[-n:]), eta)

    def __len__(self) -> int:
        return len(self.ks)


def chain_log_prob(ddpm: DDPM, model: ConditionalUnet1D, chains: Tensor, cond: Tensor,
                   cfg: DPPOConfig, action_scale: float,
                   chain: FineTunedChain | None = None) -> Tensor:
    """Log-probability of each fine-tuned step of each chain under `model`.

    chains (B, K'+1, T, A), cond (B, C) -> (B, K'). One U-Net call over all B*K' steps.
    chain None: the DDPM chain's last K' steps (k = K'-1 ... 0).
    """
    B, n = chains.shape[0], chains.shape[1] - 1
    x_in = chains[:, :-1].reshape(B * n, *chains.shape[2:])
    x_out = chains[:, 1:].reshape(B * n, *chains.shape[2:])
    cond_n = cond.repeat_interleave(n, dim=0)
    if chain is None or chain.sampler == "ddpm":
        ks = torch.arange(n - 1, -1, -1, device=chains.device).repeat(B)  # k of step i: n-1-i
        mean, std = ddpm.step_mean_std(model, x_in, ks, cond_n, cfg.min_std(action_scale))
    else:
        if len(chain) != n:
            raise ValueError(f"chains cover {n} steps, the fine-tuned chain {len(chain)}")
        ks = torch.tensor(chain.ks, device=chains.device).repeat(B)
        k_prevs = torch.tensor(chain.k_prevs, device=chains.device).repeat(B)
        mean, std = ddpm.ddim_mean_std(model, x_in, ks, k_prevs, cond_n, chain.eta,
                                       cfg.min_std(action_scale))
    return element_log_prob(x_out, mean, std, cfg, action_scale).view(B, n)


def gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, gamma: float,
        lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns for trajectories laid end to end, each ending with done.

    A trajectory here is one agent's decisions in one episode; its reward is zero except
    the terminal r_f, and a finished agent has no next state, so nothing is bootstrapped.
    """
    adv = np.zeros(len(rewards), dtype=np.float64)
    last = 0.0
    for t in reversed(range(len(rewards))):
        nonterminal = 0.0 if dones[t] else 1.0
        next_value = values[t + 1] if t + 1 < len(rewards) else 0.0
        delta = rewards[t] + gamma * next_value * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    return adv, adv + values


def explained_variance(pred: np.ndarray, target: np.ndarray) -> float:
    var = float(np.var(target))
    return float("nan") if var == 0 else 1.0 - float(np.var(target - pred)) / var


def ppo_loss(new_lp: Tensor, old_lp: Tensor, adv: Tensor, clip: Tensor,
             discount: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
    """Clipped surrogate over (decision, denoising step) pairs.

    new_lp, old_lp (M, K'); adv (M,) already normalised; clip, discount (K',).
    """
    logratio = new_lp - old_lp
    ratio = logratio.exp()
    a = adv[:, None] * discount[None, :]
    pg = torch.max(-a * ratio, -a * torch.clamp(ratio, 1 - clip, 1 + clip)).mean()
    with torch.no_grad():  # k3 estimator of KL (Schulman), as DPPO and CleanRL log it
        stats = {"approx_kl": ((ratio - 1) - logratio).mean(),
                 "clipfrac": ((ratio - 1).abs() > clip).float().mean(),
                 "ratio": ratio.detach()}
    return pg, stats


# --------------------------------------------------------------------------- the data
@dataclass
class Batch:
    """One iteration's decisions, each agent's trajectory contiguous and ending in done.

    node_feats (B, F, N, 5), agent_feats (B, F, 4) float32; episode (B,) indexes pos_enc
    (E, N, 32) and neighbors (E, N, k); chains (B, K'+1, T, A) model units; rewards,
    dones (B,); worker_logprobs (B, K') as the rollout computed them (a diagnostic).
    """

    node_feats: np.ndarray
    agent_feats: np.ndarray
    episode: np.ndarray
    pos_enc: np.ndarray
    neighbors: np.ndarray
    chains: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    worker_logprobs: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.rewards)

    def obs(self, idx: np.ndarray, device: str | torch.device = "cpu") -> EncoderInput:
        ep = self.episode[idx]
        return EncoderInput(torch.from_numpy(self.node_feats[idx]),
                            torch.from_numpy(self.pos_enc[ep]),
                            torch.from_numpy(self.agent_feats[idx]),
                            torch.from_numpy(self.neighbors[ep].astype(np.int64))).to(device)


# --------------------------------------------------------------------------- the learner
class Learner:
    """The fine-tuned actor, the critic and their optimizers; `update` is one PPO iteration."""

    def __init__(self, ddpm: DDPM, encoder: ObservationEncoder, ft_denoiser: ConditionalUnet1D,
                 critic: Critic, cfg: DPPOConfig, action_scale: float,
                 ft_encoder: ObservationEncoder | None = None, device: str = "cpu",
                 chunk: int = 256, chain: FineTunedChain | None = None):
        self.ddpm, self.encoder, self.ft_denoiser, self.critic = ddpm, encoder, ft_denoiser, critic
        self.chain = chain  # None: the DDPM chain's last ft_steps steps
        self.ft_encoder, self.cfg, self.scale, self.device = ft_encoder, cfg, action_scale, device
        self.chunk = chunk  # batch size for the no-grad passes (values, frozen conditions)
        actor = list(ft_denoiser.parameters())
        if ft_encoder is not None:
            actor += list(ft_encoder.parameters())
        self.actor_params = actor
        # DPPO uses AdamW with weight decay 0, i.e. Adam.
        self.actor_opt = torch.optim.Adam(actor, lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr)
        for m in (encoder, ft_denoiser, critic, ft_encoder):
            if m is not None:
                m.eval()  # no dropout or batch norm anywhere: eval keeps it explicit
        encoder.requires_grad_(False)

    def state_dict(self) -> dict[str, Any]:
        return {"actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict()}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.actor_opt.load_state_dict(sd["actor_opt"])
        self.critic_opt.load_state_dict(sd["critic_opt"])

    @torch.no_grad()
    def _in_chunks(self, fn, n: int) -> Tensor:
        idx = np.arange(n)
        return torch.cat([fn(idx[i:i + self.chunk]) for i in range(0, n, self.chunk)])

    def actor_cond(self, batch: Batch, idx: np.ndarray, cached: Tensor | None) -> Tensor:
        """The condition of the fine-tuned steps: cached when the encoder is frozen."""
        if self.ft_encoder is None:
            return cached[idx]
        return self.ft_encoder(batch.obs(idx, self.device))

    def update(self, batch: Batch, iteration: int, rng: np.random.Generator) -> dict[str, float]:
        """One PPO iteration over `batch`; the actor learns only after the critic warm-up."""
        cfg, n = self.cfg, len(batch)
        n_ft = batch.chains.shape[1] - 1
        chains = torch.from_numpy(batch.chains).to(self.device)
        values = self._in_chunks(lambda i: self.critic(batch.obs(i, self.device)), n)
        values = values.cpu().numpy().astype(np.float64)
        cond = None
        if self.ft_encoder is None:  # frozen: its outputs are computed once an iteration
            cond = self._in_chunks(lambda i: self.encoder(batch.obs(i, self.device)), n)
        adv, ret = gae(batch.rewards.astype(np.float64), values, batch.dones, cfg.gamma,
                       cfg.gae_lambda)
        adv_t = torch.from_numpy(adv).float().to(self.device)
        ret_t = torch.from_numpy(ret).float().to(self.device)
        clip = clip_coefs(n_ft, cfg).to(self.device)
        discount = denoise_discount(n_ft, cfg.denoise_gamma).to(self.device)
        n_mb = max(1, math.ceil(n / cfg.minibatch))

        # Old log-probs in exactly the minibatches of the first epoch: the first minibatch's
        # forward pass then repeats this one bit for bit, so its ratio is exactly 1.
        first = np.array_split(rng.permutation(n), n_mb)
        old_lp = torch.empty(n, n_ft, device=self.device)
        with torch.no_grad():
            for mb in first:
                old_lp[mb] = chain_log_prob(self.ddpm, self.ft_denoiser, chains[mb],
                                            self.actor_cond(batch, mb, cond), cfg, self.scale,
                                            self.chain)
        gap = float("nan")
        if batch.worker_logprobs is not None:
            gap = float((old_lp.cpu() - torch.from_numpy(batch.worker_logprobs)).abs().max())

        learn_actor = iteration >= cfg.critic_warmup
        log: dict[str, list] = {k: [] for k in ("pg_loss", "v_loss", "approx_kl", "clipfrac")}
        ratios, v_first = [], []
        first_dev = first_kl = float("nan")
        kl_stop = False
        for epoch in range(cfg.epochs):
            if kl_stop:
                break
            order = first if epoch == 0 else np.array_split(rng.permutation(n), n_mb)
            for j, mb in enumerate(order):
                with torch.set_grad_enabled(learn_actor):
                    new_lp = chain_log_prob(self.ddpm, self.ft_denoiser, chains[mb],
                                            self.actor_cond(batch, mb, cond), cfg, self.scale,
                                            self.chain)
                a = adv_t[mb]
                a = (a - a.mean()) / (a.std() + 1e-8) if len(mb) > 1 else a * 0
                pg, st = ppo_loss(new_lp, old_lp[mb], a, clip, discount)
                if learn_actor and cfg.target_kl is not None and st["approx_kl"] > cfg.target_kl:
                    kl_stop = True
                    break
                if learn_actor:
                    self.actor_opt.zero_grad(set_to_none=True)
                    pg.backward()
                    self._clip(self.actor_params)
                    self.actor_opt.step()
                v = self.critic(batch.obs(mb, self.device))
                v_loss = 0.5 * ((v - ret_t[mb]) ** 2).mean()
                self.critic_opt.zero_grad(set_to_none=True)
                v_loss.backward()
                self._clip(list(self.critic.parameters()))
                self.critic_opt.step()

                if epoch == 0 and j == 0:
                    first_dev = float((st["ratio"] - 1).abs().max())
                    first_kl = float(st["approx_kl"])
                if epoch == 0:
                    v_first.append(v_loss.item())
                log["pg_loss"].append(pg.item())
                log["v_loss"].append(v_loss.item())
                log["approx_kl"].append(float(st["approx_kl"]))
                log["clipfrac"].append(float(st["clipfrac"]))
                ratios.append(st["ratio"].flatten())
        r = torch.cat(ratios)
        last = log["v_loss"][-n_mb:]
        return {"decisions": n, "actor_updated": learn_actor, "minibatches": len(log["pg_loss"]),
                "kl_stop": kl_stop,
                "pg_loss": float(np.mean(log["pg_loss"])),
                "v_loss_first_epoch": float(np.mean(v_first)),
                "v_loss_last_epoch": float(np.mean(last)),
                "approx_kl": float(np.mean(log["approx_kl"])),
                "clipfrac": float(np.mean(log["clipfrac"])),
                "ratio_mean": float(r.mean()), "ratio_min": float(r.min()),
                "ratio_max": float(r.max()),
                "first_ratio_dev": first_dev, "first_approx_kl": first_kl,
                "explained_variance": explained_variance(values, ret),
                "value_mean": float(values.mean()), "return_mean": float(ret.mean()),
                "logprob_gap": gap}

    def _clip(self, params: list) -> None:
        if self.cfg.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(params, self.cfg.max_grad_norm)
