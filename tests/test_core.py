"""The foundation: field, GP, metric, engine and planners, against independent checks."""

from __future__ import annotations

import csv
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agent_node.core.episode import run_episode
from agent_node.core.intent import INTENT_FLOOR, fit_intent, fuse_intents
from agent_node.core.planner import measurement_points
from agent_node.planners import make_planner, parse_spec
from belief_service.core.field import Environment, GaussianField, grid_points
from belief_service.core.gp import GP, dense_posterior, matern32
from belief_service.core.metric import (
    covariance_trace,
    predicted_trace_naive,
    predicted_traces,
    with_virtual,
)
from belief_service.core.scenario import Scenario, parse_seeds

LS, NOISE = 0.25, 1e-6


def random_gp(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    grid = grid_points(30)
    X = rng.uniform(size=(n, 2))
    y = rng.normal(size=n)
    gp = GP(grid, LS, NOISE)
    for i in range(0, n, 3):
        gp.add(X[i:i + 3], y[i:i + 3])
    return gp, X, y, grid


def test_gp_matches_dense_exact_solve():
    gp, X, y, grid = random_gp(40)
    K = matern32(X, X, LS) + NOISE * np.eye(len(X))
    Ks = matern32(X, grid, LS)
    mean = Ks.T @ np.linalg.solve(K, y)
    var = 1.0 - np.sum(Ks * np.linalg.solve(K, Ks), axis=0)
    np.testing.assert_allclose(gp.grid_mean, mean, atol=1e-8)
    np.testing.assert_allclose(gp.grid_var, var, atol=1e-8)
    P = np.random.default_rng(1).uniform(size=(17, 2))
    m, v = gp.predict(P)
    m2, v2 = dense_posterior(X, y, P, LS, NOISE)
    np.testing.assert_allclose(m, m2, atol=1e-8)
    np.testing.assert_allclose(v, v2, atol=1e-8)


def test_incremental_equals_batch_fit():
    inc, X, y, grid = random_gp(30)
    batch = GP(grid, LS, NOISE)
    batch.add(X, y)
    np.testing.assert_allclose(inc.L, batch.L, atol=1e-10)
    np.testing.assert_allclose(inc.grid_mean, batch.grid_mean, atol=1e-10)
    np.testing.assert_allclose(inc.grid_var, batch.grid_var, atol=1e-10)


def test_two_measurements_by_hand():
    # Two points 0.25 apart, query in the middle: r = sqrt(3) * d / l.
    def k(d):
        r = np.sqrt(3.0) * d / LS
        return (1 + r) * np.exp(-r)

    x1, x2, p = np.array([0.25, 0.5]), np.array([0.5, 0.5]), np.array([0.375, 0.5])
    y1, y2 = 1.0, -0.5
    a, b = 1 + NOISE, k(0.25)  # K = [[a, b], [b, a]], inverse by the 2x2 formula
    det = a * a - b * b
    kp = k(0.125)
    w1 = (a * kp - b * kp) / det  # both weights equal: p is equidistant
    mean = w1 * y1 + w1 * y2
    var = 1 - (kp * (a * kp - b * kp) + kp * (-b * kp + a * kp)) / det
    gp = GP(grid_points(5), LS, NOISE)
    gp.add(np.array([x1]), [y1])
    gp.add(np.array([x2]), [y2])
    m, v = gp.predict(p[None])
    assert m[0] == pytest.approx(mean, abs=1e-12)
    assert v[0] == pytest.approx(var, abs=1e-12)


def test_kernel_is_bit_identical_to_the_broadcast_form():
    # matern32 computes per coordinate for speed; every bench trace in tests/golden was
    # recorded with the (n, m, 2) broadcast form, so the two must agree bit for bit, also
    # at zero distance and for points that share a coordinate.
    rng = np.random.default_rng(7)
    a = np.vstack([rng.random((300, 2)), grid_points(5), [[0.5, 0.1], [0.5, 0.9]]])
    b = np.vstack([grid_points(30), rng.random((50, 2)), a[:7]])
    for ls, pv in ((LS, 1.0), (0.1, 2.5)):
        d = a[:, None, :] - b[None, :, :]
        r = np.sqrt(3.0) * np.sqrt(np.einsum("ijk,ijk->ij", d, d)) / ls
        assert np.array_equal(matern32(a, b, ls, pv), pv * (1.0 + r) * np.exp(-r))


def test_the_in_place_solve_is_scipys_bit_for_bit():
    """core/lapack.py: scipy's LAPACK routine on a factor inside a larger buffer gives
    solve_triangular's bits on the contiguous copy, for every shape a GP solves."""
    from scipy.linalg import solve_triangular

    from belief_service.core.lapack import solve_lower_rows

    rng = np.random.default_rng(8)
    for n, k, cap in ((1, 1, 1), (2, 5, 9), (37, 1, 64), (300, 64, 512), (513, 2, 600)):
        A = rng.normal(size=(n, n))
        L = np.linalg.cholesky(A @ A.T + n * np.eye(n))
        buf = np.full((cap, cap), np.nan)  # the unused part must not be read
        buf[:n, :n] = np.tril(L)
        for B in (rng.normal(size=(n, k)), rng.normal(size=n)):
            want = solve_triangular(np.tril(L), B, lower=True, check_finite=False)
            got = solve_lower_rows(buf[:n, :n], B)
            assert got.shape == want.shape and got.strides == want.strides
            np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="row-major"):
        solve_lower_rows(np.asfortranarray(np.eye(3)), np.ones(3))
    with pytest.raises(ValueError, match="square"):
        solve_lower_rows(np.eye(3)[:, :2], np.ones(3))
    with pytest.raises(ValueError, match="rows"):
        solve_lower_rows(np.eye(3), np.ones(2))


