"""The samplers of a DDPM checkpoint, one interface for all three (conventions: ddpm.py).

- `DDPMSampler`: all K steps of the DDPM posterior, noisiest first.
- `DDIMSampler`: `steps` of them (Song et al. 2021) with noise scale `eta`; warm starts.
- `DirectSampler`: one call of a denoiser that predicts x0 (a one-step student).

A sampler is picked by name in one place, `make_sampler`, and `from_planning` reads a
checkpoint's planning settings (sampler, steps, eta) into one. Every sampler is a `Sampler`:
`sample(model, cond, n_samples, ...)` draws the actions, `chain_steps()` names the steps
its chain runs and `ft_count()` how many of them a fine-tuned denoiser runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch
from torch import Tensor

if TYPE_CHECKING:
    from collections.abc import Callable

    Denoiser = Callable[[Tensor, Tensor, Tensor], Tensor]

SAMPLER_NAMES = ("ddpm", "ddim", "direct")
Warm = tuple[Tensor, int]  # (guesses (W, T, A), the chain step k at which they enter)


class Schedule(Protocol):
    """What a sampler needs of its noise schedule (ddpm.DDPM is one)."""

    n_steps: int
    ft_steps: int
    clip_sample: float

    def add_noise(self, x0: Tensor, noise: Tensor, k: Tensor | int) -> Tensor: ...

    def step_mean_std(self, model: Denoiser, x_k: Tensor, k: Tensor | int, cond: Tensor,
                      min_std: float | None = None) -> tuple[Tensor, Tensor]: ...

    def ddim_mean_std(self, model: Denoiser, x_k: Tensor, k: Tensor | int,
                      k_prev: Tensor | int, cond: Tensor, eta: float,
                      min_std: float | None = None) -> tuple[Tensor, Tensor]: ...


class PlanningSettings(Protocol):
    """The planning settings a sampler reads (planning.PlanningConfig has them)."""

    sampler: str
    steps: int | None
    eta: float


@dataclass
class SampleResult:
    """What a sampler draws for B conditions x n samples each.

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


class Sampler(Protocol):
    """Draws action sequences from a denoiser over a DDPM schedule."""

    name: str

    def chain_steps(self) -> tuple[list[int], list[int]]:
        """(ks, k_prevs): the step index k of each model call, noisiest first, and the
        index each lands on (-1 the clean end)."""
        ...

    def ft_count(self) -> int:
        """How many steps of the chain the fine-tuned denoiser runs (those with k <
        ft_steps): the length of the chain DPPO optimises."""
        ...

    def sample(self, model: Denoiser, cond: Tensor, n_samples: int = 1, *,
               shape: tuple[int, int] | None = None,
               generator: torch.Generator | None = None, return_chain: bool = False,
               min_std: float | None = None, deterministic: bool = False,
               ft_model: Denoiser | None = None, ft_cond: Tensor | None = None,
               warm: Warm | None = None) -> SampleResult:
        """Draw n_samples action sequences for each of the B conditions cond (B, C).

        shape: (T, A); taken from model.horizon / model.action_dim when omitted.
        generator: a torch.Generator on cond's device makes the draw reproducible.
        return_chain: keep every step's sample, mean and std (DPPO's transitions).
        min_std None: no noise added at the final step. A float: every step, the last
            included, samples N(mean, max(std, min_std)), as DPPO does while fine-tuning,
            so every step has a finite log-probability.
        deterministic: add no noise at all (x_{k-1} = mean); stds still report the floor.
        ft_model: if given, runs the steps with k < ft_steps while `model` (the frozen
            copy) runs the others; ft_cond is its condition (defaults to cond).
        warm: (guesses (W, T, A), k): the last W samples of each condition are replaced,
            at the chain's step k, by the guesses noised to level k (SDEdit), so they are
            refined from there instead of drawn from pure noise.
        """
        ...


