"""Bench traces must not move.

tests/golden/diffusion_3agents_seeds0-4.json: the bundled `diffusion` and `diffusion-ft` on
seeds 0-4 at 3 agents, recorded before the planning settings existed (within 1e-9).

tests/golden/bench_3agents_seeds0-19.json: every planner on seeds 0-19 at 3 agents, made with
`aid bench` and compared exactly (final trace, trace curve, executed paths). A planner's
entry is re-recorded only when its checkpoint or planning block changes, from a bench run
in which every other planner reproduced the file exactly; CHANGELOG.md says which run gave
each entry. Made with

    aid bench --planners greedy,rigtree,...,aid --agents 3 --seeds 0-19 --out DIR
    python -m tests.test_golden DIR/records.jsonl [...]

Those files are the reference set: Intel machines, whose arithmetic they share.
Bit-identity holds only between machines that compute alike: on an AMD EPYC
(OpenBLAS's Haswell kernels, torch AVX2) every trace differs from the reference by rounding
(1e-15 to 1e-12 for `greedy` and `rigtree`), and a learned planner's by much more on 7 of
the 20 seeds, from its first decisions (most likely `np.linalg.eigh` giving some Laplacian
eigenvectors of the positional encoding the other sign; docs/DESIGN.md). So each machine
class has its own set, a directory here (with `machine.json` saying what it was recorded
on), and a test runs against the set whose `greedy` seed-0 episode this machine reproduces
bit for bit. On a machine that matches no set, the planners without a network are compared
with the reference within 1e-9 and the learned ones are skipped, naming the way to record a
set:

    aid bench --planners <every planner> --agents 3 --seeds 0-19 --out DIR
    python -m tests.test_golden --set tests/golden/NAME DIR/records.jsonl

A planner bundled after a set was recorded, and only recordable on another machine class,
is in the newer sets only: on a machine of an older set its episodes are skipped with that
reason: the one-step `aid-onestep` and `aid-fast`, `aid-search` and `aid-search-fast` are
recorded in the epyc-haswell-avx2 set only, the machine class they were trained on (their
teacher, `aid-ddim`, is in every set); `aid-reward`, trained on an AMD EPYC with AVX-512,
and `aid` since its block walks one waypoint a decision (2026-12-25, recorded where it was
chosen) are in the epyc-avx512 set only, which holds the planners without a network, the
paper's `diffusion` rows, `aid` and `aid-reward`; so is `cem`, named after those sets were
recorded (`shoot`'s cross-entropy settings that run beside `aid`).

The default run checks a few cheap episodes of every planner; the rest are slow tests.
"""

import functools
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from belief_service.core.scenario import Scenario
from launcher.benches.bench import run_one

HERE = Path(__file__).parent / "golden"
OLD_NAME, BENCH_NAME = "diffusion_3agents_seeds0-4.json", "bench_3agents_seeds0-19.json"
SETS = [HERE] + sorted(p for p in HERE.iterdir() if p.is_dir())  # the reference set first
OLD = json.loads((HERE / OLD_NAME).read_text())
BENCH_FILE = HERE / BENCH_NAME
BENCH = json.loads(BENCH_FILE.read_text()) if BENCH_FILE.exists() else {}
# Planners without a network: across machines their traces differ only by rounding.
NO_NETWORK = ("greedy", "random", "rigtree", "rigtree-pm", "rigtree-naive")
FAST = {"greedy": (0, 1, 2), "random": (0, 1, 2), "rigtree": (0,), "rigtree-pm": (0,),
        "diffusion-ft": (1,), "diffusion-im": (0,), "diffusion-im-ft": (0,),
        "intentmaipp": (0,), "aid-fast": (0,), "aid-onestep": (0,), "aid": (0,),
        "aid-reward": (0,), "aid-search": (0,), "aid-search-fast": (0,), "cem": (0,)}


def golden_entry(rec: dict) -> dict:
    """What the golden file keeps of a bench record."""
    return {"final_trace": rec["final_trace"], "trace_curve": rec["trace_curve"],
            "paths": rec["paths"]}


def load_set(directory: Path) -> tuple[dict, dict]:
    return (json.loads((directory / BENCH_NAME).read_text()),
            json.loads((directory / OLD_NAME).read_text()))


@functools.cache
def machine_set() -> Path | None:
    """The golden set recorded on a machine that computes as this one does: the one whose
    `greedy` seed-0 episode this machine reproduces bit for bit; None if none does."""
    probe = golden_entry(run_one("greedy", 3, 0, Scenario(agents=3).model_dump()))
    return next((d for d in SETS if load_set(d)[0].get("greedy/0") == probe), None)


def against(spec: str) -> tuple[dict, dict, bool]:
    """(bench golden, paper-rows golden, exact) for a planner on this machine, or a skip."""
    d = machine_set()
    if d is not None:
        bench, old = load_set(d)
        if any(key.split("/")[0] == spec for key in bench):
            return bench, old, True
        holders = [s.name for s in SETS if any(k.split("/")[0] == spec for k in load_set(s)[0])]
        pytest.skip(f"{spec} was recorded on other machine classes only ({', '.join(holders)}):"
                    f" record it in {d} as tests/test_golden.py says")
    if spec in NO_NETWORK:
        return BENCH, OLD, False
    pytest.skip(f"no golden set matches this machine's arithmetic (greedy seed 0 differs "
                f"from every set in {HERE}); record one as tests/test_golden.py says")


