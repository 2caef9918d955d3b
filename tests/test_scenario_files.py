"""Scenario files: units converted once, flags over the file, bad input refused before
anything starts, the examples run and their records name their data."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from belief_service.core.raster import file_sha256
from belief_service.core.scenario import Scenario
from belief_service.core.scenario_file import ScenarioError, load, to_toml

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
HILLS = EXAMPLES / "data" / "hills.npy"


def cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "launcher.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def write(tmp_path, text: str, name="s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_lengths_in_map_units_are_converted_once():
    kw, agents = load(EXAMPLES / "hills.toml")
    sc = Scenario(agents=agents, **kw)
    assert (sc.extent, sc.units, agents) == (2000.0, "m", 3)
    assert (sc.budget, sc.spacing, sc.length_scale) == (3.0, 0.1, 0.25)
    assert sc.field.window == 40.0  # 2000 m / 50 m a cell
    assert sc.field.path == str(HILLS.resolve())
    assert sc.field.sha256 == file_sha256(HILLS)


def test_flags_override_the_file_in_its_units():
    kw, _ = load(EXAMPLES / "hills.toml", {"budget": 4000.0, "mu_th": 0.5})
    assert kw["budget"] == 2.0 and kw["mu_th"] == 0.5
    kw, _ = load(None, {"budget": 2.0})  # no file: the unit square, as before
    assert kw == {k: v for k, v in Scenario(budget=2.0).model_dump().items() if k != "agents"}


def test_a_scenario_written_back_reads_the_same(tmp_path):
    kw, agents = load(EXAMPLES / "hills.toml")
    sc = Scenario(agents=agents, **kw)
    again, _ = load(write(tmp_path, to_toml(sc)))
    assert again == kw


@pytest.mark.parametrize("text,problem", [
    ("budget = 3.0\nbudgte = 2.0\n", "unknown key 'budgte'"),
    ("[field]\nsource = 'terrain'\nbeta = 3\nroughness = 1\n", "unknown key 'roughness'"),
    ("[field]\nsource = 'lake'\n", "field.source must be one of"),
    ("budget = -1.0\n", "budget: Input should be greater than 0"),
    ("budget = 0.05\n", "shorter than the spacing"),
    ("extent = 500.0\n", "needs its units"),
    ("extent = -5.0\nunits = 'm'\n", "extent must be a positive number"),
    ("budget = [\n", "not valid TOML"),
    ("extent = 4000.0\nunits = 'm'\nbudget = 9000.0\nspacing = 300.0\n[field]\n"
     "source = 'raster'\npath = 'HILLS'\ncell_size = 50.0\n", "does not fit"),
    ("[field]\nsource = 'raster'\npath = 'nowhere.npy'\n", "nowhere.npy: no such file"),
    ("[field]\nsource = 'raster'\npath = 'HILLS'\ncell_size = 50.0\n", "needs the scenario's"),
])
def test_bad_scenario_files_name_the_file_and_the_problem(tmp_path, text, problem):
    path = write(tmp_path, text.replace("HILLS", str(HILLS)))
    with pytest.raises(ScenarioError, match=problem) as e:
        load(path)
    assert str(path) in str(e.value)


@pytest.mark.parametrize("arr,problem", [
    (np.zeros((6, 6, 2)), "not 2-D"),
    (np.where(np.eye(8) > 0, np.nan, 1.0) + np.arange(8), "NaN"),
    (np.full((8, 8), 7.0), "constant"),
])
def test_bad_rasters_stop_the_command_before_it_starts(tmp_path, arr, problem):
    np.save(tmp_path / "r.npy", arr)
    path = write(tmp_path, "[field]\nsource = 'raster'\npath = 'r.npy'\n")
    out = tmp_path / "out"
    r = cli("bench", "--scenario", str(path), "--planners", "greedy", "--seeds", "0",
            "--out", str(out))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--scenario" in lines[0] and problem in lines[0], r.stderr
    assert str(tmp_path / "r.npy") in lines[0]
    assert not out.exists()  # nothing started


def test_a_bad_flag_over_a_file_names_the_flag(tmp_path):
    r = cli("bench", "--scenario", str(EXAMPLES / "terrain.toml"), "--budget", "0",
            "--seeds", "0")
    assert r.returncode == 2 and "--budget" in r.stderr, r.stderr
    r = cli("bench", "--scenario", str(tmp_path / "absent.toml"), "--seeds", "0")
    assert r.returncode == 2 and "absent.toml: no such file" in r.stderr, r.stderr


@pytest.mark.parametrize("example", ["terrain", "plume", "hills"])
def test_examples_bench_and_records_name_their_data(tmp_path, example):
    """Every example runs; its records hold the resolved scenario (a raster's hash and
    the map units) and the team size comes from the file."""
    r = cli("bench", "--scenario", str(EXAMPLES / f"{example}.toml"), "--planners", "greedy",
            "--seeds", "0", "--workers", "1", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    rec = json.loads((tmp_path / "records.jsonl").read_text().splitlines()[0])
    kw, agents = load(EXAMPLES / f"{example}.toml")
    assert rec["agents"] == agents
    assert rec["scenario"] == {**kw, "agents": agents}
    assert rec["scenario"]["field"]["source"] == {"hills": "raster"}.get(example, example)
    if example == "hills":
        assert rec["scenario"]["field"]["sha256"] == file_sha256(HILLS)
        assert rec["scenario"]["units"] == "m"
    assert 0 < rec["final_trace"] < 900


def test_plot_draws_the_raster_truth_and_names_the_units():
    from agent_node.core.episode import run_episode
    from agent_node.planners import make_planner
    from launcher.recording.plot import episode_figure

    kw, _ = load(EXAMPLES / "hills.toml", {"budget": 600.0})
    sc = Scenario(agents=2, **kw)
    rec = run_episode(sc, 3, [make_planner("greedy") for _ in range(2)]).record
    fig, axes = episode_figure(rec)
    assert "raster hills.npy" in axes[3].get_title()
    assert "2000 m square" in fig._suptitle.get_text()
    assert "of 1200 m" in fig._suptitle.get_text()  # team distance in metres: 2 x 600 m


def test_plot_of_a_record_whose_raster_changed_names_the_problem(tmp_path):
    np.save(tmp_path / "r.npy", np.random.default_rng(0).normal(size=(16, 16)))
    path = write(tmp_path, "budget = 0.3\n[field]\nsource = 'raster'\npath = 'r.npy'\n")
    out = tmp_path / "bench"
    r = cli("bench", "--scenario", str(path), "--planners", "greedy", "--seeds", "0",
            "--agents", "1", "--workers", "1", "--out", str(out))
    assert r.returncode == 0, r.stderr
    np.save(tmp_path / "r.npy", np.zeros((16, 16)) + np.arange(16))  # the data changed
    r = cli("plot", str(out))
    assert r.returncode == 2 and "changed since" in r.stderr and "RECORD" in r.stderr, r.stderr