@pytest.mark.parametrize("mode", ["zero", "mean"])
def test_vectorised_predicted_trace_equals_naive_refit(mode):
    gp, X, y, grid = random_gp(24, seed=3)
    y = np.abs(y)  # field-like values so the interest area is neither empty nor full
    gp = GP(grid, LS, NOISE)
    gp.add(X, y)
    rng = np.random.default_rng(4)
    peers = rng.uniform(size=(5, 2))
    cands = rng.uniform(size=(12, 4, 2))
    cands[3] = cands[2]  # shared points exercise the de-duplication
    base = with_virtual(gp, peers, mode)
    fast = predicted_traces(base, cands, 0.4, 1.0, mode)
    pv = np.zeros(len(peers)) if mode == "zero" else gp.predict(peers)[0]
    Xp, yp = np.vstack([X, peers]), np.concatenate([y, pv])
    naive = [predicted_trace_naive(Xp, yp, c, grid, LS, NOISE, 0.4, 1.0, mode) for c in cands]
    np.testing.assert_allclose(fast, naive, atol=1e-8)
    if mode == "mean":  # scored on the grid points that can still be of interest only
        from belief_service.core.metric import _traces_on, high_interest

        eager = base.gp()  # the belief conditioned on the peers, as a copy
        assert not high_interest(eager.grid_mean, eager.grid_var, 0.4, 1.0).all()
        whole = _traces_on(eager, cands, np.ones((12, 4), bool), mode, 0.4, 1.0, None)
        np.testing.assert_allclose(fast, whole, rtol=1e-14, atol=0)
    # Padding: a candidate of 2 points padded to 4 scores like the 2-point candidate.
    mask = np.ones((12, 4), bool)
    mask[5, 2:] = False
    padded = predicted_traces(base, cands, 0.4, 1.0, mode, mask)
    short = predicted_trace_naive(Xp, yp, cands[5, :2], grid, LS, NOISE, 0.4, 1.0, mode)
    assert padded[5] == pytest.approx(short, abs=1e-8)


def test_trace_starts_at_900():
    gp = GP(grid_points(30), LS, NOISE)
    assert covariance_trace(gp, 0.4, 1.0) == pytest.approx(900.0)


def test_field_statistics():
    sc = Scenario()
    counts = set()
    for seed in range(40):
        env = Environment.make(sc, seed)
        n = len(env.truth.means)
        counts.add(n)
        assert 8 <= n <= 12
        assert env.measure(env.grid).max() == pytest.approx(1.0)
        assert ((env.start >= 0) & (env.start <= 1)).all()
        sd = np.sqrt(np.sqrt(env.truth.variances))  # effective std v^(1/4)
        assert ((sd > 0.083) & (sd < 0.12)).all()
    assert counts == set(range(8, 13))
    assert isinstance(Environment.make(sc, 0).truth, GaussianField)


def test_roadmap_is_seeded_and_holds_the_start():
    sc = Scenario()
    a, b = Environment.make(sc, 7), Environment.make(sc, 7)
    assert a.roadmap.nodes.shape == (201, 2)
    assert a.roadmap.neighbors.shape == (201, 20)
    np.testing.assert_array_equal(a.roadmap.nodes, b.roadmap.nodes)
    np.testing.assert_array_equal(a.roadmap.nodes[-1], a.start)
    assert not (a.roadmap.neighbors == np.arange(201)[:, None]).any()


