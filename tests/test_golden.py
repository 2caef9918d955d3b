"""Bench traces must not move.

tests/golden/diffusion_3agents_seeds0-4.json: the bundled `diffusion` and `diffusion-ft` on
seeds 0-4 at 3 agents, recorded before the planning settings existed (within 1e-9).

tests/golden/bench_3agents_seeds0-19.json: every planner on seeds 0-19 at 3 agents,
recorded with `aid bench` before the architecture refactor of issue 17 (the refactored tree
reproduced all of them exactly); compared exactly (final trace, trace curve, executed
paths). `aid` was recorded again when issue 13 gave its checkpoint new planning settings
(DDIM 5 steps x 32 candidates; the bench of docs/BENCHMARKS.md section 10, seeds 0-19; an
independent run of the refactored tree gave the same seeds 0-9), and again when session 5
warm-started 16 of its candidates (section 12, seeds 0-19 of the 0-99 bench, in which every
other planner reproduced this file exactly), and again when session 10 gave it 64 candidates,
32 warm, on the gemm kernels (section 17.3: `aid@kernels=gemm,candidates=64,warm_candidates=32`
on 0-99, the records renamed); `intentmaipp` from the
bench of docs/BENCHMARKS.md section 11 (seeds 0-19 of its 0-29), and again when session 9
bundled its further-trained checkpoint (section 16, seeds 0-19 of its 0-99); `diffusion-im` from the
bench of section 13 (seeds 0-19 of its 0-99, in which `greedy` and `intentmaipp`
reproduced this file exactly); `diffusion-im-ft` from the bench of section 17 (seeds 0-19
of its 0-99, run from runs/s8/dppo-im-block/best, the files copied into checkpoints/);
`aid-fast` from the bench of section 15 (seeds 0-19 of its
0-99, in which `rigtree` reproduced this file exactly), and again when session 9 gave its
block `kernels: gemm` (section 16: `aid-fast@kernels=gemm` on 0-99, the records renamed; it
equals the conv run to 1e-4 on 73 of 100 seeds, the rest diverging at near-ties). Made with

    aid bench --planners greedy,rigtree,...,aid --agents 3 --seeds 0-19 --out DIR
    python -m tests.test_golden DIR/records.jsonl [...]

The default run checks a few cheap episodes of every planner; the rest are slow tests.
"""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from belief_service.scenario import Scenario
from launcher.bench import run_one

HERE = Path(__file__).parent / "golden"
OLD = json.loads((HERE / "diffusion_3agents_seeds0-4.json").read_text())
BENCH_FILE = HERE / "bench_3agents_seeds0-19.json"
BENCH = json.loads(BENCH_FILE.read_text()) if BENCH_FILE.exists() else {}
FAST = {"greedy": (0, 1, 2), "random": (0, 1, 2), "rigtree": (0,), "rigtree-pm": (0,),
        "diffusion-ft": (1,), "diffusion-im": (0,), "diffusion-im-ft": (0,),
        "intentmaipp": (0,), "aid-fast": (0,)}


def golden_entry(rec: dict) -> dict:
    """What the golden file keeps of a bench record."""
    return {"final_trace": rec["final_trace"], "trace_curve": rec["trace_curve"],
            "paths": rec["paths"]}


def slow_unless(fast: bool):
    return [] if fast else [pytest.mark.slow]


OLD_CASES = [pytest.param(spec, seed, marks=slow_unless(seed == 0))
             for spec in ("diffusion", "diffusion-ft") for seed in range(5)]


@pytest.mark.parametrize(("spec", "seed"), OLD_CASES)
def test_paper_rows_unchanged(spec, seed):
    rec = run_one(spec, 3, seed, Scenario(agents=3).model_dump())
    want = OLD[f"{spec}/{seed}"]
    assert len(rec["paths"]) == len(want["paths"])
    for got, expected in zip(rec["paths"], want["paths"], strict=True):
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    assert rec["final_trace"] == pytest.approx(want["final_trace"], rel=1e-9)


BENCH_CASES = [pytest.param(*key.split("/"), marks=slow_unless(
    int(key.split("/")[1]) in FAST.get(key.split("/")[0], ()))) for key in BENCH]


def test_golden_covers_every_planner():
    from agent_node.planners import NAMES

    assert {key.split("/")[0] for key in BENCH} == set(NAMES)


@pytest.mark.parametrize(("spec", "seed"), BENCH_CASES)
def test_bench_trace_bit_identical(spec, seed):
    got = golden_entry(run_one(spec, 3, int(seed), Scenario(agents=3).model_dump()))
    # JSON floats round-trip exactly: equality is bit-identity.
    assert got == BENCH[f"{spec}/{seed}"]


def write_golden(records: list[Path]) -> None:
    out = dict(BENCH)
    for path in records:
        for line in path.read_text().splitlines():
            rec = json.loads(line)
            assert rec["agents"] == 3, rec["agents"]
            out[f"{rec['planner']}/{rec['seed']}"] = golden_entry(rec)
    BENCH_FILE.write_text(json.dumps(dict(sorted(out.items(), key=lambda kv: (
        kv[0].split("/")[0], int(kv[0].split("/")[1]))))) + "\n")


if __name__ == "__main__":
    write_golden([Path(p) for p in sys.argv[1:]])
