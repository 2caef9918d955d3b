"""IntentMAIPP checkpoints: a directory with `model.safetensors` and `config.json`, validated
as strictly as the diffusion ones (agent_node/policy/checkpoint.py, whose helpers we use).

config.json:
    schema_version   1
    kind             "intentmaipp" (a diffusion checkpoint has no kind; each loader refuses
                     the other's)
    pointer          PointerConfig.to_dict()
    weights_sha256   sha256 of model.safetensors; its first 12 hex digits are the version
    planning         PlanningConfig: candidates = sampled paths (8), virtual, and
                     execute_waypoints = hops executed a decision (1)
    training, evaluation   free-form records (episodes, decisions, wall time, scale, ...)
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from belief_service.core import atomic

from .checkpoint import (
    CONFIG_FILE,
    MAX_PARAMETERS,
    SCHEMA_VERSION,
    VERSION_CHARS,
    WEIGHTS_FILE,
    CheckpointError,
    _check_tensors,
    _header_shapes,
    read_config,
)
from .planning import PlanningConfig, PlanningError
from .pointer import PointerConfig, PointerNet

KIND = "intentmaipp"
# The paper's planning: 8 sampled paths, value-0 virtual measurements, one hop executed.
PLANNING = PlanningConfig(candidates=8, virtual="zero", execute_waypoints=1)


def check_planning(planning: PlanningConfig, cfg: PointerConfig) -> None:
    if planning.execute_waypoints > cfg.hops:
        raise PlanningError(f"planning execute_waypoints={planning.execute_waypoints} exceeds "
                            f"the {cfg.hops} hops of a sampled path")
    if planning.steps is not None:
        raise PlanningError("planning steps: intentmaipp has no denoising steps")
    if planning.kernels != "conv":
        raise PlanningError("planning kernels: intentmaipp has no U-Net")


@dataclass
class LoadedPointer:
    config: PointerConfig
    net: PointerNet
    version: str
    meta: dict[str, Any]
    planning: PlanningConfig = PLANNING
    path: Path | None = field(default=None)


def save_pointer(directory: str | os.PathLike, net: PointerNet, *,
                 training: dict | None = None, evaluation: dict | None = None,
                 planning: PlanningConfig = PLANNING) -> str:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    check_planning(planning, net.cfg)
    tensors = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    weights = directory / WEIGHTS_FILE
    atomic.write(weights, lambda p: save_file(tensors, p, metadata={"format": "pt"}))
    sha = atomic.file_sha256(weights)
    meta = {"schema_version": SCHEMA_VERSION, "kind": KIND, "pointer": net.cfg.to_dict(),
            "planning": planning.to_dict(), "training": dict(training or {}),
            "evaluation": dict(evaluation or {}), "weights_sha256": sha}
    text = json.dumps(meta, indent=2, sort_keys=True) + "\n"
    atomic.write_text(directory / CONFIG_FILE, text)
    return sha[:VERSION_CHARS]


def _read_meta(directory: Path) -> dict[str, Any]:
    meta = read_config(directory)
    if meta.get("kind") != KIND:
        raise CheckpointError(f"{directory} is not an intentmaipp checkpoint (kind "
                              f"{meta.get('kind')!r}; a diffusion checkpoint has none)")
    for key in ("pointer", "weights_sha256"):
        if key not in meta:
            raise CheckpointError(f"{directory / CONFIG_FILE} lacks {key!r}")
    return meta


def load_pointer(directory: str | os.PathLike, device: str | torch.device = "cpu"
                 ) -> LoadedPointer:
    """Rebuild the network from config.json and fill it from model.safetensors (eval mode);
    CheckpointError says what is wrong (files, JSON, kind, sizes, shapes, sha256)."""
    directory = Path(directory)
    meta = _read_meta(directory)
    try:
        if not isinstance(meta["pointer"], dict):
            raise ValueError("not an object")
        cfg = PointerConfig.from_dict(meta["pointer"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"bad pointer config in {directory / CONFIG_FILE}: {e}") from e
    with torch.device("meta"):
        expected = {k: v.shape for k, v in PointerNet(cfg).state_dict().items()}
    n = sum(math.prod(s) for s in expected.values())
    if n > MAX_PARAMETERS:
        raise CheckpointError(f"the config asks for {n} parameters, over the cap of "
                              f"{MAX_PARAMETERS}")
    _check_tensors(_header_shapes(directory / WEIGHTS_FILE), expected)
    sha = atomic.file_sha256(directory / WEIGHTS_FILE)
    if sha != meta["weights_sha256"]:
        raise CheckpointError(f"sha256 mismatch for {directory / WEIGHTS_FILE}: config.json "
                              f"says {meta['weights_sha256']}, the file hashes to {sha}")
    try:
        planning = PlanningConfig.from_dict(meta.get("planning", PLANNING.to_dict()))
        check_planning(planning, cfg)
    except PlanningError as e:
        raise CheckpointError(f"bad planning settings in {directory / CONFIG_FILE}: {e}") from e
    try:
        found = load_file(directory / WEIGHTS_FILE, device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"cannot read {directory / WEIGHTS_FILE}: {e}") from e
    net = PointerNet(cfg)
    net.load_state_dict(found, strict=True)
    net.to(device).eval()
    return LoadedPointer(cfg, net, sha[:VERSION_CHARS], meta, planning, directory)
