"""The credential of the latest local run, for `aid spy`, `aid view` and `aid swap` in a
second terminal (as `ros2 topic echo` just works on one host).

Only on this host (a tcp/127.0.0.1 or tcp/localhost endpoint) and only when no
--credentials was given: the newest run directory under ./runs (or $AID_RUNS) whose
scenario.json names that endpoint (and team, if one was given) and holds a credential of the
role asked for (`spy`, read-only; `operator` for swaps), readable by its owner alone. The
tool says which run it took. Nothing else changes: an unknown or open run gets no
credential, and a secured router still refuses anyone without one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

LOCAL = ("tcp/127.0.0.1:", "tcp/localhost:")


def runs_root() -> Path:
    return Path(os.environ.get("AID_RUNS", "runs"))


def find(connect: str, team: str | None, role: str,
         root: Path | None = None) -> tuple[Path, Path] | None:
    """(credential file, run directory) of the newest matching run, or None."""
    if not connect.startswith(LOCAL):
        return None
    port = connect.rsplit(":", 1)[-1]
    found = []
    for meta in (root or runs_root()).glob("*/scenario.json"):
        try:
            info = json.loads(meta.read_text())
            endpoint, security = info.get("endpoint", ""), info.get("security")
        except (OSError, ValueError, AttributeError):
            continue
        if not (isinstance(endpoint, str) and endpoint.startswith(LOCAL)
                and endpoint.rsplit(":", 1)[-1] == port):
            continue
        if team is not None and info.get("team") != team:
            continue
        if not isinstance(security, str) or security == "insecure":
            continue
        cred = Path(security) / f"{role}.json"
        if not cred.is_absolute():
            cred = Path.cwd() / cred
        try:
            if cred.stat().st_mode & 0o077:
                continue  # readable by others: not one to use
            found.append((meta.stat().st_mtime, cred, meta.parent))
        except OSError:
            continue
    if not found:
        return None
    _, cred, run = max(found)
    return cred, run


def credential(connect: str, team: str | None, role: str, given, say=None) -> Path | None:
    """`given` if there is one; else the latest local run's credential of `role`, said
    with `say(line)` (default: on stderr); else None."""
    import sys

    say = say or (lambda line: print(line, file=sys.stderr, flush=True))
    if given is not None:
        return Path(given)
    hit = find(connect, team, role)
    if hit is None:
        return None
    cred, run = hit
    say(f"aid: using {cred} ({role}) of the latest run on {connect}: {run}")
    return cred
