"""Measurements peers can check: the world signs every answer (Ed25519, a key made for one
run), the agent sends the signature with its batch, and every peer and the monitor fuse a
batch's values only when the signature holds for that episode, that agent, those points
and those values. So an agent can report only what the world told it, where it was.

The signature is a receipt: the world's count of the agent's points it answered before
these (8 bytes), then the Ed25519 signature over everything including that count. Since
measurements fall every `spacing` of path, n points measured say the walk is at least
n * spacing and less than (n + 1) * spacing long: a peer checks an agent's claimed
distance (and so its "done") against the world's count, and refuses a signed batch sent
again as a new one (its count is behind what it already fused).

The launcher makes the key pair; the world reads the private half from a 0600 file
(`--signing-key`); the public half travels in the start message (Control.world_key), which
only the launcher may put on a secured bus.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import (
    Ed25519PrivateKey,
    Ed25519PublicKey,
)

DOMAIN = b"aid measurement v2\0"  # what the signature is for, so it means nothing else
COUNT = struct.Struct("<Q")  # the receipt's head: the agent's points answered before these


def signed_bytes(episode: str, agent: int, before: int, points: np.ndarray,
                 values: np.ndarray) -> bytes:
    """The exact bytes signed: episode, agent, the count before these, then the points and
    values as little-endian float64 (what the codec carries, so the receiver rebuilds the
    same bytes)."""
    pts = np.ascontiguousarray(points, dtype="<f8").reshape(-1, 2)
    vals = np.ascontiguousarray(values, dtype="<f8").reshape(-1)
    ep = episode.encode()
    return (DOMAIN + struct.pack("<I", len(ep)) + ep
            + struct.pack("<QQQ", agent, before, len(vals)) + pts.tobytes() + vals.tobytes())


class Signer:
    def __init__(self, key: Ed25519PrivateKey | None = None):
        self.key = key or Ed25519PrivateKey.generate()

    @property
    def public_hex(self) -> str:
        return self.key.public_key().public_bytes(serialization.Encoding.Raw,
                                                  serialization.PublicFormat.Raw).hex()

    def sign(self, episode: str, agent: int, points, values, before: int = 0) -> bytes:
        """The receipt of an answer: `before` (the agent's points answered before these),
        then the signature."""
        return COUNT.pack(before) + self.key.sign(
            signed_bytes(episode, agent, before, points, values))

    def save(self, path: Path) -> Path:
        """The private half, to a file only its owner may read (created so)."""
        raw = self.key.private_bytes(serialization.Encoding.Raw,
                                     serialization.PrivateFormat.Raw,
                                     serialization.NoEncryption())
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(raw.hex() + "\n")
        os.chmod(path, 0o600)
        return Path(path)

    @classmethod
    def load(cls, path: Path) -> Signer:
        """ValueError naming the file if it is not a private key only its owner reads."""
        path = Path(path)
        try:
            if path.stat().st_mode & 0o077:
                raise ValueError(f"{path} is readable by others: chmod 600 {path}")
            raw = bytes.fromhex(path.read_text().strip())
            return cls(Ed25519PrivateKey.from_private_bytes(raw))
        except OSError as e:
            raise ValueError(f"cannot read the signing key {path}: {e}") from None
        except ValueError as e:
            raise ValueError(f"{path} is not a signing key ({e})") from None


class Verifier:
    """Checks the world's signatures with the public half (hex, from the start message)."""

    def __init__(self, public_hex: str):
        self.key = Ed25519PublicKey.from_public_bytes(bytes.fromhex(public_hex))

    def before(self, episode: str, agent: int, points, values, receipt: bytes) -> int | None:
        """The world's count of `agent`'s points before these, if `receipt` is the world's
        for exactly these (None: it is not)."""
        receipt = bytes(receipt)
        if len(receipt) != COUNT.size + 64:
            return None
        (before,) = COUNT.unpack_from(receipt)
        try:
            self.key.verify(receipt[COUNT.size:],
                            signed_bytes(episode, agent, before, points, values))
        except (InvalidSignature, ValueError, TypeError):
            return None
        return before

    def valid(self, episode: str, agent: int, points, values, receipt: bytes) -> bool:
        return self.before(episode, agent, points, values, receipt) is not None
