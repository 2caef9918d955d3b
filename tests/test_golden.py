"""The paper's rows must not move: the bench traces and executed paths of the bundled
`diffusion` and `diffusion-ft` on seeds 0-4 at 3 agents, recorded before the planning
settings existed (tests/golden/). Seed 0 always; seeds 1-4 with the slow tests."""

import json
from pathlib import Path

import numpy as np
import pytest

from belief_service.scenario import Scenario
from launcher.bench import run_one

GOLDEN = json.loads((Path(__file__).parent / "golden" /
                     "diffusion_3agents_seeds0-4.json").read_text())
CASES = [pytest.param(spec, seed, marks=[pytest.mark.slow] if seed else [])
         for spec in ("diffusion", "diffusion-ft") for seed in range(5)]


@pytest.mark.parametrize(("spec", "seed"), CASES)
def test_paper_rows_unchanged(spec, seed):
    rec = run_one(spec, 3, seed, Scenario(agents=3).model_dump())
    want = GOLDEN[f"{spec}/{seed}"]
    assert len(rec["paths"]) == len(want["paths"])
    for got, expected in zip(rec["paths"], want["paths"], strict=True):
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    assert rec["final_trace"] == pytest.approx(want["final_trace"], rel=1e-9)