def assert_close(got: dict, want: dict) -> None:
    """Equal up to another machine's rounding (the tolerance is far below any decision)."""
    assert len(got["paths"]) == len(want["paths"])
    for a, b in zip(got["paths"], want["paths"], strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got["trace_curve"], want["trace_curve"], rtol=1e-9)


def slow_unless(fast: bool):
    return [] if fast else [pytest.mark.slow]


OLD_CASES = [pytest.param(spec, seed, marks=slow_unless(seed == 0))
             for spec in ("diffusion", "diffusion-ft") for seed in range(5)]


@pytest.mark.parametrize(("spec", "seed"), OLD_CASES)
def test_paper_rows_unchanged(spec, seed):
    _, old, _ = against(spec)
    rec = run_one(spec, 3, seed, Scenario(agents=3).model_dump())
    want = old[f"{spec}/{seed}"]
    assert len(rec["paths"]) == len(want["paths"])
    for got, expected in zip(rec["paths"], want["paths"], strict=True):
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    assert rec["final_trace"] == pytest.approx(want["final_trace"], rel=1e-9)


# Every episode of any set; a planner bundled after a set was recorded is in newer sets only.
ALL_KEYS = sorted({key for d in SETS for key in load_set(d)[0]},
                  key=lambda k: (k.split("/")[0], int(k.split("/")[1])))
BENCH_CASES = [pytest.param(*key.split("/"), marks=slow_unless(
    int(key.split("/")[1]) in FAST.get(key.split("/")[0], ()))) for key in ALL_KEYS]


def test_golden_covers_every_planner():
    from agent_node.planners import NAMES

    assert {key.split("/")[0] for key in ALL_KEYS} == set(NAMES)
    for d in SETS:  # a set holds whole planners (seeds 0-19) and says where it ran
        bench, old = load_set(d)
        planners = {key.split("/")[0] for key in bench}
        assert set(bench) == {f"{p}/{s}" for p in planners for s in range(20)}, d
        assert planners >= set(NO_NETWORK) and set(old) == set(OLD), d
        if d != HERE:
            assert json.loads((d / "machine.json").read_text())["recorded"], d


@pytest.mark.parametrize(("spec", "seed"), BENCH_CASES)
def test_bench_trace_bit_identical(spec, seed):
    bench, _, exact = against(spec)
    got = golden_entry(run_one(spec, 3, int(seed), Scenario(agents=3).model_dump()))
    if exact:  # JSON floats round-trip exactly: equality is bit-identity
        assert got == bench[f"{spec}/{seed}"]
    else:
        assert_close(got, bench[f"{spec}/{seed}"])


def write_golden(records: list[Path], directory: Path = HERE) -> None:
    """Update a set from bench records: the 3-agent episodes of seeds 0-19 into its bench
    file, those of `diffusion` and `diffusion-ft` on seeds 0-4 into its paper-rows file."""
    bench_file, old_file = directory / BENCH_NAME, directory / OLD_NAME
    bench = json.loads(bench_file.read_text()) if bench_file.exists() else {}
    old = json.loads(old_file.read_text()) if old_file.exists() else {}
    for path in records:
        for line in path.read_text().splitlines():
            rec = json.loads(line)
            key = f"{rec['planner']}/{rec['seed']}"
            if rec["agents"] != 3 or rec["seed"] > 19:
                continue
            bench[key] = golden_entry(rec)
            if key in OLD:
                old[key] = {"final_trace": rec["final_trace"], "paths": rec["paths"]}
    order = lambda kv: (kv[0].split("/")[0], int(kv[0].split("/")[1]))  # noqa: E731
    directory.mkdir(parents=True, exist_ok=True)
    bench_file.write_text(json.dumps(dict(sorted(bench.items(), key=order))) + "\n")
    if directory != HERE:  # the reference's paper rows stay as first recorded
        old_file.write_text(json.dumps(dict(sorted(old.items(), key=order))) + "\n")
        (directory / "machine.json").write_text(json.dumps(this_machine(), indent=2) + "\n")


def this_machine() -> dict:
    """What a set was recorded on: enough for a person to tell machine classes apart."""
    import platform
    import time

    import scipy
    import torch

    cpu = Path("/proc/cpuinfo")
    fields = {k.strip(): v for k, v in (ln.split(":", 1) for ln in cpu.read_text().splitlines()
                                         if ":" in ln)} if cpu.exists() else {}
    out = {"recorded": time.strftime("%Y-%m-%d", time.gmtime()),
           "cpu": " ".join(fields.get(k, "").strip() for k in ("vendor_id", "model name")).strip()
           or platform.processor(),
           "machine": platform.machine(), "numpy": np.__version__, "scipy": scipy.__version__,
           "torch": torch.__version__,
           "torch_cpu_capability": torch.backends.cpu.get_cpu_capability()}
    try:  # the BLAS kernels OpenBLAS picked at run time, where threadpoolctl is installed
        from threadpoolctl import threadpool_info

        out["blas"] = [{k: i.get(k) for k in ("internal_api", "version", "architecture")}
                       for i in threadpool_info()]
    except ImportError:
        pass
    return out


if __name__ == "__main__":
    args = sys.argv[1:]
    target = HERE
    if args[:1] == ["--set"]:
        target, args = Path(args[1]), args[2:]
    write_golden([Path(p) for p in args], target)
