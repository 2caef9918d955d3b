"""A planner of your own (docs/PLANNERS.md): the example under examples/planners/ runs through
the `py:` spec in `aid bench` and in a bus run; a retired name is refused, naming its
successor."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from agent_node.planners import RETIRED, make_planner, parse_spec
from belief_service.transport import bus

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = "py:examples/planners/max_std.py:MaxStdPlanner"


@pytest.fixture
def in_root(monkeypatch):
    monkeypatch.chdir(ROOT)  # the spec's file path is relative to the working directory


def test_example_is_a_planner(in_root):
    assert parse_spec(EXAMPLE) == ("py", "examples/planners/max_std.py:MaxStdPlanner")
    planner = make_planner(EXAMPLE)
    assert (planner.name, planner.version, planner.learned) == ("max-std", "max-std", False)


@pytest.mark.parametrize("spec, says", [
    ("py:examples/planners/nothing.py:MaxStdPlanner", "no file examples/planners/nothing.py"),
    ("py:examples/planners/max_std.py:Nope", "has no class Nope"),
    ("py:examples/planners/max_std.py", "must be py:MODULE:CLASS"),
    ("py:no_such_module_here:Planner", "cannot import no_such_module_here"),
    ("py:json:JSONDecoder", "lacks"),  # a class, but not a planner
    (EXAMPLE + "@candidates=4", "takes no planning options"),
])
def test_bad_spec_says_why(in_root, spec, says):
    with pytest.raises(ValueError, match=says):
        parse_spec(spec)


def test_retired_name_names_its_successor():
    assert RETIRED, "a retired name to test with"
    for name, (successor, _) in RETIRED.items():
        with pytest.raises(ValueError, match=f"retired.*use '{successor}'"):
            parse_spec(name)
        parse_spec(successor)  # the successor is a planner today


@pytest.mark.slow
def test_example_in_aid_bench(tmp_path):
    out = tmp_path / "bench"
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "bench", "--planners",
                        f"{EXAMPLE},random", "--agents", "2", "--seeds", "0-1", "--budget",
                        "1.0", "--workers", "1", "--baseline", "random", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(out / "episodes.csv")))
    ours = [row for row in rows if row["planner"] == EXAMPLE]
    assert [row["seed"] for row in ours] == ["0", "1"]
    assert all(float(row["final_trace"]) > 0 and int(row["decisions"]) > 0 for row in ours)
    assert {row["planner_version"] for row in ours} == {"max-std"}


def test_bench_record_names_the_checkpoint_version():
    """A name says which planner; the record also says which weights it ran."""
    from agent_node.policy.checkpoint import load_checkpoint
    from launcher.benches.bench import run_one

    record = run_one("aid-fast", 1, 0, {"budget": 0.3})
    assert record["planner_version"] == load_checkpoint(ROOT / "checkpoints/aid-fast").version


@pytest.mark.slow
def test_example_on_the_bus_is_the_engine(tmp_path):
    """A lockstep bus run of the example makes the engine's episode exactly."""
    out = tmp_path / "run"
    port = bus.free_port()
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "run", "--agents", "2",
                        "--planner", EXAMPLE, "--seed", "3", "--budget", "1.0", "--lockstep",
                        "--port", str(port), "--team", f"t{port}", "--out", str(out),
                        "--timeout", "120"],
                       cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    record = json.loads((out / "record.jsonl").read_text().splitlines()[0])
    assert record["complete"] and record["planner"] == EXAMPLE
    assert {d["version"] for d in record["decisions"]} == {"max-std"}  # what each decision ran
    code = ("import json, sys; from launcher.benches.bench import run_one; "
            f"sys.stdout.write(json.dumps(run_one({EXAMPLE!r}, 2, 3, {{'budget': 1.0}})))")
    engine = json.loads(subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True,
                                       capture_output=True, text=True, timeout=120).stdout)
    assert record["final_trace"] == engine["final_trace"]
    assert record["paths"] == engine["paths"]
