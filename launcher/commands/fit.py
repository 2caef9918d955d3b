"""`aid fit`: the GP's Matern 3/2 length scale and signal variance from data, by maximum
marginal likelihood (belief_service/core/fit.py), written into a scenario file.

    aid fit --scenario examples/hills.toml --out hills-fitted.toml   # its field, seeds' windows
    aid fit dem.npy --out dem.toml                                   # a raster, default windows
    aid fit runs/run-x/record.jsonl --out lake.toml                  # recorded measurements
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from launcher.commands.options import bad, make_scenario, seeds_option, with_scenario_options


def measurement_groups(path: Path, points: int, rng) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each record's measurements (x, y, value) as one group, at most `points` of them."""
    groups = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            m = np.asarray(json.loads(line)["measurements"], dtype=float).reshape(-1, 4)
        except (ValueError, KeyError, TypeError) as e:
            raise bad("FIELD", f"{path}:{n} is not an episode record with measurements "
                      f"({e})") from None
        if len(m) > points:
            m = m[rng.choice(len(m), points, replace=False)]
        groups.append((m[:, 1:3], m[:, 3]))
    return groups


def field_groups(scenario, seeds: list[int], points: int):
    """`points` uniform points of each seed's truth (a raster's window of that seed)."""
    from belief_service.core.field import Environment
    from belief_service.core.fit import subsample
    from belief_service.core.raster import FieldError

    groups = []
    for seed in seeds:
        try:
            env = Environment.make(scenario, seed)
        except FieldError as e:
            raise bad("FIELD", str(e)) from None
        groups.append(subsample(env.truth, np.random.default_rng([seed, 77]), points))
    return groups


@with_scenario_options
def fit(
    field: Optional[Path] = typer.Argument(
        None, help="a raster (.npy, .npz, .tif) or an episode record (.jsonl) [default: the "
        "scenario's field]"),
    seeds: str = typer.Option("100-104", help="seeds whose windows are fitted together"),
    points: int = typer.Option(400, min=10, max=3000, help="points a seed (or a record)"),
    out: Optional[Path] = typer.Option(None, help="write the scenario file here [default: "
                                       "print it]"),
    scenario_overrides: dict = None,
):
    """Fit the GP's length scale and signal variance to a field; write a scenario file."""
    from belief_service.core.fit import fit_matern
    from belief_service.core.scenario_file import ScenarioError, resolve_field, to_toml

    seed_list = seeds_option(seeds)
    kw = dict(scenario_overrides)
    if field is not None and field.suffix.lower() != ".jsonl":
        spec = {"source": "raster", "path": str(field)}
        try:
            kw["field"] = resolve_field(spec, "FIELD", Path.cwd(), kw.get("extent", 1.0))
        except ScenarioError as e:
            raise bad("FIELD", str(e)) from None
    sc = make_scenario(kw)
    if field is not None and field.suffix.lower() == ".jsonl":
        if not field.is_file():
            raise bad("FIELD", f"{field}: no such file")
        groups = measurement_groups(field, points, np.random.default_rng(0))
        what = f"the measurements of {field}"
    else:
        groups = field_groups(sc, seed_list, points)
        what = f"seeds {seeds} of {sc.field.describe() if sc.field else 'bumps'}"
    try:
        result = fit_matern(groups)
    except ValueError as e:
        raise bad("FIELD", str(e)) from None
    fitted = sc.model_copy(update={"length_scale": result.length_scale})
    table = {**result.as_table(sc.extent), "data": what}
    text = to_toml(fitted, {"fit": table})
    u = f" {sc.units}" if sc.units else ""
    typer.echo(f"length scale {result.length_scale * sc.extent:.4g}{u}, signal variance "
               f"{result.signal_var:.4g}, noise {result.noise_var:.3g} ({result.points} points "
               f"of {what})", err=True)
    if out is None:
        typer.echo(text, nl=False)
    else:
        out.write_text(text)
        typer.echo(f"wrote {out}", err=True)