def test_measurement_points_carry_the_residual():
    pts = measurement_points(np.zeros(2), np.array([[0.25, 0.0]]), 0.05, 0.1)
    np.testing.assert_allclose(pts[:, 0], [0.05, 0.15, 0.25])
    assert len(measurement_points(np.zeros(2), np.array([[0.05, 0.0]]), 0.0, 0.1)) == 0


@pytest.mark.parametrize("spec", ["rigtree", "rigtree-pm", "greedy", "random"])
def test_budget_is_spent_exactly_and_nobody_leaves_the_square(spec):
    sc = Scenario(agents=3, budget=1.05)
    for seed in (0, 1, 2):
        rec = run_episode(sc, seed, [make_planner(spec) for _ in range(3)]).record
        for path in rec["paths"]:
            p = np.array(path)
            assert ((p >= 0.0) & (p <= 1.0)).all(), spec
            length = np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
            assert length == pytest.approx(1.05, abs=1e-9)
        m = np.array(rec["measurements"])
        assert ((m[:, 1:3] >= 0) & (m[:, 1:3] <= 1)).all()
        # 10 measurements per agent over 1.05 (none at the start point).
        assert np.bincount(m[:, 0].astype(int)).tolist() == [10, 10, 10]
        assert not rec["stuck_agents"]


def test_rigtree_takes_30_measurements_per_agent():
    rec = run_episode(Scenario(agents=3), 5, [make_planner("rigtree") for _ in range(3)]).record
    assert np.bincount(np.array(rec["measurements"])[:, 0].astype(int)).tolist() == [30] * 3
    assert rec["final_trace"] < rec["trace_curve"][0][1] == pytest.approx(900.0)


def test_event_order_least_distance_first_ties_to_lower_id():
    rec = run_episode(Scenario(agents=3, budget=0.8), 1,
                      [make_planner("rigtree") for _ in range(3)]).record
    keys = [(round(d["distance"], 9), d["agent"]) for d in rec["decisions"]]
    assert keys == sorted(keys)
    assert [d["agent"] for d in rec["decisions"][:3]] == [0, 1, 2]


def test_seeded_episode_reproduces_exactly():
    sc = Scenario(agents=3, budget=1.0)
    runs = [run_episode(sc, 11, [make_planner("rigtree") for _ in range(3)]).record
            for _ in range(2)]
    for key in ("final_trace", "trace_curve", "paths", "measurements", "intents"):
        assert runs[0][key] == runs[1][key]


def test_naive_rigtree_makes_the_same_decisions():
    sc = Scenario(agents=2, budget=0.6)
    fast = run_episode(sc, 3, [make_planner("rigtree") for _ in range(2)]).record
    slow = run_episode(sc, 3, [make_planner("rigtree-naive") for _ in range(2)]).record
    assert fast["paths"] == slow["paths"]
    assert fast["final_trace"] == pytest.approx(slow["final_trace"], abs=1e-6)


def test_intent_fit_and_fusion():
    one = fit_intent(np.array([[0.3, 0.4]]))
    np.testing.assert_allclose(one.cov, INTENT_FLOOR * np.eye(2))
    pts = np.array([[0.0, 0.0], [0.2, 0.0]])
    it = fit_intent(pts)
    np.testing.assert_allclose(it.cov, np.diag([0.01, 0.0]) + INTENT_FLOOR * np.eye(2))
    nodes = np.random.default_rng(0).uniform(size=(50, 2))
    fused = fuse_intents(nodes, [it, one])
    assert fused.max() == pytest.approx(1.0) and fused.min() >= 0
    assert (fuse_intents(nodes, []) == 0).all()


def test_seed_grammar():
    assert parse_seeds("0-3,42") == [0, 1, 2, 3, 42]
    assert parse_seeds("7") == [7]
    for bad in ["", "3-1", "a", "1,,2", "-1", "1-2,2"]:
        with pytest.raises(ValueError):
            parse_seeds(bad)


def test_planner_specs():
    assert parse_spec("diffusion:/tmp/x") == ("diffusion", "/tmp/x")
    for bad in ["nope", "rigtree:/x", "diffusion:"]:
        with pytest.raises(ValueError):
            parse_spec(bad)


