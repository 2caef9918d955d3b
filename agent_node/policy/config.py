"""Architecture and diffusion settings of the AID policy, stored in every checkpoint.

One flat dataclass so that `config.json` is readable and a checkpoint rebuilds its
modules from it alone. Presets:

- `PolicyConfig.reference()`: the sizes of the authors' implementation (docs/DESIGN.md,
  "Networks (reference sizes)").
- `PolicyConfig.cpu()`: the variant we train and run on a 2-core CPU (see its docstring).
- `PolicyConfig.tiny()`: a few thousand parameters, for tests.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

ATTENTION_MODES = ("full", "neighbors")
PREDICTIONS = ("eps", "x0")
# Upper bounds of every size, far above any model we train: a config.json comes from disk
# or a swap request, and must not be able to ask for a layer that exhausts memory.
LIMITS = {"node_features": 64, "pos_enc_dim": 1024, "agent_features": 64, "embed_dim": 2048,
          "n_heads": 64, "n_layers": 32, "ff_dim": 16384, "frames": 16, "horizon": 256,
          "action_dim": 16, "kernel_size": 31, "n_groups": 512, "step_embed_dim": 4096,
          "denoise_steps": 1000, "ft_steps": 1000, "critic_hidden": 16384}
MAX_CHANNELS, MAX_LEVELS = 4096, 8


@dataclass(frozen=True)
class PolicyConfig:
    """The policy's sizes and diffusion settings, one line a field.

    Units: actions enter the model as raw_delta / action_scale, so a 0.1-long step has norm
    ~1 and the x0 clamp [-clip_sample, clip_sample] and unit-variance noise fit the data;
    any std floor given in raw units (DPPO's 0.1) must be divided by action_scale too.
    Prediction "x0" is a one-step student (`aid train distill --target chain`), which only
    the planning sampler "direct" runs: from pure noise, x0 = (x - sqrt(1-abar) eps) /
    sqrt(abar) divides by sqrt(abar_{K-1}) ~ 2e-3, so an eps head cannot give it in one call.
    """

    # observation encoder (docs/DESIGN.md "Roadmap, observation, intent")
    node_features: int = 5  # per node: rel. x, rel. y, GP mean, GP std, fused intent
    pos_enc_dim: int = 32  # Laplacian eigenvectors per node
    agent_features: int = 4  # x, y, remaining budget, mu_th
    embed_dim: int = 64  # width of the encoder's embeddings (the condition is frames x this)
    n_heads: int = 8  # attention heads per encoder layer
    n_layers: int = 3  # transformer layers of the graph encoder
    ff_dim: int = 512  # hidden width of each layer's feed-forward block
    attention: str = "full"  # "full" | "neighbors" (each node attends to its kNN + itself)
    frames: int = 2  # observations t-1 and t, one shared encoder
    # denoiser (conditional 1-D U-Net over the action sequence)
    horizon: int = 8  # waypoints T of a sampled path
    action_dim: int = 2  # A: a waypoint's (dx, dy)
    unet_channels: tuple[int, ...] = (64, 128)  # channels per U-Net level, deepest last
    kernel_size: int = 5  # the U-Net's 1-D convolution width (odd)
    n_groups: int = 8  # GroupNorm groups (divides every channel count)
    step_embed_dim: int = 64  # sinusoidal embedding of the step index k (even)
    # diffusion
    denoise_steps: int = 20  # K, the steps of the noise schedule (cosine)
    ft_steps: int = 10  # the last ft_steps denoising steps are fine-tuned by DPPO
    action_scale: float = 0.1  # raw delta / action_scale is what the model sees (see Units)
    clip_sample: float = 1.0  # x0 predictions and actions are clamped to +-clip_sample
    prediction: str = "eps"  # the denoiser's output: "eps" (the noise) or "x0" (the action)
    # critic: its own encoder, then a three-layer MLP to one value
    critic_hidden: int = 256  # hidden width of the critic's MLP

    def __post_init__(self) -> None:
        # JSON gives lists; keep the dataclass hashable and comparable.
        object.__setattr__(self, "unet_channels", tuple(int(c) for c in self.unet_channels))
        self.validate()

    # ------------------------------------------------------------------ derived sizes
    @property
    def cond_dim(self) -> int:
        """Size of the condition the encoder hands the denoiser: one embedding a frame."""
        return self.frames * self.embed_dim

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(f"invalid PolicyConfig: {msg}")

        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("int",):
                need(isinstance(v, int) and not isinstance(v, bool) and v > 0,
                     f"{f.name} must be a positive int, got {v!r}")
                need(v <= LIMITS.get(f.name, v), f"{f.name} {v} is over its limit "
                     f"{LIMITS.get(f.name)}")
            elif f.type in ("float",):
                need(isinstance(v, (int, float)) and not isinstance(v, bool)
                     and math.isfinite(v), f"{f.name} must be a finite number, got {v!r}")
        need(self.attention in ATTENTION_MODES,
             f"attention must be one of {ATTENTION_MODES}, got {self.attention!r}")
        need(self.prediction in PREDICTIONS,
             f"prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
        need(self.embed_dim % self.n_heads == 0,
             f"embed_dim {self.embed_dim} not divisible by n_heads {self.n_heads}")
        need(1 <= len(self.unet_channels) <= MAX_LEVELS
             and all(0 < c <= MAX_CHANNELS for c in self.unet_channels),
             f"unet_channels must be 1-{MAX_LEVELS} sizes in 1-{MAX_CHANNELS}, "
             f"got {self.unet_channels}")
        need(all(c % self.n_groups == 0 for c in self.unet_channels),
             f"every unet channel must be divisible by n_groups {self.n_groups}, "
             f"got {self.unet_channels}")
        need(self.kernel_size % 2 == 1, f"kernel_size must be odd, got {self.kernel_size}")
        need(self.step_embed_dim % 2 == 0,
             f"step_embed_dim must be even (sin/cos halves), got {self.step_embed_dim}")
        levels = len(self.unet_channels) - 1
        need(self.horizon % (2**levels) == 0,
             f"horizon {self.horizon} not divisible by 2**{levels} "
             f"(U-Net with {len(self.unet_channels)} levels)")
        need(1 <= self.ft_steps <= self.denoise_steps,
             f"ft_steps must be in [1, denoise_steps={self.denoise_steps}], got {self.ft_steps}")
        need(self.action_scale > 0, f"action_scale must be > 0, got {self.action_scale}")
        need(self.clip_sample > 0, f"clip_sample must be > 0, got {self.clip_sample}")

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["unet_channels"] = list(self.unet_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        """Inverse of `to_dict`; unknown keys are an error (a typo must not pass silently)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"invalid PolicyConfig: unknown keys {unknown}")
        return cls(**d)

    def replace(self, **changes: Any) -> PolicyConfig:
        return replace(self, **changes)

    # ------------------------------------------------------------------ presets
    @classmethod
    def reference(cls) -> PolicyConfig:
        """The authors' sizes: d=64, 3 layers x 8 heads, FF 512, full attention,
        U-Net (64, 128), 20 DDPM steps of which the last 10 are fine-tuned."""
        return cls()

    @classmethod
    def cpu(cls) -> PolicyConfig:
        """CPU-sized variant used for training and running on a 2-core machine.

        Why these numbers: per decision the encoder runs on 2 frames x 201 nodes and the
        U-Net 20 times on 5 candidates; per training step the encoder runs on 2 x 512
        graphs, where the reference's feed-forward (201 x 64 x 512, twice a layer, 3
        layers) and its dense attention dominate.
        - embed 64 is kept: the condition stays 128-d as in the paper.
        - 2 layers x 4 heads, FF 128 cut the encoder's work ~4x; neighbour attention
          (each node sees its k=20 roadmap neighbours and itself) puts the graph's edges
          into the attention itself, which a shallower stack needs more than the reference.
        - U-Net (32, 64) has ~4x fewer multiply-adds a step than (64, 128); the target
          (8 two-dimensional deltas) is small, so capacity is not the limit. At batch 5 the
          convolutions are dispatch-bound, so the gain in latency is smaller (~1.5x).
        - step embedding 32 matches the narrower U-Net.
        Measured with one thread on the shared 2-core dev box (`python -m
        agent_node.policy.bench`): a decision ~52-85 ms vs ~83-135 ms for the reference,
        a 512-sample BC step ~5-8 s vs ~18-20 s.
        """
        return cls(
            n_heads=4,
            n_layers=2,
            ff_dim=128,
            attention="neighbors",
            unet_channels=(32, 64),
            step_embed_dim=32,
            critic_hidden=128,
        )

    @classmethod
    def tiny(cls) -> PolicyConfig:
        """A few thousand parameters: for tests only."""
        return cls(
            embed_dim=16,
            n_heads=2,
            n_layers=1,
            ff_dim=32,
            attention="neighbors",
            unet_channels=(8, 16),
            n_groups=4,
            step_embed_dim=8,
            denoise_steps=6,
            ft_steps=3,
            critic_hidden=16,
        )
