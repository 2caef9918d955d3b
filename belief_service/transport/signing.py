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

Why libsodium (PyNaCl) and not `cryptography`'s OpenSSL: every peer and the monitor check
every batch, so at N agents a decision costs N checks; libsodium's check takes 52 us
against OpenSSL's 124 us on the project's machine (docs/SCALE.md). Ed25519 is
deterministic, so the keys, signatures and recordings are the same bytes either way.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
from nacl.exceptions import BadSignatureError
from nacl.signing import SigningKey, VerifyKey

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
    def __init__(self, key: SigningKey | None = None):
        self.key = key or SigningKey.generate()

    @property
    def public_hex(self) -> str:
        return bytes(self.key.verify_key).hex()

    def sign(self, episode: str, agent: int, points, values, before: int = 0) -> bytes:
        """The receipt of an answer: `before` (the agent's points answered before these),
        then the signature."""
        return COUNT.pack(before) + self.key.sign(
            signed_bytes(episode, agent, before, points, values)).signature

    def save(self, path: Path) -> Path:
        """The private half (its 32-byte seed), to a file only its owner may read (created
        so)."""
        raw = bytes(self.key)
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
            if len(raw) != 32:
                raise ValueError(f"{len(raw)} bytes, not a 32-byte Ed25519 seed")
            return cls(SigningKey(raw))
        except OSError as e:
            raise ValueError(f"cannot read the signing key {path}: {e}") from None
        except ValueError as e:
            raise ValueError(f"{path} is not a signing key ({e})") from None


class Verifier:
    """Checks the world's signatures with the public half (hex, from the start message)."""

    def __init__(self, public_hex: str):
        self.key = VerifyKey(bytes.fromhex(public_hex))

    def before(self, episode: str, agent: int, points, values, receipt: bytes) -> int | None:
        """The world's count of `agent`'s points before these, if `receipt` is the world's
        for exactly these (None: it is not)."""
        receipt = bytes(receipt)
        if len(receipt) != COUNT.size + 64:
            return None
        (before,) = COUNT.unpack_from(receipt)
        try:
            self.key.verify(signed_bytes(episode, agent, before, points, values),
                            receipt[COUNT.size:])
        except (BadSignatureError, ValueError, TypeError):
            return None
        return before

    def valid(self, episode: str, agent: int, points, values, receipt: bytes) -> bool:
        return self.before(episode, agent, points, values, receipt) is not None