def make_sampler(ddpm: Schedule, name: str = "ddpm", steps: int | None = None,
                 eta: float = 0.0) -> Sampler:
    """The sampler called `name` over this schedule: "ddpm" (all K steps; eta unused),
    "ddim" over `steps` steps (None: all K) with noise scale eta (0: deterministic but for
    the initial noise and the min_std floor), or "direct" (one call; eta unused)."""
    if name == "ddpm":
        return DDPMSampler(ddpm, steps)
    if name == "ddim":
        return DDIMSampler(ddpm, steps, eta)
    if name == "direct":
        return DirectSampler(ddpm, steps)
    raise ValueError(f"unknown sampler {name!r} (choose {', '.join(SAMPLER_NAMES)})")


def from_planning(planning: PlanningSettings, ddpm: Schedule, *,
                  eta: float | None = None) -> Sampler:
    """The sampler a checkpoint's planning settings name (sampler, steps, eta); `eta`
    overrides the settings' noise scale (DPPO explores with its own)."""
    return make_sampler(ddpm, planning.sampler, planning.steps,
                        planning.eta if eta is None else eta)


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


class DDPMSampler:
    """All K steps of the DDPM posterior (the chain `diffusion` and `diffusion-ft` run)."""

    name = "ddpm"

    def __init__(self, ddpm: Schedule, steps: int | None = None):
        if steps not in (None, ddpm.n_steps):
            raise ValueError(f"sampler 'ddpm' runs all {ddpm.n_steps} steps, got {steps}")
        self.ddpm = ddpm

    def chain_steps(self) -> tuple[list[int], list[int]]:
        ks = list(range(self.ddpm.n_steps - 1, -1, -1))
        return ks, ks[1:] + [-1]

    def ft_count(self) -> int:
        return _ft_count(self.ddpm, self.chain_steps()[0])

    @torch.no_grad()
    def sample(self, model, cond, n_samples=1, *, shape=None, generator=None,
               return_chain=False, min_std=None, deterministic=False, ft_model=None,
               ft_cond=None, warm=None) -> SampleResult:
        if warm is not None:
            raise ValueError("warm starts need sampler 'ddim'")
        d = self.ddpm
        shape, B, dev, cond, ft_cond = _prepare(model, cond, n_samples, shape, ft_model, ft_cond)
        x = torch.randn((B * n_samples, *shape), device=dev, generator=generator)
        ks = torch.arange(d.n_steps - 1, -1, -1, device=dev)
        chain, means, stds = [x], [], []
        for k in ks.tolist():
            use_ft = ft_model is not None and k < d.ft_steps
            mean, std = d.step_mean_std(
                ft_model if use_ft else model, x, k, ft_cond if use_ft else cond, min_std
            )
            if deterministic or (k == 0 and min_std is None):
                x = mean
            else:
                x = mean + std * torch.randn(x.shape, device=dev, generator=generator)
            if k == 0:  # the action itself stays in the clamp box
                x = x.clamp(-d.clip_sample, d.clip_sample)
            chain.append(x)
            means.append(mean)
            stds.append(std)

        return _result(x, chain, means, stds, B, n_samples, return_chain, ks)


