"""Atomic file writes: write a temporary file beside the target, then rename it over the
target, so that a reader or a crash sees the old file or the new one, never half of one.
And the content hash that says a file is the one a record or a config names."""

from __future__ import annotations

import hashlib
import os
import uuid
from collections.abc import Callable
from pathlib import Path


def write(path: Path, fill: Callable[[Path], object]) -> None:
    """`fill(tmp)` writes the content to the path it is given (torch.save and safetensors
    take a path). The temporary name starts with a dot and ends in `.tmp`, so that a glob
    for the real files (`*.msg`, `shard_*.npz`) never matches one a crash left behind."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")
    try:
        fill(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path: Path, data: bytes) -> None:
    write(path, lambda tmp: tmp.write_bytes(data))


def write_text(path: Path, text: str) -> None:
    write(path, lambda tmp: tmp.write_text(text))


def file_sha256(path: Path) -> str:
    """The sha256 of a file's bytes, read a megabyte at a time."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
