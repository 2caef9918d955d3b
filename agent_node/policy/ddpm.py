"""DDPM over normalised action sequences, with what DPPO needs from the denoising chain:
the schedule, the training loss and single reverse steps. The samplers that chain the steps
(DDPM, DDIM, direct) are objects in samplers.py; `DDPM.sample` picks one by name.

Conventions (the same as diffusers' DDPMScheduler with K train = K inference steps):
- Step index k runs over 0..K-1. x_k is a sample at noise level alphas_cumprod[k]; the
  model is called as model(x_k, k, cond) and predicts the noise eps.
- Sampling starts from x_{K-1} ~ N(0, I) and denoising step k maps x_k to x_{k-1}; the
  output of step k = 0 is the action. The chain therefore has K + 1 entries,
  chain[:, :, i] for i = 0..K: chain[..., 0, :, :] is the initial noise, chain[..., i+1, :, :]
  the output of step k = K-1-i, and chain[..., K, :, :] the action.
- "The last ft_steps steps" (fine-tuned by DPPO) are those with k < ft_steps, i.e.
  i >= K - ft_steps; the frozen model runs k >= ft_steps.
- x0 predictions are clamped to [-clip_sample, clip_sample]; the posterior variance is
  "fixed_small" (beta_tilde), clipped at 1e-20.

Few-step sampling (DDIM, Song et al. 2021) runs the same model on a subsequence of the
steps, `ddim_steps(S)`: S step indices from K-1 down to 0, evenly spaced ("trailing", so
the first call sees pure noise). A DDIM step maps x_k to x_{k'} (k' the next index, -1
after k = 0, where alpha_bar is 1) with noise sigma = eta * sqrt(beta_tilde(k, k')); with
eta = 1 and all K steps it is the DDPM step above (the same mean and std), with eta = 0 it
is deterministic. The DDPM path is kept as it was, so `diffusion` and `diffusion-ft` keep
their traces bit for bit.

One-step sampling ("direct") is for a student that predicts x0 itself (trainer/distill.py,
target "chain"): model(x_k, k, cond) is the action, one call for every candidate, each at
its own k. `ddim_from` runs a teacher's deterministic chain from any of its steps: the
student's training target.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from .config import PolicyConfig
from .samplers import PlanningSettings, Sampler, SampleResult, from_planning, make_sampler
from .samplers import ddim_steps as ddim_steps  # re-exported: planning checks warm levels

# model(x_k (B,T,A), k (B,) long, cond (B,C)) -> eps (B,T,A); ConditionalUnet1D is one.
Denoiser = Callable[[Tensor, Tensor, Tensor], Tensor]


def cosine_betas(n_steps: int, s: float = 0.008, max_beta: float = 0.999) -> Tensor:
    """squaredcos_cap_v2 (Nichol & Dhariwal): alpha_bar(t) = cos((t + s)/(1 + s) * pi/2)^2."""

    def alpha_bar(t: float) -> float:
        return math.cos((t + s) / (1 + s) * math.pi / 2) ** 2

    betas = [
        min(1 - alpha_bar((i + 1) / n_steps) / alpha_bar(i / n_steps), max_beta)
        for i in range(n_steps)
    ]
    return torch.tensor(betas, dtype=torch.float64)


def log_prob(
    x: Tensor, mean: Tensor, std: Tensor, clamp: tuple[float, float] | None = (-5.0, 2.0)
) -> Tensor:
    """Gaussian log density of each element, clamped per element (DPPO keeps the ratio of
    near-deterministic steps from exploding this way). Same shape as x."""
    var = std**2
    lp = -((x - mean) ** 2) / (2 * var) - torch.log(std) - 0.5 * math.log(2 * math.pi)
    return lp if clamp is None else lp.clamp(*clamp)


class DDPM:
    """Noise schedule plus the training loss and the sampler; holds no parameters."""

    def __init__(
        self,
        n_steps: int = 20,
        clip_sample: float = 1.0,
        ft_steps: int = 10,
        device: torch.device | str = "cpu",
    ):
        if not 1 <= ft_steps <= n_steps:
            raise ValueError(f"ft_steps must be in [1, {n_steps}], got {ft_steps}")
        self.n_steps, self.clip_sample, self.ft_steps = n_steps, clip_sample, ft_steps
        betas = cosine_betas(n_steps)
        alphas = 1.0 - betas
        ac = torch.cumprod(alphas, dim=0)
        ac_prev = torch.cat([torch.ones(1, dtype=ac.dtype), ac[:-1]])  # alpha_bar_{k-1}, 1 at k=0
        # Posterior q(x_{k-1} | x_k, x0) = N(c0 * x0 + ck * x_k, var), DDPM eq. (7).
        var = betas * (1 - ac_prev) / (1 - ac)
        sched = {
            "betas": betas,
            "alphas_cumprod": ac,
            "sqrt_ac": ac.sqrt(),
            "sqrt_1m_ac": (1 - ac).sqrt(),
            "coef_x0": ac_prev.sqrt() * betas / (1 - ac),
            "coef_xk": alphas.sqrt() * (1 - ac_prev) / (1 - ac),
            "post_std": var.clamp(min=1e-20).sqrt(),
            # alpha_bar_{k'} looked up at k' + 1: index 0 is k' = -1 (alpha_bar 1, clean).
            "ac_ext": torch.cat([torch.ones(1, dtype=ac.dtype), ac]),
        }
        self._sched = {name: t.float().to(device) for name, t in sched.items()}

    @classmethod
    def from_config(cls, cfg: PolicyConfig, device: torch.device | str = "cpu") -> DDPM:
        return cls(cfg.denoise_steps, cfg.clip_sample, cfg.ft_steps, device)

    def to(self, device: torch.device | str) -> DDPM:
        self._sched = {name: t.to(device) for name, t in self._sched.items()}
        return self

    def __getattr__(self, name: str) -> Tensor:  # ddpm.betas, ddpm.alphas_cumprod, ...
        sched = self.__dict__.get("_sched", {})
        if name in sched:
            return sched[name]
        raise AttributeError(name)

    def _at(self, name: str, k: Tensor, like: Tensor) -> Tensor:
        """Schedule entry for each row's k, shaped to broadcast against `like` (B, ...)."""
        v = self._sched[name].to(like.device)[k]
        return v.view(-1, *([1] * (like.dim() - 1)))

    def _steps(self, k: Tensor | int, batch: int, device: torch.device) -> Tensor:
        k = torch.as_tensor(k, device=device, dtype=torch.long)
        return k.expand(batch) if k.dim() == 0 else k

    # ------------------------------------------------------------------ training
    def add_noise(self, x0: Tensor, noise: Tensor, k: Tensor | int) -> Tensor:
        """Forward process q(x_k | x0) = N(sqrt(abar_k) x0, (1 - abar_k) I)."""
        k = self._steps(k, x0.shape[0], x0.device)
        return self._at("sqrt_ac", k, x0) * x0 + self._at("sqrt_1m_ac", k, x0) * noise

    def training_loss(
        self,
        model: Denoiser,
        x0: Tensor,
        cond: Tensor,
        n_noise: int = 1,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """MSE between true and predicted noise, k ~ U{0..K-1}.

        x0 (B, T, A) normalised actions, cond (B, C). With n_noise > 1 every (x0, cond)
        pair gets n_noise independent (k, eps) draws, so the encoder that made `cond`
        runs once for all of them.
        """
        if n_noise > 1:
            x0 = x0.repeat_interleave(n_noise, dim=0)
            cond = cond.repeat_interleave(n_noise, dim=0)
        B = x0.shape[0]
        k = torch.randint(0, self.n_steps, (B,), device=x0.device, generator=generator)
        noise = torch.randn(x0.shape, device=x0.device, dtype=x0.dtype, generator=generator)
        return F.mse_loss(model(self.add_noise(x0, noise, k), k, cond), noise)

    # ------------------------------------------------------------------ one reverse step
    def step_mean_std(
        self,
        model: Denoiser,
        x_k: Tensor,
        k: Tensor | int,
        cond: Tensor,
        min_std: float | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Mean and std of p(x_{k-1} | x_k): mean from the clamped x0 prediction, std the
        posterior std raised to at least `min_std` (DPPO's floor; give it in normalised
        units, i.e. raw floor / action_scale). Both shaped like x_k; differentiable."""
        k = self._steps(k, x_k.shape[0], x_k.device)
        eps = model(x_k, k, cond)
        x0 = (x_k - self._at("sqrt_1m_ac", k, x_k) * eps) / self._at("sqrt_ac", k, x_k)
        x0 = x0.clamp(-self.clip_sample, self.clip_sample)
        mean = self._at("coef_x0", k, x_k) * x0 + self._at("coef_xk", k, x_k) * x_k
        std = self._at("post_std", k, x_k).expand_as(x_k)
        if min_std is not None:
            std = std.clamp(min=min_std)
        return mean, std

    def ddim_mean_std(
        self,
        model: Denoiser,
        x_k: Tensor,
        k: Tensor | int,
        k_prev: Tensor | int,
        cond: Tensor,
        eta: float,
        min_std: float | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Mean and std of the DDIM step x_k -> x_{k_prev} (k_prev < k; -1 is the clean
        end): x0 predicted and clamped as in step_mean_std, the noise re-derived from the
        clamped x0 (diffusers' use_clipped_model_output, which makes eta = 1 over
        consecutive steps the DDPM step), sigma = eta * sqrt(beta_tilde(k, k_prev)) raised
        to at least min_std. Both shaped like x_k; differentiable."""
        k = self._steps(k, x_k.shape[0], x_k.device)
        k_prev = self._steps(k_prev, x_k.shape[0], x_k.device)
        ab = self._at("alphas_cumprod", k, x_k)
        ab_prev = self._at("ac_ext", k_prev + 1, x_k)
        eps = model(x_k, k, cond)
        x0 = ((x_k - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-self.clip_sample,
                                                                 self.clip_sample)
        eps = (x_k - ab.sqrt() * x0) / (1 - ab).sqrt()
        var = (1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev)
        sigma = eta * var.clamp(min=0).sqrt()
        mean = ab_prev.sqrt() * x0 + (1 - ab_prev - sigma**2).clamp(min=0).sqrt() * eps
        std = sigma.expand_as(x_k)
        if min_std is not None:
            std = std.clamp(min=min_std)
        return mean, std

    # ------------------------------------------------------------------ sampling
    def sampler(self, name: str = "ddpm", steps: int | None = None,
                eta: float = 0.0) -> Sampler:
        """The sampler called `name` over this schedule (samplers.make_sampler)."""
        return make_sampler(self, name, steps, eta)

    def sampler_for(self, planning: PlanningSettings, eta: float | None = None) -> Sampler:
        """The sampler a checkpoint's planning settings name (samplers.from_planning)."""
        return from_planning(planning, self, eta=eta)

    def chain_steps(self, sampler: str = "ddpm",
                    steps: int | None = None) -> tuple[list[int], list[int]]:
        """(ks, k_prevs) of the chain a sampler runs: DDPM all K steps, DDIM `steps` of
        them (all K when None)."""
        return make_sampler(self, sampler, steps).chain_steps()

    def ft_count(self, sampler: str = "ddpm", steps: int | None = None) -> int:
        """How many steps of that chain the fine-tuned denoiser runs (those with k <
        ft_steps): the length of the chain DPPO optimises."""
        return make_sampler(self, sampler, steps).ft_count()

    def sample(
        self,
        model: Denoiser,
        cond: Tensor,
        n_samples: int = 1,
        *,
        sampler: str = "ddpm",
        steps: int | None = None,
        eta: float = 0.0,
        **draw: Any,
    ) -> SampleResult:
        """`self.sampler(sampler, steps, eta).sample(model, cond, n_samples, **draw)`: the
        keywords of Sampler.sample (shape, generator, return_chain, min_std, deterministic,
        ft_model, ft_cond, warm) pass through."""
        return make_sampler(self, sampler, steps, eta).sample(model, cond, n_samples, **draw)

    @torch.no_grad()
    def ddim_from(self, model: Denoiser, x_k: Tensor, k: int, cond: Tensor,
                  steps: int | None) -> Tensor:
        """The deterministic (eta 0) DDIM chain of `steps` steps run from x_k, a sample at
        the chain's step k, to its clamped action: what the planner's chain makes of a cold
        (k = K-1) or warm (k = warm_level) candidate. A one-step student learns this."""
        ks, k_prevs = self.chain_steps("ddim", steps)
        if k not in ks:
            raise ValueError(f"step {k} is not a step of the chain {ks}")
        x = x_k
        for kk, k_prev in zip(ks, k_prevs, strict=True):
            if kk <= k:
                x, _ = self.ddim_mean_std(model, x, kk, k_prev, cond, 0.0)
        return x.clamp(-self.clip_sample, self.clip_sample)
