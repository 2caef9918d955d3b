"""GP hyperparameters by maximum marginal likelihood: a field drawn from a known GP gives
its length scale back, through `aid fit` and a scenario file."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from belief_service.core.fit import fit_matern
from belief_service.core.gp import matern32
from belief_service.core.scenario_file import load

ROOT = Path(__file__).resolve().parent.parent


def gp_sample(n: int, length_scale: float, seed: int) -> np.ndarray:
    """A Matern 3/2 draw on the n x n cell centres of the unit square, as a raster (row 0
    at the top, so cell (r, c) sits at x = c/(n-1), y = 1 - r/(n-1))."""
    ax = np.linspace(0.0, 1.0, n)
    xx, yy = np.meshgrid(ax, ax[::-1])  # rows from the top
    P = np.column_stack([xx.ravel(), yy.ravel()])
    K = matern32(P, P, length_scale) + 1e-9 * np.eye(len(P))
    z = np.linalg.cholesky(K) @ np.random.default_rng(seed).standard_normal(len(P))
    return z.reshape(n, n)


def test_fit_recovers_the_length_scale_of_points_from_a_known_gp():
    rng = np.random.default_rng(4)
    X = rng.uniform(size=(400, 2))
    K = matern32(X, X, 0.2, 2.0) + 1e-9 * np.eye(400)
    y = 0.7 + np.linalg.cholesky(K) @ rng.standard_normal(400)
    fit = fit_matern([(X, y)])
    assert fit.length_scale == pytest.approx(0.2, rel=0.2)
    assert fit.signal_var == pytest.approx(2.0, rel=0.6)
    with pytest.raises(ValueError, match="too few"):
        fit_matern([(X[:5], y[:5])])


def test_aid_fit_writes_the_length_scale_of_a_gp_raster_into_a_scenario(tmp_path):
    """64 cells of 10 m, the window the whole raster (630 m): 0.15 of it is 94.5 m, about
    9 cells (bilinear reading between cells smooths a field: at 6 cells a length scale
    reads 30% long)."""
    truth = 0.15
    np.save(tmp_path / "gp.npy", gp_sample(64, truth, seed=1))
    src = tmp_path / "gp.toml"
    src.write_text("extent = 630.0\nunits = 'm'\nbudget = 1890.0\nspacing = 63.0\n"
                   "length_scale = 150.0\n[field]\nsource = 'raster'\npath = 'gp.npy'\n"
                   "rotate = false\nflip = false\n")
    out = tmp_path / "fitted.toml"
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "fit", "--scenario", str(src),
                        "--seeds", "0", "--points", "400", "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    kw, _ = load(out)  # the file reads back as a scenario, in metres
    assert kw["length_scale"] == pytest.approx(truth, rel=0.2)
    assert "[fit]" in out.read_text() and "length_scale" in out.read_text()
    assert kw["budget"] == 3.0 and kw["units"] == "m"
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "fit", str(tmp_path / "no.npy")],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no.npy: no such file" in r.stderr, r.stderr
