"""How a decision's cost grows: measured episodes (one row each) -> one curve per planner,
scoring path and axis -> a power law t = a x^b with the interval of its exponent b; and the
CSV the rows are kept in.

`python -m launcher.benches.costbench --csv FILE` writes the rows, `aid plot --bench FILE` draws
them. The fit is least squares on the logs of every episode's median decision time (CPU),
so its interval holds the seeds' spread and the curve's departure from a straight line in
log-log alike: a wide interval says "not one power law", not only "noisy".
"""

from __future__ import annotations

import csv
import math
import statistics
from pathlib import Path

import numpy as np

AXES = ("agents", "budget")
COLUMNS = ("planner", "scoring", "axis", "agents", "budget", "seed", "decisions",
           "measurements", "peer_points", "decision_cpu_ms", "decision_ms", "episode_s",
           "final_trace")
INTS = ("agents", "seed", "decisions")
FLOATS = ("budget", "measurements", "peer_points", "decision_cpu_ms", "decision_ms",
          "episode_s", "final_trace")
PART = "part_{}_ms"  # the median wall ms of each part of a decision (score, denoise, ...)


def power_fit(xs, ys, level: float = 0.95) -> dict:
    """t = a x^b by least squares on logs; b is the growth exponent, [lo, hi] its `level`
    interval (Student's t on the slope's standard error; none from two points)."""
    from scipy.stats import t as student

    x, y = np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float))
    nan = float("nan")
    if len(x) < 2 or np.ptp(x) == 0:
        return {"a": nan, "b": nan, "lo": nan, "hi": nan, "points": len(x)}
    b, loga = np.polyfit(x, y, 1)
    lo = hi = nan
    if len(x) > 2:
        resid = y - (loga + b * x)
        se = math.sqrt(float(resid @ resid) / (len(x) - 2) / float(((x - x.mean()) ** 2).sum()))
        half = float(student.ppf(0.5 + level / 2, len(x) - 2)) * se
        lo, hi = float(b - half), float(b + half)
    return {"a": float(np.exp(loga)), "b": float(b), "lo": lo, "hi": hi, "points": len(x)}


def curves(rows: list[dict], axis: str) -> list[dict]:
    """Per (planner, scoring) on `axis`: the axis values, the median over seeds of each
    episode's median decision time (CPU and wall, and each part's), the median belief size
    at a decision, and the power law fitted to every episode's CPU time."""
    out = []
    mine = [r for r in rows if r["axis"] == axis]
    for spec, scoring in dict.fromkeys((r["planner"], r["scoring"]) for r in mine):
        own = [r for r in mine if (r["planner"], r["scoring"]) == (spec, scoring)]
        xs = sorted({r[axis] for r in own})
        at = {x: [r for r in own if r[axis] == x] for x in xs}

        def med(key, rs):
            return statistics.median(r[key] for r in rs)

        names = sorted({k for r in own for k in r["parts_ms"]})
        parts = {k: [statistics.median(r["parts_ms"].get(k, 0.0) for r in at[x]) for x in xs]
                 for k in names}
        out.append({"planner": spec, "scoring": scoring, "axis": axis, "x": xs,
                    "decision_ms": [med("decision_ms", at[x]) for x in xs],
                    "decision_cpu_ms": [med("decision_cpu_ms", at[x]) for x in xs],
                    "measurements": [med("measurements", at[x]) for x in xs]
                    if all("measurements" in r for r in own) else [],
                    "seeds": [len(at[x]) for x in xs], "parts_ms": parts,
                    "fit": power_fit([r[axis] for r in own], [r["decision_cpu_ms"] for r in own]),
                    "fit_wall": power_fit([r[axis] for r in own], [r["decision_ms"] for r in own])})
    return out


def all_curves(rows: list[dict]) -> list[dict]:
    return [c for axis in AXES for c in curves(rows, axis)]


def write_csv(path: Path, rows: list[dict]) -> None:
    """One row an episode; the parts of a decision as part_<name>_ms columns."""
    from belief_service.core.atomic import write_text

    names = sorted({k for r in rows for k in r["parts_ms"]})
    header = [*COLUMNS, *(PART.format(k) for k in names)]
    lines = [",".join(header)]
    for r in rows:
        vals = [r.get(c, "") for c in COLUMNS] + [r["parts_ms"].get(k, "") for k in names]
        lines.append(",".join(_cell(v) for v in vals))
    write_text(path, "\n".join(lines) + "\n")


def _cell(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    text = str(v)
    if any(ch in text for ch in ',"\n'):
        return '"' + text.replace('"', '""') + '"'
    return text


def read_csv(path: Path) -> list[dict]:
    """The rows of write_csv; a ValueError names the file, the line and the column."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(f"{path}: not a cost-growth CSV (no column "
                                 f"{', '.join(missing)})")
            parts = [c for c in reader.fieldnames if c.startswith("part_") and c.endswith("_ms")]
            rows = [_row(path, n, raw, parts) for n, raw in enumerate(reader, 2)]
    except OSError as e:
        raise ValueError(f"{path}: {e.strerror or e}") from None
    if not rows:
        raise ValueError(f"{path}: holds no rows")
    return rows


def _row(path: Path, line: int, raw: dict, parts: list[str]) -> dict:
    row: dict = {"planner": raw["planner"], "scoring": raw["scoring"], "axis": raw["axis"]}
    if row["axis"] not in AXES:
        raise ValueError(f"{path}:{line}: axis {row['axis']!r} is not one of {', '.join(AXES)}")
    for col in (*INTS, *FLOATS, *parts):
        text = raw.get(col) or ""
        if col in parts and not text:
            continue  # a part this planner does not have
        try:
            value = int(text) if col in INTS else float(text)
        except ValueError:
            raise ValueError(f"{path}:{line}: column {col} holds {text!r}, not a number") \
                from None
        if col in parts:
            row.setdefault("parts_ms", {})[col[len("part_"):-len("_ms")]] = value
        else:
            row[col] = value
    row.setdefault("parts_ms", {})
    if row["decision_cpu_ms"] <= 0 or row["decision_ms"] <= 0:
        raise ValueError(f"{path}:{line}: a decision time must be positive")
    return row
