"""How a checkpoint plans: the `planning` block of its config.json.

A decision samples `candidates` paths from the network, scores each by the predicted
covariance trace after virtual measurements at its waypoints (on top of the peers' planned
waypoints), walks the best one's first `execute_waypoints` waypoints and publishes an intent.
Each field of PlanningConfig is documented on its line below. What needs more than a line:

- Samplers: "ddpm" runs all of the checkpoint's `denoise_steps`; "ddim" runs `steps` of
  them (None: all) with noise scale `eta` (0: the deterministic chain); "direct" is the
  one-step student's (a checkpoint whose denoiser predicts x0, `aid train distill --target
  chain`): one network call for all candidates (agent_node/policy/samplers.py).
- Warm starts (SDEdit-style): `warm_candidates` W of the candidates start from the previous
  decision's plan, its rest shifted by the executed waypoints and extended straight, noised
  to chain step `warm_level` and denoised from there; all start from noise at an episode's
  first decision or when the agent is not where that plan left it.
- Kernels: on CPU "conv" runs torch's convolutions, "gemm" the same weights as one GEMM a
  convolution (agent_node/policy/unet_gemm.py; equal to float32 rounding, so traces agree
  statistically, not bit for bit); a GPU runs the convolutions either way.
- Ablations: `intent` "path" publishes the chosen path's Gaussian instead of all sampled
  waypoints'; `peer_intents` "ignored" gives the network zeros where the peers' fused intent
  goes; `peer_plans` "ignored" scores without the peers' planned waypoints; `blind` hides
  one more input from the network: "mean" or "std" sets the nodes' GP mean or standard
  deviation to its average over the nodes, "budget" the remaining budget to half the
  scenario's, "position" the agent's position to the map's centre (the nodes' positions
  relative to it stay), "previous" gives frame t where frame t-1 goes.
- Search beside the network: `random_candidates` R scores R heading random walks (`shoot`'s
  cold draws, from the planner's own seeded stream) beside the network's; `refine` R runs R
  rounds of the cross-entropy method (`shoot`'s) after the network's draw, each drawing
  `candidates` walks around the `elite` best paths so far.
- Beyond the budget: a plan's last waypoints may lie past what the agent can still walk.
  The engine hands its peers the plan's unwalked waypoints, which they score on as
  measurements to come; `beyond_budget` "cut" hands back only the reachable prefix (the
  first waypoint always), so no peer leaves an area to an agent that cannot reach it.
- Stride: "free" walks the network's steps as drawn (the paper's), clipped to the map;
  "spacing" keeps each step's heading and sets its length to the measurement spacing,
  reflected at the map's edges as `shoot`'s walks are: the network picks where to go, and
  no candidate wastes waypoints on short steps (10% of the drawn steps are under half the
  spacing).

A checkpoint without the block plans as the paper does (DEFAULT: 5 candidates, value 0,
DDPM), so `diffusion` and `diffusion-ft` keep their traces. A spec overrides any field,
`NAME[:DIR]@key=value[,key=value...]`, e.g. `diffusion-ft@candidates=16,virtual=mean`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from agent_node.core.planner import BEYOND_BUDGET

VIRTUAL_MODES = ("zero", "mean")
SAMPLERS = ("ddpm", "ddim", "direct")
KERNELS = ("conv", "gemm")
INTENTS = ("samples", "path")
PEER_INTENTS = ("fused", "ignored")
PEER_PLANS = ("scored", "ignored")
STRIDES = ("free", "spacing")
PRECISIONS = ("double", "single")  # belief_service.core.metric.PRECISIONS
BLIND = ("none", "mean", "std", "budget", "position", "previous")
BELIEFS_SEEN = ("own", "peers")


class PlanningError(ValueError):
    """Invalid planning settings; str(error) names the field and why."""


@dataclass(frozen=True)
class PlanningConfig:
    candidates: int = 5  # paths the network samples a decision
    virtual: str = "zero"  # virtual measurement values: "zero" (the paper's code) or "mean"
    execute_waypoints: int = 2  # waypoints of the best path walked before the next decision
    sampler: str = "ddpm"  # "ddpm", "ddim" or "direct" (the one-step student's)
    steps: int | None = None  # denoising steps; None: all of the checkpoint's
    eta: float = 0.0  # DDIM's noise scale (0 deterministic, 1 the DDPM posterior's); ddim only
    warm_candidates: int = 0  # candidates started from the previous plan; ddim and direct
    warm_level: int = 10  # the chain step (noise level k) at which they enter
    kernels: str = "conv"  # the U-Net's CPU implementation: "conv" or "gemm"
    intent: str = "samples"  # the Gaussian published: of all C x T sampled waypoints, or the path's
    peer_intents: str = "fused"  # the peers' fused intent as a node feature, or "ignored" (zeros)
    peer_plans: str = "scored"  # score on the peers' planned waypoints, or "ignored"
    random_candidates: int = 0  # heading random walks (`shoot`'s) scored beside the network's
    hold: int = 0  # decisions in a row that may walk on along the last plan (docs/SCORING.md)
    refine: int = 0  # cross-entropy rounds of `candidates` walks after the network's draw
    elite: int = 8  # paths a refine round is centred on
    stride: str = "free"  # the sampled steps as drawn, or "spacing": each rescaled to it
    precision: str = "double"  # scoring's cross-covariances in float64, or "single" (float32)
    keep_plan: int = 0  # walks keeping the last plan's rest (the first all of it), as shoot's warm
    blind: str = "none"  # an input hidden from the network (an ablation; see above)
    belief_seen: str = "own"  # the network's std: the agent's belief's, or "peers": after
    # measuring the peers' planned waypoints (virtual values, as the scoring conditions)
    beyond_budget: str = "kept"  # the plan's waypoints past the remaining budget: "kept" (the
    # paper's), or "cut" from the plan handed back, so peers never score them as to come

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
                              ("peer_plans", PEER_PLANS), ("stride", STRIDES),
                              ("precision", PRECISIONS), ("blind", BLIND),
                              ("belief_seen", BELIEFS_SEEN), ("beyond_budget", BEYOND_BUDGET)):
            if getattr(self, name) not in allowed:
                raise PlanningError(f"planning {name} must be one of {', '.join(allowed)}, "
                                    f"got {getattr(self, name)!r}")
        positive_int("elite", self.elite)
        for name in ("warm_candidates", "warm_level", "random_candidates", "hold", "refine",
                     "keep_plan"):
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
        if self.precision == "single" and self.virtual != "mean":
            raise PlanningError("planning precision=single needs virtual=mean (with values "
                                "0 the float32 error flips the interest test)")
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
               "refine": int, "elite": int, "stride": str, "precision": str,
               "keep_plan": int, "blind": str, "belief_seen": str, "beyond_budget": str}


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
