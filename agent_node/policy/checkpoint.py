"""Checkpoints: a directory with `model.safetensors` and `config.json`. Loading never unpickles.

config.json (schema_version 1):
    schema_version   1
    policy           PolicyConfig.to_dict(): the architecture the tensors must fit
    action_scale     normalised action = raw delta / action_scale (copy of policy's)
    denoise_steps    K (copy of policy's)
    ft_steps         how many final steps (k < ft_steps) the fine-tuned denoiser runs
    has_ft_denoiser, has_ft_encoder, has_critic   which tensor groups are present
    training, evaluation   free-form summaries (JSON objects)
    weights_sha256   sha256 of model.safetensors; its first 12 hex digits are the version
    planning         optional: how this checkpoint plans (planning.PlanningConfig); absent
                     means the paper's setting (5 candidates, value-0 virtual measurements)

Tensor names carry the module they belong to: `encoder.`, `denoiser.`, and when present
`ft_denoiser.` (the DPPO-fine-tuned copy, kept apart from the frozen `denoiser.`),
`ft_encoder.` (only if fine-tuning also changed the encoder) and `critic.`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from belief_service.core import atomic

from .config import PolicyConfig
from .critic import Critic
from .ddpm import DDPM
from .encoder import EncoderInput, ObservationEncoder
from .planning import DEFAULT as DEFAULT_PLANNING
from .planning import PlanningConfig, PlanningError, from_meta
from .unet import ConditionalUnet1D

SCHEMA_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
VERSION_CHARS = 12
# Checked before anything is read, built or hashed: a checkpoint arrives from anyone who
# can call the swap queryable. Ours are 2-4 MB; the reference-size model is ~20 MB.
MAX_CONFIG_BYTES = 1 << 20
MAX_WEIGHTS_BYTES = 512 << 20
MAX_PARAMETERS = 50_000_000


class CheckpointError(Exception):
    """A checkpoint that cannot be loaded; str(error) says why, for a human."""


@dataclass
class LoadedPolicy:
    config: PolicyConfig
    encoder: ObservationEncoder
    denoiser: ConditionalUnet1D
    ft_denoiser: ConditionalUnet1D | None
    version: str
    meta: dict[str, Any]
    ft_encoder: ObservationEncoder | None = None
    critic: Critic | None = None
    path: Path | None = None
    planning: PlanningConfig = DEFAULT_PLANNING
    ddpm: DDPM = field(init=False)

    def __post_init__(self) -> None:
        device = next(self.denoiser.parameters()).device
        self.ddpm = DDPM.from_config(self.config, device)

    @torch.no_grad()
    def sample_deltas(
        self,
        obs: EncoderInput | Mapping[str, Tensor],
        n_samples: int,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Raw action deltas (B, n_samples, T, 2) in world units. A fine-tuned checkpoint
        runs its last ft_steps steps with the fine-tuned denoiser."""
        cond = self.encoder(obs)
        ft_cond = self.ft_encoder(obs) if self.ft_encoder is not None else None
        out = self.ddpm.sample(
            self.denoiser, cond, n_samples, generator=generator,
            ft_model=self.ft_denoiser, ft_cond=ft_cond,
        )
        return out.x0 * self.config.action_scale


def _prefixed(prefix: str, module: nn.Module) -> dict[str, Tensor]:
    return {f"{prefix}.{k}": v.detach().to("cpu").contiguous() for k, v in
            module.state_dict().items()}