class DDIMSampler:
    """`steps` of the K steps (None: all), each with noise sigma = eta * sqrt(beta_tilde);
    eta = 1 over all K steps is the DDPM chain, eta = 0 deterministic."""

    name = "ddim"

    def __init__(self, ddpm: Schedule, steps: int | None = None, eta: float = 0.0):
        self.ddpm, self.eta = ddpm, eta
        self.steps = ddim_steps(ddpm.n_steps, ddpm.n_steps if steps is None else steps)

    def chain_steps(self) -> tuple[list[int], list[int]]:
        return list(self.steps), self.steps[1:] + [-1]

    def ft_count(self) -> int:
        return _ft_count(self.ddpm, self.steps)

    @torch.no_grad()
    def sample(self, model, cond, n_samples=1, *, shape=None, generator=None,
               return_chain=False, min_std=None, deterministic=False, ft_model=None,
               ft_cond=None, warm=None) -> SampleResult:
        d, eta = self.ddpm, self.eta
        shape, B, dev, cond, ft_cond = _prepare(model, cond, n_samples, shape, ft_model, ft_cond)
        ks, k_prevs = self.chain_steps()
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
                x = _enter_warm(d, x, warm[0], k, B, n_samples, generator)
                chain[-1] = x  # the chain records what step k actually denoised
                entered = True
            use_ft = ft_model is not None and k < d.ft_steps
            last = k_prev < 0
            rows = n_samples if entered else cold
            x_in, c_in = _first(x, B, n_samples, rows), _first(ft_cond if use_ft else cond,
                                                              B, n_samples, rows)
            mean, std = d.ddim_mean_std(ft_model if use_ft else model, x_in, k, k_prev,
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
                x = x.clamp(-d.clip_sample, d.clip_sample)
            chain.append(x)
            means.append(mean)
            stds.append(std)

        return _result(x, chain, means, stds, B, n_samples, return_chain,
                       torch.tensor(ks, device=dev), torch.tensor(k_prevs, device=dev))


class DirectSampler:
    """One call of a denoiser that predicts x0 (PolicyConfig.prediction "x0"): every
    candidate to its action at once, the cold ones from pure noise at step K-1 and the
    last W of each condition from their guesses noised to level warm[1]."""

    name = "direct"

    def __init__(self, ddpm: Schedule, steps: int | None = None):
        if steps not in (None, 1):
            raise ValueError(f"sampler 'direct' makes one network call, got steps={steps}")
        self.ddpm = ddpm

    def chain_steps(self) -> tuple[list[int], list[int]]:
        return [self.ddpm.n_steps - 1], [-1]

    def ft_count(self) -> int:
        raise ValueError("sampler 'direct' makes one call: it has no chain to fine-tune")

    @torch.no_grad()
    def sample(self, model, cond, n_samples=1, *, shape=None, generator=None,
               return_chain=False, min_std=None, deterministic=False, ft_model=None,
               ft_cond=None, warm=None) -> SampleResult:
        if return_chain or ft_model is not None or min_std is not None:
            raise ValueError("sampler 'direct' makes one deterministic call: it has no "
                             "chain to return or fine-tune")
        d = self.ddpm
        if shape is None:
            shape = (model.horizon, model.action_dim)
        B, dev = cond.shape[0], cond.device
        x = torch.randn((B * n_samples, *shape), device=dev, generator=generator)
        k = torch.full((B, n_samples), d.n_steps - 1, device=dev, dtype=torch.long)
        if warm is not None:
            W, level = warm[0].shape[0], warm[1]
            if not 0 < W <= n_samples or not 0 <= level < d.n_steps:
                raise ValueError(f"{W} warm guesses at level {level} for {n_samples} samples "
                                 f"per condition and {d.n_steps} levels")
            x = _enter_warm(d, x, warm[0], level, B, n_samples, generator)
            k[:, n_samples - W:] = level
        x0 = model(x, k.view(-1), cond.repeat_interleave(n_samples, dim=0))
        x0 = x0.clamp(-d.clip_sample, d.clip_sample)
        return _result(x0, [], [], [], B, n_samples, False,
                       torch.tensor([d.n_steps - 1], device=dev),
                       torch.tensor([-1], device=dev))


# ---------------------------------------------------------------------- shared pieces
def _ft_count(ddpm: Schedule, ks: list[int]) -> int:
    return sum(k < ddpm.ft_steps for k in ks)


def _prepare(model, cond: Tensor, n_samples: int, shape: tuple[int, int] | None,
             ft_model, ft_cond: Tensor | None):
    """(shape, B, device, cond, ft_cond) with both conditions repeated for every sample."""
    if shape is None:
        shape = (model.horizon, model.action_dim)
    B, dev = cond.shape[0], cond.device
    cond = cond.repeat_interleave(n_samples, dim=0)
    if ft_model is not None:
        ft_cond = cond if ft_cond is None else ft_cond.repeat_interleave(n_samples, dim=0)
    return shape, B, dev, cond, ft_cond


def _enter_warm(ddpm: Schedule, x: Tensor, guesses: Tensor, k: int, B: int, n_samples: int,
                generator: torch.Generator | None) -> Tensor:
    """x (B * n, T, A) with each condition's last W samples replaced by the W guesses
    noised to level k."""
    W = guesses.shape[0]
    noise = torch.randn((B, *guesses.shape), device=x.device, generator=generator)
    noisy = ddpm.add_noise(guesses.to(x).expand(B, *guesses.shape).reshape(-1, *x.shape[1:]),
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
