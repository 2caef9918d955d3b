"""How a checkpoint plans: the `planning` block of its config.json.

The diffusion planner samples `candidates` paths, scores each by the predicted covariance
trace with virtual measurements of value `virtual` ("zero": the paper's code, "mean": the
posterior mean), executes the best one's first `execute_waypoints` waypoints, and samples
with `sampler` over `steps` denoising steps (only "ddpm" over all of the checkpoint's
`denoise_steps`; "ddim" over `steps` of them, null meaning all, with noise scale `eta`, 0
for the deterministic DDIM chain). With `warm_candidates` W > 0 (DDIM or direct), W of the
candidates start from the previous decision's plan instead of pure noise: its remaining
waypoints, shifted by the executed ones and extended straight, noised to the chain's step
`warm_level` and denoised from there (SDEdit-style), so a good plan is refined rather than
found again; at an episode's first decision, or when the agent is not where the previous plan
left it, all candidates start from noise. Sampler "direct" is for a one-step student (a
checkpoint whose denoiser predicts x0: `aid train distill --target chain`): one network call
for all candidates, the cold ones from pure noise at step K-1 and the warm ones from their
guesses noised to `warm_level`, each mapped to its action at once (`steps` and `eta` unused).
`kernels` picks how the U-Net runs on CPU: "conv" (torch's convolutions, what the earliest
results used) or "gemm" (the same weights re-laid out as one GEMM a convolution,
FiLM once a step: agent_node/policy/unet_gemm.py; equal to float32 rounding, so traces
agree statistically, not bit for bit); on a GPU both run the convolutions.

A checkpoint without the block plans as the paper does (DEFAULT: 5 candidates, value 0),
so `diffusion` and `diffusion-ft` keep their traces. A bench may override any field with a
spec suffix, `NAME[:DIR]@key=value[,key=value...]` (keys are the field names), e.g.
`diffusion-ft@candidates=16,virtual=mean`.

Two settings exist to measure what the intent is worth: `intent` "path" publishes the
Gaussian of the chosen path alone instead of all sampled waypoints, and `peer_intents`
"ignored" gives the network zeros where the peers' fused intent goes, and `peer_plans`
"ignored" scores the candidates without the peers' planned waypoints (both ignored: an agent
that coordinates with nobody). `random_candidates` R > 0 scores R heading
random walks (the `shoot` planner's cold draws, from the planner's own seeded stream) beside
the network's `candidates`: a proposal mixture whose worth the bench measures. `refine` R > 0
searches on from the network's proposals: R rounds of the cross-entropy method (`shoot`'s,
agent_node/planners/shoot.py), each drawing `candidates` heading walks around the `elite`
best paths so far, so the network proposes where to look and the search refines it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

VIRTUAL_MODES = ("zero", "mean")
SAMPLERS = ("ddpm", "ddim", "direct")
KERNELS = ("conv", "gemm")
INTENTS = ("samples", "path")
PEER_INTENTS = ("fused", "ignored")
PEER_PLANS = ("scored", "ignored")


class PlanningError(ValueError):
    """Invalid planning settings; str(error) names the field and why."""


@dataclass(frozen=True)
class PlanningConfig:
    candidates: int = 5
    virtual: str = "zero"
    execute_waypoints: int = 2
    sampler: str = "ddpm"
    steps: int | None = None  # denoising steps; None: all of the checkpoint's
    eta: float = 0.0  # DDIM's noise scale (0 deterministic, 1 the DDPM posterior's); ddim only
    warm_candidates: int = 0  # candidates started from the previous plan; ddim only
    warm_level: int = 10  # the chain step (noise level k) at which they enter
    kernels: str = "conv"  # the U-Net's CPU implementation: "conv" or "gemm"
    intent: str = "samples"  # the Gaussian published: of all C x T sampled waypoints, or the path's
    peer_intents: str = "fused"  # the peers' fused intent as a node feature, or "ignored" (zeros)
    peer_plans: str = "scored"  # score on the peers' planned waypoints, or "ignored"
    random_candidates: int = 0  # heading random walks (`shoot`'s) scored beside the network's
    hold: int = 0  # decisions in a row that may walk on along the last plan (docs/SCORING.md)
    refine: int = 0  # cross-entropy rounds of `candidates` walks after the network's draw
    elite: int = 8  # paths a refine round is centred on

    def __post_init__(self) -> None:
        def positive_int(name: str, v: Any) -> None:
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise PlanningError(f"planning {name} must be an integer >= 1, got {v!r}")

        positive_int("candidates", self.candidates)
        positive_int("execute_waypoints", self.execute_waypoints)
        if self.steps is not None:
            positive_int("steps", self.steps)
        if self.virtual not in VIRTUAL_MODES:
            raise PlanningError(f"planning virtual must be one of {', '.join(VIRTUAL_MODES)}, "
                                f"got {self.virtual!r}")
        if (not isinstance(self.eta, (int, float)) or isinstance(self.eta, bool)
                or not 0.0 <= self.eta <= 1.0):
            raise PlanningError(f"planning eta must be a number in [0, 1], got {self.eta!r}")
        if self.sampler not in SAMPLERS:
            raise PlanningError(f"planning sampler must be one of {', '.join(SAMPLERS)}, "
                                f"got {self.sampler!r}")
        if self.kernels not in KERNELS:
            raise PlanningError(f"planning kernels must be one of {', '.join(KERNELS)}, "
                                f"got {self.kernels!r}")
        for name, allowed in (("intent", INTENTS), ("peer_intents", PEER_INTENTS),
                              ("peer_plans", PEER_PLANS)):
            if getattr(self, name) not in allowed:
                raise PlanningError(f"planning {name} must be one of {', '.join(allowed)}, "
                                    f"got {getattr(self, name)!r}")
        positive_int("elite", self.elite)
        for name in ("warm_candidates", "warm_level", "random_candidates", "hold", "refine"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise PlanningError(f"planning {name} must be an integer >= 0, got {v!r}")

    def check_policy(self, horizon: int, denoise_steps: int, prediction: str = "eps") -> None:
        """The settings that depend on the model: raise PlanningError if they do not fit.
        `prediction` is what the denoiser outputs (PolicyConfig.prediction)."""
        if (self.sampler == "direct") != (prediction == "x0"):
            raise PlanningError(
                f"planning sampler {self.sampler!r} does not fit a denoiser predicting "
                f"{prediction!r}: sampler 'direct' runs exactly the x0-predicting (one-step) "
                "checkpoints, 'ddpm' and 'ddim' the noise-predicting ones")
        if self.sampler == "direct" and self.steps not in (None, 1):
            raise PlanningError(f"planning steps={self.steps}: sampler 'direct' makes one "
                                "network call")
        if self.execute_waypoints > horizon:
            raise PlanningError(f"planning execute_waypoints={self.execute_waypoints} exceeds "
                                f"the policy's horizon of {horizon} waypoints")
        if self.sampler == "ddpm" and self.steps not in (None, denoise_steps):
            raise PlanningError(f"planning steps={self.steps}: sampler 'ddpm' runs all "
                                f"{denoise_steps} denoising steps of this checkpoint")
        if self.sampler == "ddim" and self.steps is not None and self.steps > denoise_steps:
            raise PlanningError(f"planning steps={self.steps} exceeds the checkpoint's "
                                f"{denoise_steps} denoising steps")
        if self.refine and self.elite > self.candidates + self.random_candidates:
            raise PlanningError(f"planning elite={self.elite} exceeds the paths drawn before "
                                f"refining ({self.candidates + self.random_candidates})")
        if self.warm_candidates > self.candidates:
            raise PlanningError(f"planning warm_candidates={self.warm_candidates} exceeds "
                                f"candidates={self.candidates}")
        if self.warm_candidates and self.sampler == "ddpm":
            raise PlanningError("planning warm_candidates needs sampler 'ddim' or 'direct' "
                                "(a warm candidate enters the chain part-way)")
        if self.warm_candidates and self.sampler == "direct":
            if self.warm_level >= denoise_steps:
                raise PlanningError(f"planning warm_level={self.warm_level} is not a noise "
                                    f"level of this checkpoint (0-{denoise_steps - 1})")
        elif self.warm_candidates:
            from .ddpm import ddim_steps  # the chain's noise levels (ddpm imports no planning)

            ks = ddim_steps(denoise_steps, self.steps or denoise_steps)
            if self.warm_level not in ks:
                raise PlanningError(f"planning warm_level={self.warm_level} is not a step of "
                                    f"this chain (steps {ks})")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> PlanningConfig:
        if not isinstance(d, dict):
            raise PlanningError(f"planning must be a JSON object, got {type(d).__name__}")
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise PlanningError(f"planning has unknown keys {unknown}")
        return cls(**d)

    def with_options(self, options: dict[str, str]) -> PlanningConfig:
        """These settings with spec options (strings, as typed) applied."""
        changes: dict[str, Any] = {}
        for key, text in options.items():
            if key not in FIELD_TYPES:
                raise PlanningError(f"unknown planning option {key!r} "
                                    f"(choose from {', '.join(FIELD_TYPES)})")
            kind = FIELD_TYPES[key]
            if kind in (int, float):
                try:
                    changes[key] = kind(text)
                except ValueError:
                    raise PlanningError(f"planning option {key}={text!r} is not "
                                        f"{'an integer' if kind is int else 'a number'}"
                                        ) from None
            else:
                changes[key] = text
        return replace(self, **changes)


DEFAULT = PlanningConfig()
FIELD_TYPES = {"candidates": int, "virtual": str, "execute_waypoints": int, "sampler": str,
               "steps": int, "eta": float, "warm_candidates": int, "warm_level": int,
               "kernels": str, "intent": str, "peer_intents": str,
               "peer_plans": str, "random_candidates": int, "hold": int,
               "refine": int, "elite": int}


def from_meta(meta: dict[str, Any]) -> PlanningConfig:
    """A checkpoint's planning settings; DEFAULT (the paper's) when it has no block."""
    return PlanningConfig.from_dict(meta["planning"]) if "planning" in meta else DEFAULT


def parse_options(text: str) -> dict[str, str]:
    """'candidates=16,virtual=mean' -> {'candidates': '16', 'virtual': 'mean'}."""
    options: dict[str, str] = {}
    for item in text.split(","):
        key, sep, value = item.strip().partition("=")
        if not sep or not key or not value:
            raise PlanningError(f"planning option {item.strip()!r} is not KEY=VALUE")
        if key in options:
            raise PlanningError(f"planning option {key!r} given twice")
        options[key] = value
    return options
