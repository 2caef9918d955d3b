"""Scenario files: one TOML file holds a whole scenario, in the user's units.

    description = "a 2 km window of a terrain model"   # free text
    agents = 3
    extent = 2000.0          # the square's side, in `units`
    units = "m"
    budget = 6000.0          # budget, spacing and length_scale are in `units`
    spacing = 200.0
    length_scale = 500.0
    mu_th = 0.4

    [field]
    source = "raster"        # bumps | raster | terrain | plume (belief_service/core/sources.py)
    path = "data/hills.npy"  # relative to this file
    cell_size = 50.0         # in `units`: the window is extent / cell_size cells

    [fit]                    # written by `aid fit`: how length_scale was found (not used)

Every key is a Scenario field (belief_service/core/scenario.py) or one of `description`,
`field`, `fit`; any other is refused, naming it and the file. The lengths are divided by
`extent` here, once: the core plans on the unit square and records keep `extent` and
`units` so that what a user reads can be multiplied back. A raster is read and checked
here (belief_service/core/raster.py), and its path made absolute and its sha256 stored, so a
bad file stops the command before anything starts and every record names its data.
"""

from __future__ import annotations

import math
from pathlib import Path

import tomllib
from pydantic import ValidationError

from belief_service.core.raster import (
    FieldError,
    check_window,
    file_sha256,
    geotiff_cell_size,
    read_raster,
)
from belief_service.core.scenario import Scenario
from belief_service.core.sources import SOURCES

LENGTHS = ("budget", "spacing", "length_scale")  # in the scenario's units
EXTRA_KEYS = ("description", "fit")
KNOWN = tuple(Scenario.model_fields) + EXTRA_KEYS


class ScenarioError(ValueError):
    """A scenario that cannot be used. `key` is the setting to blame (None: the file)."""

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


def read_toml(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"{path}: no such file")
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{path}: cannot read it ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: not valid TOML ({e})") from None
    for key in raw:
        if key not in KNOWN:
            raise ScenarioError(f"{path}: unknown key {key!r} (known: {', '.join(KNOWN)})")
    if "field" in raw and not isinstance(raw["field"], dict):
        raise ScenarioError(f"{path}: 'field' must be a table ([field] with source = ...)")
    return raw


def load(path: str | Path | None, overrides: dict | None = None) -> tuple[dict, int | None]:
    """The resolved scenario of a file (or none) with `overrides` (the command's flags, in
    the same units) on top: (Scenario keyword arguments in unit-square terms without
    `agents`, the file's team size or None). ScenarioError names the file or the flag."""
    raw = read_toml(path) if path is not None else {}
    base = Path(path).resolve().parent if path is not None else Path.cwd()
    origin = str(path) if path is not None else "the command line"
    merged = {k: v for k, v in raw.items() if k not in EXTRA_KEYS}
    merged.update(overrides or {})
    return resolve(merged, origin, base)


def _where(origin: str, key: str) -> str:
    return f"{origin}: {key}" if origin != "the command line" else key


def resolve(raw: dict, origin: str, base: Path) -> tuple[dict, int | None]:
    """Units converted, the field source checked; see load()."""
    kw = dict(raw)
    agents = kw.pop("agents", None)
    extent, units = kw.get("extent", 1.0), kw.get("units", "")
    if not isinstance(extent, (int, float)) or isinstance(extent, bool) or not (
            math.isfinite(extent) and extent > 0):
        raise ScenarioError(f"{_where(origin, 'extent')} must be a positive number, "
                            f"got {extent!r}", "extent")
    if extent != 1.0 and not units:
        raise ScenarioError(f"{_where(origin, 'extent')} = {extent:g} needs its units "
                            "(units = \"m\")", "extent")
    for key in LENGTHS:
        value = kw.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            kw[key] = value / extent
    if "field" in kw and kw["field"] is not None:
        kw["field"] = resolve_field(dict(kw["field"]), origin, base, extent, units)
    try:
        scenario = Scenario(agents=agents if agents is not None else 3, **kw)
    except ValidationError as e:
        err = e.errors()[0]
        key = ".".join(str(p) for p in err["loc"]) or "agents"
        scale = f" ({extent:g} {units} to one unit square)" if units else ""
        raise ScenarioError(f"{_where(origin, key)}: {err['msg']}{scale}",
                            key.split(".")[0]) from None
    if scenario.budget < scenario.spacing:
        u = f" {units}" if units else ""
        raise ScenarioError(f"{_where(origin, 'budget')} {scenario.budget * extent:g}{u} is "
                            f"shorter than the spacing {scenario.spacing * extent:g}{u}: no "
                            "measurement would be taken", "budget")
    out = scenario.model_dump()
    out.pop("agents")
    return out, agents


