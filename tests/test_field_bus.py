"""The bus plans on a raster too: the world process serves the scenario file's raster, and
a lockstep run equals the bench on the same seed."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from belief_service.transport import bus

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parent.parent
HILLS = ROOT / "examples" / "hills.toml"


def cli(*args, timeout=180):
    return subprocess.run([sys.executable, "-m", "launcher.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_lockstep_run_on_a_raster_equals_the_bench(tmp_path):
    common = ["--scenario", str(HILLS), "--budget", "1200", "--agents", "2"]
    r = cli("run", *common, "--planner", "greedy", "--seed", "3", "--lockstep",
            "--port", str(bus.free_port()), "--out", str(tmp_path / "run"))
    assert r.returncode == 0, r.stderr
    r = cli("bench", *common, "--planners", "greedy", "--seeds", "3", "--workers", "1",
            "--out", str(tmp_path / "bench"))
    assert r.returncode == 0, r.stderr
    run = json.loads((tmp_path / "run" / "record.jsonl").read_text().splitlines()[0])
    bench = json.loads((tmp_path / "bench" / "records.jsonl").read_text().splitlines()[0])
    assert run["scenario"] == bench["scenario"]
    assert run["scenario"]["field"]["source"] == "raster" and run["scenario"]["units"] == "m"
    for key in ("final_trace", "trace_curve", "measurements", "paths"):
        assert run[key] == bench[key], key
