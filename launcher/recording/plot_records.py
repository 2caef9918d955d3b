"""Reading what `aid plot` draws: episode records (records.jsonl, record.jsonl, a
recording), and the error that names the argument to blame."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.pyplot as plt

COLORS = plt.get_cmap("tab10").colors  # one colour an agent or a planner, in every picture


class PlotError(ValueError):
    """A record that cannot be plotted; `param` names the argument to blame."""

    def __init__(self, param: str, message: str):
        super().__init__(message)
        self.param = param


# --- reading records -----------------------------------------------------------------------------


def records_file(path: Path) -> Path:
    """A records.jsonl/record.jsonl file, or the one inside a run or bench directory."""
    if path.is_dir():
        for name in ("records.jsonl", "record.jsonl"):
            if (path / name).is_file():
                return path / name
        raise PlotError("RECORD", f"{path} holds no records.jsonl or record.jsonl")
    if not path.is_file():
        raise PlotError("RECORD", f"{path} does not exist")
    return path


def load_records(path: Path) -> list[dict]:
    if path.suffix == ".mcap" and path.is_file():  # a recording: rebuilt from its messages
        from launcher.recording.mcap_io import RecordingError, record_from_mcap

        try:
            return [record_from_mcap(path)]
        except RecordingError as e:
            raise PlotError("RECORD", f"{path}: {e}" if str(path) not in str(e)
                            else str(e)) from None
    file = records_file(path)
    records = []
    for n, line in enumerate(file.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except ValueError as e:
            raise PlotError("RECORD", f"{file}:{n} is not JSON ({e})") from None
    if not records:
        raise PlotError("RECORD", f"{file} holds no records")
    return records


def select(records: list[dict], seed: int | None = None, planner: str | None = None,
           agents: int | None = None) -> dict:
    """The first record matching every given selector."""
    for flag, key, value in (("--planner", "planner", planner), ("--agents", "agents", agents),
                             ("--episode", "seed", seed)):
        if value is None:
            continue
        matching = [r for r in records if r.get(key) == value]
        if not matching:
            have = sorted({str(r.get(key)) for r in records})
            raise PlotError(flag, f"no record with {key} {value} (have: {', '.join(have)})")
        records = matching
    return records[0]