def resolve_field(spec: dict, origin: str, base: Path, extent: float, units: str = "") -> dict:
    """A [field] table checked key by key; a raster's file read, hashed and its window
    fitted (a window of extent / cell_size cells when the cell size is given)."""
    source = spec.get("source")
    if source not in SOURCES:
        raise ScenarioError(f"{_where(origin, 'field.source')} must be one of "
                            f"{', '.join(SOURCES)}, got {source!r}", "field")
    known = SOURCES[source].model_fields
    for key in spec:
        if key not in known:
            raise ScenarioError(f"{_where(origin, 'field')}: unknown key {key!r} for source "
                                f"{source!r} (known: {', '.join(known)})", "field")
    if source != "raster":
        return spec
    if not isinstance(spec.get("path"), str):
        raise ScenarioError(f"{_where(origin, 'field.path')}: a raster needs its file",
                            "field")
    path = Path(spec["path"]).expanduser()
    path = path if path.is_absolute() else base / path
    try:
        cells = read_raster(path, spec.get("key"), spec.get("band", 1))
        sha = file_sha256(path)
    except FieldError as e:
        raise ScenarioError(f"{_where(origin, 'field.path')}: {e}", "field") from None
    if spec.get("sha256") and spec["sha256"] != sha:
        raise ScenarioError(f"{_where(origin, 'field.sha256')}: {path} has sha256 {sha[:12]}..., "
                            f"not {spec['sha256'][:12]}... (the data changed)", "field")
    cell = spec.get("cell_size")
    if cell is None and spec.get("window") is None and units:
        cell = geotiff_cell_size(path)  # a projected GeoTIFF knows its cell size
        spec = {**spec, "cell_size": cell} if cell else spec
    if cell is not None and not units:
        raise ScenarioError(f"{_where(origin, 'field.cell_size')} needs the scenario's extent "
                            "and units (extent = 2000.0, units = \"m\"), or give window "
                            "(cells)", "field")
    if cell is not None and spec.get("window") is not None:
        raise ScenarioError(f"{_where(origin, 'field')}: give window (cells) or cell_size "
                            "(with the extent), not both", "field")
    window = extent / cell if isinstance(cell, (int, float)) and cell > 0 else spec.get("window")
    try:
        check_window(path, cells.shape, window, spec.get("rotate", True))
    except FieldError as e:
        what = f"the extent {extent:g} at cell_size {cell:g}" if cell else "the window"
        raise ScenarioError(f"{_where(origin, 'field')}: {what} does not fit: {e}",
                            "extent" if cell else "field") from None
    return {**spec, "path": str(path.resolve()), "sha256": sha, "window": window}


def user_value(scenario: Scenario, key: str) -> float:
    """A length of the scenario in its own units (the core's value times the extent)."""
    value = getattr(scenario, key)
    return value * scenario.extent if key in LENGTHS else value


def to_toml(scenario: Scenario, extra: dict | None = None) -> str:
    """The scenario as a file in its own units (with `extra` tables, e.g. [fit])."""
    data = scenario.model_dump()
    for key in LENGTHS:
        data[key] = user_value(scenario, key)
    field = data.pop("field", None)
    if field and field.get("cell_size"):  # the window follows from it on reading
        field.pop("window", None)
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items()]
    tables = {**({"field": field} if field else {}), **(extra or {})}
    for name, table in tables.items():
        lines += ["", f"[{name}]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items() if v is not None]
    return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")