def cli(*args):
    return subprocess.run([sys.executable, "-m", "launcher.cli", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("args,flag", [
    (["--planners", "nope"], "--planners"),
    (["--agents", "0"], "--agents"),
    (["--seeds", "1-x"], "--seeds"),
    (["--budget", "-1"], "--budget"),
])
def test_bad_cli_input_is_one_line_naming_the_argument(args, flag):
    r = cli("bench", "--seeds", "0", *args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0], r.stderr


def test_bench_writes_records_and_summary(tmp_path):
    r = cli("bench", "--planners", "greedy,random", "--agents", "2", "--seeds", "0-2",
            "--budget", "0.4", "--workers", "1", "--baseline", "random", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    recs = [json.loads(line) for line in (tmp_path / "records.jsonl").read_text().splitlines()]
    assert len(recs) == 6
    need = {"seed", "planner", "agents", "scenario", "final_trace", "wall_time_s", "decisions",
            "trace_curve", "paths", "intents", "measurements"}
    assert need <= set(recs[0])
    assert recs[0]["scenario"]["noise_var"] == 1e-6
    with open(tmp_path / "episodes.csv") as f:  # the compact table: the same traces, exactly
        rows = list(csv.DictReader(f))
    assert [(r["planner"], int(r["seed"]), float(r["final_trace"])) for r in rows] == [
        (r["planner"], r["seed"], r["final_trace"]) for r in recs]
    assert [int(r["decisions"]) for r in rows] == [len(r["decisions"]) for r in recs]
    meta = json.loads((tmp_path / "bench.json").read_text())
    assert meta["threads"]["per_worker"] == 1
    row = next(r for r in meta["summary"]["rows"] if r["planner"] == "greedy")
    assert row["vs_baseline"]["seeds"] == 3
    lo, hi = row["vs_baseline"]["trace_diff_ci95"]
    assert lo <= row["vs_baseline"]["trace_diff_mean"] <= hi


def test_bench_resume_keeps_what_ran_and_runs_the_rest(tmp_path):
    """A bench stopped part-way (its last line torn) resumes: the kept episodes are not run
    again (their records come back byte for byte), the rest run, and the table equals an
    uninterrupted run's."""
    args = ["bench", "--planners", "greedy,random", "--agents", "2", "--seeds", "0-2",
            "--budget", "0.4", "--workers", "1"]
    full, part = tmp_path / "full", tmp_path / "part"
    assert cli(*args, "--out", str(full)).returncode == 0
    lines = (full / "records.jsonl").read_text().splitlines()
    kept = [ln for ln in lines if json.loads(ln)["planner"] == "greedy"]
    part.mkdir()
    (part / "records.partial.jsonl").write_text("\n".join(kept) + "\n" + lines[-1][:40])
    r = cli(*args, "--out", str(part), "--resume")
    assert r.returncode == 0, r.stderr
    got = (part / "records.jsonl").read_text().splitlines()
    assert [ln for ln in got if json.loads(ln)["planner"] == "greedy"] == kept
    assert [json.loads(ln)["final_trace"] for ln in got] == [
        json.loads(ln)["final_trace"] for ln in lines]
    assert json.loads((part / "bench.json").read_text())["resumed_records"] == 3
    assert not (part / "records.partial.jsonl").exists()


def test_bench_resume_refuses_records_of_another_bench(tmp_path):
    args = ["bench", "--planners", "greedy", "--agents", "2", "--seeds", "0", "--workers", "1",
            "--out", str(tmp_path)]
    assert cli(*args, "--budget", "0.4").returncode == 0
    before = (tmp_path / "records.jsonl").read_text()
    r = cli(*args, "--budget", "0.5", "--resume")
    assert r.returncode == 2 and "--resume" in r.stderr and "scenario" in r.stderr, r.stderr
    r = cli("bench", "--planners", "random", "--agents", "2", "--seeds", "0", "--budget", "0.4",
            "--out", str(tmp_path), "--resume")
    assert r.returncode == 2 and "'greedy' at 2 agents, seed 0" in r.stderr, r.stderr
    assert (tmp_path / "records.jsonl").read_text() == before  # nothing lost
    r = cli("bench", "--seeds", "0", "--resume")
    assert r.returncode == 2 and "--out" in r.stderr


def test_bench_seeds_for_gives_one_planner_fewer_seeds(tmp_path):
    """A slow baseline timed on a few seeds: its episodes run on those only, the others on
    all, the pairs are over the shared seeds, and a bad item names --seeds-for."""
    args = ["bench", "--planners", "greedy,random", "--agents", "2", "--seeds", "0-2",
            "--budget", "0.4", "--workers", "1", "--baseline", "greedy"]
    r = cli(*args, "--seeds-for", "random=1", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    recs = [json.loads(ln) for ln in (tmp_path / "records.jsonl").read_text().splitlines()]
    assert sorted((r["planner"], r["seed"]) for r in recs) == [
        ("greedy", 0), ("greedy", 1), ("greedy", 2), ("random", 1)]
    meta = json.loads((tmp_path / "bench.json").read_text())
    assert meta["seeds_for"] == {"random": [1]}
    row = next(r for r in meta["summary"]["rows"] if r["planner"] == "random")
    assert row["episodes"] == 1 and row["vs_baseline"]["seeds"] == 1
    for item, why in [("random=5", "[5] are not among --seeds"),
                      ("rigtree=0", "not among --planners"), ("random", "PLANNER=SEEDS")]:
        r = cli(*args, "--seeds-for", item)
        assert r.returncode == 2 and "--seeds-for" in r.stderr and why in r.stderr, r.stderr


FAULTS = """
import resource, sys
import numpy as np
if sys.argv[1] == "tuned":
    from belief_service.transport.supervise import keep_freed_memory
    assert keep_freed_memory()
x = np.random.default_rng(0).random((256, 900))  # a 1.8 MB array: the scoring's kernel size
np.exp(x - 0.5)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    np.exp(x - 0.5)  # a temporary and a result, freed at once
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="tunes glibc's malloc: glibc only")
def test_freed_memory_is_kept_for_reuse():
    # Untuned, glibc returns each freed multi-MB block to the kernel and the next one faults
    # its pages in again (hundreds of faults a call); tuned, the blocks are reused.
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    root = Path(__file__).resolve().parent.parent
    faults = {mode: int(subprocess.run([sys.executable, "-c", FAULTS, mode], env=env, cwd=root,
                                       capture_output=True, text=True, check=True).stdout)
              for mode in ("plain", "tuned")}
    assert faults["plain"] > 50 * 200, faults
    assert faults["tuned"] < 50 * 20, faults


def test_children_inherit_the_allocator_settings_and_a_users_value_wins(monkeypatch):
    from belief_service.transport import supervise

    monkeypatch.setenv("MALLOC_TOP_PAD_", "4096")
    assert supervise.child_env()["MALLOC_TOP_PAD_"] == "4096"
    assert supervise.child_env()["MALLOC_TRIM_THRESHOLD_"] == str(256 << 20)
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    supervise.keep_freed_memory()
    assert os.environ["MALLOC_TRIM_THRESHOLD_"] == str(256 << 20)
    assert os.environ["MALLOC_TOP_PAD_"] == "4096"


POOL_SCRIPT = """
import os, sys, time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from belief_service.transport.supervise import init_worker

def worker_pid():
    return os.getpid()

if __name__ == "__main__":
    with ProcessPoolExecutor(1, mp_context=get_context("spawn"), initializer=init_worker) as pool:
        print(pool.submit(worker_pid).result(), flush=True)
        pool.submit(time.sleep, 60)
        time.sleep(60)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_pool_workers_die_with_a_killed_parent(tmp_path):
    script = tmp_path / "pool.py"
    script.write_text(POOL_SCRIPT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parents[1])
    worker = int(parent.stdout.readline())
    parent.kill()  # SIGKILL: no cleanup of its own runs
    parent.wait()
    for _ in range(100):
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    os.kill(worker, 9)
    raise AssertionError("the pool worker outlived its killed parent")


def test_costbench_measures_fits_and_plots(tmp_path, capsys):
    from launcher.benches.costbench import main
    from launcher.recording.plot import plot_bench

    main(["--planners", "greedy", "--agents", "1,2", "--budgets", "0.5,1", "--seeds", "100",
          "--scoring", "fast,reference", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "costbench.json").read_text())
    assert len(data["rows"]) == 2 * 2 * 2 and data["threads"] == 1
    assert {(c["axis"], c["scoring"]) for c in data["curves"]} == {
        ("agents", "fast"), ("agents", "reference"), ("budget", "fast"), ("budget", "reference")}
    for c in data["curves"]:
        assert len(c["x"]) == 2 and min(c["decision_ms"]) > 0 and np.isfinite(c["fit"]["b"])
        assert "score" in c["parts_ms"]
    png = plot_bench(tmp_path)
    assert png.name == "costbench.png" and png.stat().st_size > 0
    with pytest.raises(SystemExit):
        main(["--scoring", "slow", "--out", str(tmp_path)])
    assert "--scoring" in capsys.readouterr().err
