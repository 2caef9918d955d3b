"""A bounded first look at an MCAP file, before any reader decompresses it: every record's
length against what the file still holds, every chunk's declared size against a cap (then
decompressed to at most that), every message's size against the bus cap, and the sum of
them all. A crafted file (a 33 KB one once decompressed to a 1 GiB message) is refused
here, naming the file and the message, with a few megabytes read at a time.

The MCAP layout read here (mcap.dev/spec): the magic, then records `opcode u8, length u64
LE, content`; a Chunk is `start u64, end u64, uncompressed size u64, crc u32, compression
string, records (u64 length + bytes)`; a Message is `channel u16, sequence u32, log time
u64, publish time u64, data`; a Channel is `id u16, schema u16, topic string, ...`.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass, field
from pathlib import Path

MAGIC = b"\x89MCAP0\r\n"
CHANNEL, MESSAGE, CHUNK, FOOTER = 0x04, 0x05, 0x06, 0x02
MAX_CHUNK = 16 << 20  # a chunk's decompressed size (the recorder writes 256 KiB ones)
MAX_TOTAL = 128 << 20  # every message's bytes together (a long 3-agent run: a few MB)


class ScanError(ValueError):
    """The file cannot be replayed safely; the message names it and why."""


@dataclass
class Scan:
    messages: int = 0
    total_bytes: int = 0
    topics: dict[int, str] = field(default_factory=dict)  # channel id -> topic


def _string(buf: bytes, at: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, at)
    if at + 4 + n > len(buf):
        raise ValueError("a string runs past its record")
    return buf[at + 4:at + 4 + n].decode("utf-8", "replace"), at + 4 + n


def scan(path: Path, max_message: int, max_chunk: int = MAX_CHUNK,
         max_total: int = MAX_TOTAL) -> Scan:
    """Check `path` as above; ScanError naming the file (and the message) otherwise."""
    path = Path(path)
    out = Scan()
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            if f.read(8) != MAGIC:
                raise ScanError(f"{path}: not an MCAP file (no magic at the start)")
            _records(f, size, 8, path, out, max_message, max_chunk, max_total, top=True)
    except OSError as e:
        raise ScanError(f"{path}: cannot read it ({e})") from None
    except (struct.error, ValueError) as e:
        if isinstance(e, ScanError):
            raise
        raise ScanError(f"{path}: a malformed record ({e})") from None
    return out


def _records(f, end: int, at: int, path: Path, out: Scan, max_message: int,
             max_chunk: int, max_total: int, top: bool) -> None:
    """Walk the records of `f` from byte `at` up to `end` (the file, or one chunk)."""
    where = "the file" if top else "its chunk"
    footer = closed = False
    while at < end:
        if top and footer and end - at == 8:  # the closing magic
            closed = f.read(8) == MAGIC
            break
        head = f.read(9)
        if len(head) < 9:
            raise ScanError(f"{path}: truncated at byte {at} (a record header is cut off)")
        opcode, length = struct.unpack("<BQ", head)
        at += 9
        if length > end - at:
            raise ScanError(f"{path}: truncated or forged: a record at byte {at - 9} claims "
                            f"{length} bytes, {where} has {end - at} left")
        if opcode == FOOTER:
            footer = True
        if opcode in (CHANNEL, MESSAGE) or (opcode == CHUNK and top):
            if length > max_chunk:
                raise ScanError(f"{path}: a record at byte {at - 9} is {length} bytes, over "
                                f"the {max_chunk}-byte limit of a chunk")
            body = f.read(length)
            if opcode == CHANNEL:
                (cid,) = struct.unpack_from("<H", body, 0)
                out.topics[cid], _ = _string(body, 4)
            elif opcode == MESSAGE:
                _message(body, path, out, max_message, max_total)
            else:
                _chunk(body, path, out, max_message, max_chunk, max_total)
        else:
            f.seek(length, io.SEEK_CUR)
        at += length
    if top and not closed:
        raise ScanError(f"{path}: ends without the MCAP footer and magic (truncated?)")


def _message(body: bytes, path: Path, out: Scan, max_message: int, max_total: int) -> None:
    (cid,) = struct.unpack_from("<H", body, 0)
    n = len(body) - 22
    out.messages += 1
    out.total_bytes += max(n, 0)
    topic = out.topics.get(cid, "?")
    if n > max_message:
        raise ScanError(f"{path}: message {out.messages} (channel {cid}, {topic!r}) is {n} "
                        f"bytes, over the bus cap of {max_message}")
    if out.total_bytes > max_total:
        raise ScanError(f"{path}: its messages hold over {max_total} bytes in all (at message "
                        f"{out.messages}, {topic!r}); replay reads a recording whole first")


def _chunk(body: bytes, path: Path, out: Scan, max_message: int, max_chunk: int,
           max_total: int) -> None:
    _start, _end, declared, _crc = struct.unpack_from("<QQQI", body, 0)
    compression, at = _string(body, 28)
    (n,) = struct.unpack_from("<Q", body, at)
    data = body[at + 8:at + 8 + n]
    if len(data) != n:
        raise ScanError(f"{path}: a chunk's records run past the chunk")
    if declared > max_chunk:
        raise ScanError(f"{path}: a chunk declares {declared} bytes decompressed, over the "
                        f"{max_chunk}-byte limit (a size bomb?)")
    if compression == "zstd":
        import zstandard

        try:  # never more than it declared, plus one byte to tell
            data = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data)).read(
                declared + 1)
        except zstandard.ZstdError as e:
            raise ScanError(f"{path}: not a readable MCAP recording (a chunk is not "
                            f"valid zstd: {e})") from None
    elif compression != "":
        raise ScanError(f"{path}: chunk compression {compression!r} is not supported "
                        "(zstd or none)")
    if len(data) != declared:
        got = "more" if len(data) > declared else str(len(data))
        raise ScanError(f"{path}: a chunk decompresses to {got} bytes, not the {declared} "
                        "it declares")
    _records(io.BytesIO(data), len(data), 0, path, out, max_message, max_chunk, max_total,
             top=False)