def save_checkpoint(
    directory: str | os.PathLike,
    *,
    encoder: ObservationEncoder,
    denoiser: ConditionalUnet1D,
    config: PolicyConfig,
    ft_denoiser: ConditionalUnet1D | None = None,
    ft_encoder: ObservationEncoder | None = None,
    critic: Critic | None = None,
    training: dict[str, Any] | None = None,
    evaluation: dict[str, Any] | None = None,
    planning: PlanningConfig | None = None,
) -> str:
    """Write the checkpoint directory (created if needed); returns the version string."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    groups = {"encoder": encoder, "denoiser": denoiser, "ft_denoiser": ft_denoiser,
              "ft_encoder": ft_encoder, "critic": critic}
    tensors: dict[str, Tensor] = {}
    for prefix, module in groups.items():
        if module is not None:
            tensors.update(_prefixed(prefix, module))

    weights = directory / WEIGHTS_FILE
    atomic.write(weights, lambda p: save_file(tensors, p, metadata={"format": "pt"}))
    sha = atomic.file_sha256(weights)
    meta = {
        "schema_version": SCHEMA_VERSION,
        "policy": config.to_dict(),
        "action_scale": config.action_scale,
        "denoise_steps": config.denoise_steps,
        "ft_steps": config.ft_steps,
        "has_ft_denoiser": ft_denoiser is not None,
        "has_ft_encoder": ft_encoder is not None,
        "has_critic": critic is not None,
        "training": dict(training or {}),
        "evaluation": dict(evaluation or {}),
        "weights_sha256": sha,
    }
    if planning is not None:  # no block: the paper's setting, as before the block existed
        planning.check_policy(config.horizon, config.denoise_steps, config.prediction)
        meta["planning"] = planning.to_dict()
    text = json.dumps(meta, indent=2, sort_keys=True) + "\n"
    atomic.write(directory / CONFIG_FILE, lambda p: Path(p).write_text(text))
    return sha[:VERSION_CHARS]


def read_config(directory: Path, required: tuple[str, ...] = ()) -> dict[str, Any]:
    """A checkpoint directory's config.json, checked before anything is built from it: the
    files exist and are within their caps, the JSON is an object of this schema version and
    has the `required` keys. Shared by every kind of checkpoint (the pointer's too)."""
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint directory {directory} does not exist")
    for name, cap in ((CONFIG_FILE, MAX_CONFIG_BYTES), (WEIGHTS_FILE, MAX_WEIGHTS_BYTES)):
        if not (directory / name).is_file():
            raise CheckpointError(f"checkpoint {directory} has no {name}")
        size = (directory / name).stat().st_size
        if size > cap:
            raise CheckpointError(f"{directory / name} is {size} bytes, over the cap of {cap}")
    try:
        meta = json.loads((directory / CONFIG_FILE).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{directory / CONFIG_FILE} is not valid JSON: {e}") from e
    if not isinstance(meta, dict):
        raise CheckpointError(f"{directory / CONFIG_FILE} must hold a JSON object")
    version = meta.get("schema_version")
    if version != SCHEMA_VERSION:
        raise CheckpointError(
            f"unknown checkpoint schema_version {version!r} (this code reads {SCHEMA_VERSION})"
        )
    for key in required:
        if key not in meta:
            raise CheckpointError(f"{directory / CONFIG_FILE} lacks {key!r}")
    return meta


def _read_meta(directory: Path) -> dict[str, Any]:
    return read_config(directory, ("policy", "weights_sha256", "has_ft_denoiser"))


def _check_tensors(found: dict[str, torch.Size], expected: dict[str, torch.Size]) -> None:
    """Same names, same shapes; report the first offender so the mismatch is findable."""
    missing = [k for k in expected if k not in found]
    if missing:
        raise CheckpointError(
            f"checkpoint lacks {len(missing)} tensor(s) the config needs, first: {missing[0]}"
        )
    unexpected = sorted(k for k in found if k not in expected)
    if unexpected:
        raise CheckpointError(
            f"checkpoint has {len(unexpected)} tensor(s) the config does not know, "
            f"first: {unexpected[0]}"
        )
    for name, want in expected.items():
        got = found[name]
        if got != want:
            raise CheckpointError(
                f"tensor {name} has shape {tuple(got)} in the weights but the config "
                f"expects {tuple(want)}"
            )


def _modules(cfg: PolicyConfig, meta: dict[str, Any]) -> dict[str, nn.Module]:
    modules: dict[str, nn.Module] = {
        "encoder": ObservationEncoder(cfg),
        "denoiser": ConditionalUnet1D.from_config(cfg),
    }
    if meta.get("has_ft_denoiser"):
        modules["ft_denoiser"] = ConditionalUnet1D.from_config(cfg)
    if meta.get("has_ft_encoder"):
        modules["ft_encoder"] = ObservationEncoder(cfg)
    if meta.get("has_critic"):
        modules["critic"] = Critic(cfg)
    return modules


def _expected_shapes(cfg: PolicyConfig, meta: dict[str, Any]) -> dict[str, torch.Size]:
    """Every tensor's shape, from modules built on the meta device: no memory, no init,
    so a config asking for a huge layer costs nothing before it is refused."""
    with torch.device("meta"):
        modules = _modules(cfg, meta)
    shapes = {f"{prefix}.{k}": v.shape for prefix, module in modules.items()
              for k, v in module.state_dict().items()}
    n = sum(math.prod(s) for s in shapes.values())
    if n > MAX_PARAMETERS:
        raise CheckpointError(f"the config asks for {n} parameters, over the cap of "
                              f"{MAX_PARAMETERS}")
    return shapes


def _header_shapes(path: Path) -> dict[str, torch.Size]:
    """Tensor names and shapes from the safetensors header, without reading the data."""
    try:
        with safe_open(path, framework="pt") as f:
            return {k: torch.Size(f.get_slice(k).get_shape()) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"cannot read {path}: {e}") from e


def load_checkpoint(
    directory: str | os.PathLike, device: str | torch.device = "cpu"
) -> LoadedPolicy:
    """Rebuild the modules from config.json and fill them from model.safetensors (eval mode).

    Raises CheckpointError for a missing directory or file, bad JSON, an unknown schema,
    weights whose sha256 differs from config.json, and tensors that do not fit the config.
    """
    directory = Path(directory)
    meta = _read_meta(directory)  # file sizes first
    if not isinstance(meta["policy"], dict):
        raise CheckpointError(f"bad policy config in {directory / CONFIG_FILE}: not an object")
    try:
        cfg = PolicyConfig.from_dict(meta["policy"])  # every size bounded
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"bad policy config in {directory / CONFIG_FILE}: {e}") from e
    for key in ("action_scale", "denoise_steps", "ft_steps"):
        if key in meta and meta[key] != getattr(cfg, key):
            raise CheckpointError(
                f"config.json disagrees with itself: {key}={meta[key]!r} but "
                f"policy.{key}={getattr(cfg, key)!r}"
            )
    # Shapes from the header against the config, before the weights are hashed or read.
    _check_tensors(_header_shapes(directory / WEIGHTS_FILE), _expected_shapes(cfg, meta))
    sha = atomic.file_sha256(directory / WEIGHTS_FILE)
    if sha != meta["weights_sha256"]:
        raise CheckpointError(
            f"sha256 mismatch for {directory / WEIGHTS_FILE}: config.json says "
            f"{meta['weights_sha256']}, the file hashes to {sha} (weights changed or corrupt)"
        )
    try:
        planning = from_meta(meta)
        planning.check_policy(cfg.horizon, cfg.denoise_steps, cfg.prediction)
    except PlanningError as e:
        raise CheckpointError(f"bad planning settings in {directory / CONFIG_FILE}: {e}") from e
    try:
        found = load_file(directory / WEIGHTS_FILE, device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"cannot read {directory / WEIGHTS_FILE}: {e}") from e
    modules = _modules(cfg, meta)
    expected = {f"{prefix}.{k}": v.shape for prefix, module in modules.items()
                for k, v in module.state_dict().items()}
    _check_tensors({k: v.shape for k, v in found.items()}, expected)
    for prefix, module in modules.items():
        sd = {k[len(prefix) + 1:]: v for k, v in found.items() if k.startswith(prefix + ".")}
        module.load_state_dict(sd, strict=True)
        module.to(device).eval()

    return LoadedPolicy(
        config=cfg,
        encoder=modules["encoder"],
        denoiser=modules["denoiser"],
        ft_denoiser=modules.get("ft_denoiser"),
        ft_encoder=modules.get("ft_encoder"),
        critic=modules.get("critic"),
        version=sha[:VERSION_CHARS],
        meta=meta,
        path=directory,
        planning=planning,
    )
