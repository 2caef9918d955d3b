"""DDPM over normalised action sequences, with what DPPO needs from the denoising chain.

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
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .config import PolicyConfig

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


@dataclass
class SampleResult:
    """Output of `DDPM.sample` for B conditions x n samples each.

    x0     (B, n, T, A) the final (clamped) actions, normalised units.
    chain  (B, n, K+1, T, A) x_{K-1}..x_{-1}=x0; None unless return_chain.
    means  (B, n, K, T, A) the mean of each denoising step's Gaussian; None unless return_chain.
    stds   (B, n, K, T, A) its std (floored by min_std); None unless return_chain.
    ks     (K,) the step index k of each denoising step: K-1, ..., 0 (DDPM), or the
           S indices of a DDIM chain (then K reads S above).
    k_prevs (K,) the index each step lands on (ks shifted, -1 last); None for DDPM.
    """

    x0: Tensor
    ks: Tensor
    k_prevs: Tensor | None = None
    chain: Tensor | None = None
    means: Tensor | None = None
    stds: Tensor | None = None

    def last(self, n_steps: int) -> tuple[Tensor, Tensor, Tensor]:
        """The last n_steps denoising steps (the part DPPO fine-tunes) as transitions.

        Returns ks (n,), x_in and x_out, both (B, n_samples, n, T, A): step i maps
        x_in[..., i, :, :] (the sample x_k, k = ks[i]) to x_out[..., i, :, :]. Its
        log-probability under a model is log_prob(x_out, *step_mean_std(model, x_in, k, ...)).
        """
        if self.chain is None:
            raise ValueError("sample(..., return_chain=True) is needed for the chain")
        sub = self.chain[:, :, -(n_steps + 1):]
        return self.ks[-n_steps:], sub[:, :, :-1], sub[:, :, 1:]


def ddim_steps(n_train: int, n_steps: int) -> list[int]:
    """The S = n_steps step indices a DDIM chain runs, noisiest first: K-1 ... 0 evenly
    spaced and rounded ("trailing" spacing: every chain starts from pure noise at K-1 and
    ends at k = 0). n_steps = K gives K-1, ..., 0, the DDPM chain's own steps."""
    if not 1 <= n_steps <= n_train:
        raise ValueError(f"DDIM steps must be in [1, {n_train}], got {n_steps}")
    if n_steps == 1:
        return [n_train - 1]
    # S <= K points over K-1 are >= 1 apart, so rounding keeps them distinct.
    return [int(round(v)) for v in np.linspace(n_train - 1, 0, n_steps)]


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

    def chain_steps(self, sampler: str = "ddpm",
                    steps: int | None = None) -> tuple[list[int], list[int]]:
        """(ks, k_prevs) of the chain a sampler runs: DDPM all K steps, DDIM `steps` of
        them (all K when None)."""
        if sampler == "ddpm":
            if steps not in (None, self.n_steps):
                raise ValueError(f"sampler 'ddpm' runs all {self.n_steps} steps, got {steps}")
            ks = list(range(self.n_steps - 1, -1, -1))
        elif sampler == "ddim":
            ks = ddim_steps(self.n_steps, self.n_steps if steps is None else steps)
        else:
            raise ValueError(f"unknown sampler {sampler!r} (choose ddpm or ddim)")
        return ks, ks[1:] + [-1]

    def ft_count(self, sampler: str = "ddpm", steps: int | None = None) -> int:
        """How many steps of that chain the fine-tuned denoiser runs (those with k <
        ft_steps): the length of the chain DPPO optimises."""
        return sum(k < self.ft_steps for k in self.chain_steps(sampler, steps)[0])

    # ------------------------------------------------------------------ sampling
    @torch.no_grad()
    def sample(
        self,
        model: Denoiser,
        cond: Tensor,
        n_samples: int = 1,
        *,
        shape: tuple[int, int] | None = None,
        generator: torch.Generator | None = None,
        return_chain: bool = False,
        min_std: float | None = None,
        deterministic: bool = False,
        ft_model: Denoiser | None = None,
        ft_cond: Tensor | None = None,
        sampler: str = "ddpm",
        steps: int | None = None,
        eta: float = 0.0,
        warm: tuple[Tensor, int] | None = None,
    ) -> SampleResult:
        """Draw n_samples action sequences for each of the B conditions cond (B, C).

        shape: (T, A); taken from model.horizon / model.action_dim when omitted.
        min_std None: plain DDPM (no noise added at the final step k = 0).
        min_std float: every step, k = 0 included, samples N(mean, max(std, min_std)),
            as DPPO does during fine-tuning, so every step has a finite log-probability.
        deterministic: add no noise at all (x_{k-1} = mean); stds still report the floor.
        ft_model: if given, runs the last ft_steps steps (k < ft_steps) while `model` (the
            frozen copy) runs k >= ft_steps; ft_cond is its condition (defaults to cond).
        generator: a torch.Generator on cond's device makes the draw reproducible.
        sampler, steps, eta: "ddpm" (all K steps; steps and eta unused), "ddim" over
            `steps` steps (None: all K) with noise scale eta (0: deterministic but for
            the initial noise and the min_std floor), or "direct" (a denoiser predicting
            x0: one call, no chain; steps and eta unused).
        warm: (guesses (W, T, A), k) for "ddim" and "direct": the last W samples of each
            condition are replaced, at the chain's step k, by the guesses noised to level k
            (SDEdit), so they are refined from there instead of drawn from pure noise.
        """
        if sampler == "direct":
            if return_chain or ft_model is not None or min_std is not None:
                raise ValueError("sampler 'direct' makes one deterministic call: it has no "
                                 "chain to return or fine-tune")
            return self._sample_direct(model, cond, n_samples, shape, generator, warm)
        if sampler != "ddpm":
            return self._sample_ddim(model, cond, n_samples, shape, generator, return_chain,
                                     min_std, deterministic, ft_model, ft_cond, steps, eta,
                                     warm)
        if warm is not None:
            raise ValueError("warm starts need sampler 'ddim'")
        if shape is None:
            shape = (model.horizon, model.action_dim)  # type: ignore[attr-defined]
        B, dev = cond.shape[0], cond.device
        cond = cond.repeat_interleave(n_samples, dim=0)
        if ft_model is not None:
            ft_cond = cond if ft_cond is None else ft_cond.repeat_interleave(n_samples, dim=0)
        Bn = B * n_samples

        x = torch.randn((Bn, *shape), device=dev, generator=generator)
        ks = torch.arange(self.n_steps - 1, -1, -1, device=dev)
        chain, means, stds = [x], [], []
        for k in ks.tolist():
            use_ft = ft_model is not None and k < self.ft_steps
            mean, std = self.step_mean_std(
                ft_model if use_ft else model, x, k, ft_cond if use_ft else cond, min_std
            )
            if deterministic or (k == 0 and min_std is None):
                x = mean
            else:
                x = mean + std * torch.randn(x.shape, device=dev, generator=generator)
            if k == 0:  # the action itself stays in the clamp box
                x = x.clamp(-self.clip_sample, self.clip_sample)
            chain.append(x)
            means.append(mean)
            stds.append(std)

        return _result(x, chain, means, stds, B, n_samples, return_chain, ks)

    def _sample_ddim(self, model, cond, n_samples, shape, generator, return_chain, min_std,
                     deterministic, ft_model, ft_cond, steps, eta, warm=None) -> SampleResult:
        """`sample` with sampler="ddim": the same conventions over the DDIM chain."""
        if shape is None:
            shape = (model.horizon, model.action_dim)
        B, dev = cond.shape[0], cond.device
        cond = cond.repeat_interleave(n_samples, dim=0)
        if ft_model is not None:
            ft_cond = cond if ft_cond is None else ft_cond.repeat_interleave(n_samples, dim=0)
        ks, k_prevs = self.chain_steps("ddim", steps)
        x = torch.randn((B * n_samples, *shape), device=dev, generator=generator)
        if warm is not None and warm[1] not in ks:
            raise ValueError(f"warm start at step {warm[1]}, not a step of the chain {ks}")
        if warm is not None and not 0 < warm[0].shape[0] <= n_samples:
            raise ValueError(f"{warm[0].shape[0]} warm guesses for {n_samples} samples per "
                             "condition")
        # Before the warm entry the last W samples of each condition are denoised only to be
        # replaced: unless the chain is kept, denoise the cold ones alone (rows are
        # independent, so the result is the same; the noise drawn is the same too).
        cold = n_samples - warm[0].shape[0] if warm is not None and not return_chain else n_samples
        entered = warm is None
        chain, means, stds = [x], [], []
        for k, k_prev in zip(ks, k_prevs, strict=True):
            if warm is not None and k == warm[1]:
                x = self._enter_warm(x, warm[0], k, B, n_samples, generator)
                chain[-1] = x  # the chain records what step k actually denoised
                entered = True
            use_ft = ft_model is not None and k < self.ft_steps
            last = k_prev < 0
            rows = n_samples if entered else cold
            x_in, c_in = _first(x, B, n_samples, rows), _first(ft_cond if use_ft else cond,
                                                              B, n_samples, rows)
            mean, std = self.ddim_mean_std(ft_model if use_ft else model, x_in, k, k_prev,
                                           c_in, eta, min_std)
            if deterministic or (min_std is None and (last or eta == 0)):
                out = mean
            else:
                noise = torch.randn(x.shape, device=dev, generator=generator)
                out = mean + std * _first(noise, B, n_samples, rows)
            if rows < n_samples:  # the warm rows keep their stale values until the entry
                x = x.view(B, n_samples, *x.shape[1:]).clone()
                x[:, :rows] = out.view(B, rows, *x.shape[2:])
                x = x.view(B * n_samples, *x.shape[2:])
            else:
                x = out
            if last:
                x = x.clamp(-self.clip_sample, self.clip_sample)
            chain.append(x)
            means.append(mean)
            stds.append(std)

        return _result(x, chain, means, stds, B, n_samples, return_chain,
                       torch.tensor(ks, device=dev), torch.tensor(k_prevs, device=dev))

    def _sample_direct(self, model, cond, n_samples, shape, generator, warm) -> SampleResult:
        """`sample` with sampler="direct", for a denoiser that predicts x0: one call maps
        every candidate to its action, the cold ones from pure noise at step K-1 and the
        last W of each condition from their guesses noised to level warm[1]."""
        if shape is None:
            shape = (model.horizon, model.action_dim)
        B, dev = cond.shape[0], cond.device
        x = torch.randn((B * n_samples, *shape), device=dev, generator=generator)
        k = torch.full((B, n_samples), self.n_steps - 1, device=dev, dtype=torch.long)
        if warm is not None:
            W, level = warm[0].shape[0], warm[1]
            if not 0 < W <= n_samples or not 0 <= level < self.n_steps:
                raise ValueError(f"{W} warm guesses at level {level} for {n_samples} samples "
                                 f"per condition and {self.n_steps} levels")
            x = self._enter_warm(x, warm[0], level, B, n_samples, generator)
            k[:, n_samples - W:] = level
        x0 = model(x, k.view(-1), cond.repeat_interleave(n_samples, dim=0))
        x0 = x0.clamp(-self.clip_sample, self.clip_sample)
        return _result(x0, [], [], [], B, n_samples, False,
                       torch.tensor([self.n_steps - 1], device=dev),
                       torch.tensor([-1], device=dev))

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

    def _enter_warm(self, x: Tensor, guesses: Tensor, k: int, B: int, n_samples: int,
                    generator: torch.Generator | None) -> Tensor:
        """x (B * n, T, A) with each condition's last W samples replaced by the W guesses
        noised to level k."""
        W = guesses.shape[0]
        noise = torch.randn((B, *guesses.shape), device=x.device, generator=generator)
        noisy = self.add_noise(guesses.to(x).expand(B, *guesses.shape).reshape(-1, *x.shape[1:]),
                               noise.view(-1, *x.shape[1:]), k)
        x = x.view(B, n_samples, *x.shape[1:]).clone()
        x[:, n_samples - W:] = noisy.view(B, W, *x.shape[2:])
        return x.view(B * n_samples, *x.shape[2:])


def _first(t: Tensor, B: int, n_samples: int, rows: int) -> Tensor:
    """t (B * n, ...) restricted to the first `rows` samples of each condition."""
    if rows == n_samples:
        return t
    return t.view(B, n_samples, *t.shape[1:])[:, :rows].reshape(B * rows, *t.shape[1:])


def _result(x: Tensor, chain: list[Tensor], means: list[Tensor], stds: list[Tensor], B: int,
            n_samples: int, return_chain: bool, ks: Tensor,
            k_prevs: Tensor | None = None) -> SampleResult:
    """A sampler's output, per condition and sample: (B * n, ...) -> (B, n, ...)."""

    def per_sample(t: Tensor) -> Tensor:
        return t.view(B, n_samples, *t.shape[1:])

    result = SampleResult(x0=per_sample(x), ks=ks, k_prevs=k_prevs)
    if return_chain:
        result.chain = per_sample(torch.stack(chain, dim=1))
        result.means = per_sample(torch.stack(means, dim=1))
        result.stds = per_sample(torch.stack(stds, dim=1))
    return result
