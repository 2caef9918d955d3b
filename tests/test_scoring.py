"""The fast scoring path against the earlier one and an independent refit, and the bound
it prunes grid points with (belief_service/core/scoring.py, docs/SCORING.md).

Tolerance: every trace within 1e-9 (absolute; a trace is at most 900) of the earlier path,
measured differences being 1e-13 relative or less, and the same best candidate wherever the
earlier path's best leads the runner-up by more than that.
"""

from __future__ import annotations

import numpy as np
import pytest

from belief_service.core.field import grid_points
from belief_service.core.gp import GP, matern32, matern32_blocks
from belief_service.core.metric import (
    PRUNE_MARGIN,
    SCORING_ENV,
    VirtualBelief,
    high_interest,
    predicted_trace_naive,
    predicted_traces,
    with_virtual,
)
from belief_service.core.scoring import zero_mode_keep

LS, NOISE, TOL = 0.25, 1e-6, 1e-9


def belief(n: int, seed: int, scale: float = 1.0) -> GP:
    """A belief of n field-like measurements (so the interest area is neither empty nor
    full), added a few at a time as an episode adds them."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(size=(n, 2))
    y = scale * np.abs(rng.normal(size=n))
    gp = GP(grid_points(30), LS, NOISE)
    for i in range(0, n, 3):
        gp.add(X[i:i + 3], y[i:i + 3])
    return gp


def both(monkeypatch, gp, peers, cands, mode, mask=None, mu_th=0.4, beta=1.0):
    """(fast, earlier) traces of the same call."""
    fast = predicted_traces(with_virtual(gp, peers, mode), cands, mu_th, beta, mode, mask)
    monkeypatch.setenv(SCORING_ENV, "reference")
    ref = predicted_traces(with_virtual(gp, peers, mode), cands, mu_th, beta, mode, mask)
    monkeypatch.delenv(SCORING_ENV)
    return fast, ref


def assert_same_scores(fast, ref):
    np.testing.assert_allclose(fast, ref, rtol=0, atol=TOL)
    order = np.sort(ref)
    if len(ref) > 1 and order[1] - order[0] > TOL:
        assert np.argmin(fast) == np.argmin(ref)


@pytest.mark.parametrize("mode", ["zero", "mean"])
@pytest.mark.parametrize(("n", "p", "seed"), [(0, 0, 1), (0, 7, 2), (30, 0, 3), (45, 12, 4),
                                               (120, 30, 5)])
def test_fast_equals_earlier_path_with_padding(monkeypatch, mode, n, p, seed):
    gp = belief(n, seed)
    rng = np.random.default_rng(100 + seed)
    peers = rng.uniform(size=(p, 2))
    C, m = 24, 8
    start = rng.uniform(size=2)
    cands = np.clip(start + np.cumsum(rng.normal(scale=0.08, size=(C, m, 2)), axis=1), 0, 1)
    cands[3] = cands[2]  # a repeated candidate: shared points, an exact tie
    mask = np.ones((C, m), bool)
    mask[5, 3:] = False  # padded: beyond a budget
    mask[6, 1:] = False
    fast, ref = both(monkeypatch, gp, peers, cands, mode, mask)
    assert_same_scores(fast, ref)
    assert fast[2] == fast[3]


@pytest.mark.parametrize("mode", ["zero", "mean"])
def test_fast_equals_a_fresh_refit(mode):
    """An independent check: a dense GP fit on everything, one candidate at a time."""
    gp = belief(36, 7)
    rng = np.random.default_rng(8)
    peers = rng.uniform(size=(6, 2))
    cands = rng.uniform(size=(10, 4, 2))
    mask = np.ones((10, 4), bool)
    mask[4, 2:] = False
    fast = predicted_traces(with_virtual(gp, peers, mode), cands, 0.4, 1.0, mode, mask)
    pv = np.zeros(len(peers)) if mode == "zero" else gp.predict(peers)[0]
    Xp, yp = np.vstack([gp.X, peers]), np.concatenate([gp.y, pv])
    naive = [predicted_trace_naive(Xp, yp, c[k], gp.grid, LS, NOISE, 0.4, 1.0, mode)
             for c, k in zip(cands, mask, strict=True)]
    np.testing.assert_allclose(fast, naive, atol=1e-8)


def test_peers_valued_otherwise_than_the_candidates(monkeypatch):
    """Peers at value 0 move the mean, so the interest area cannot be cut before them."""
    gp = belief(40, 9)
    rng = np.random.default_rng(10)
    peers, cands = rng.uniform(size=(8, 2)), rng.uniform(size=(12, 5, 2))
    fast = predicted_traces(with_virtual(gp, peers, "zero"), cands, 0.4, 1.0, "mean")
    monkeypatch.setenv(SCORING_ENV, "reference")
    ref = predicted_traces(with_virtual(gp, peers, "zero"), cands, 0.4, 1.0, "mean")
    assert_same_scores(fast, ref)


def test_virtual_belief_is_lazy_cached_and_refuses_a_changed_belief(monkeypatch):
    gp = belief(20, 11)
    peers = np.array([[0.2, 0.3], [0.25, 0.35]])
    vb = with_virtual(gp, peers, "mean")
    assert isinstance(vb, VirtualBelief) and vb.belief is gp  # no copy
    cands = np.random.default_rng(12).uniform(size=(6, 3, 2))
    first = predicted_traces(vb, cands, 0.4, 1.0, "mean")
    assert len(vb._peers) == 1  # the peers' block, kept for the next call
    assert np.array_equal(predicted_traces(vb, cands, 0.4, 1.0, "mean"), first)
    eager = vb.gp()
    assert eager.n == gp.n + 2 and gp.n == 20
    monkeypatch.setenv(SCORING_ENV, "reference")
    assert isinstance(with_virtual(gp, peers, "mean"), GP)
    monkeypatch.delenv(SCORING_ENV)
    gp.add(np.array([[0.9, 0.9]]), np.array([0.5]))
    with pytest.raises(ValueError, match="belief changed"):
        predicted_traces(vb, cands, 0.4, 1.0, "mean")
    with pytest.raises(ValueError, match="virtual value mode"):
        with_virtual(gp, peers, "median")
    with pytest.raises(ValueError, match="finite"):
        with_virtual(gp, np.array([[np.nan, 0.0]]), "mean")


def exact_zero_mode(gp: GP, cands: np.ndarray, mu_th: float, beta: float):
    """Per candidate and grid point: (mean after, variance after) with values 0, dense."""
    means, vars_ = [], []
    for c in cands:
        X, y = np.vstack([gp.X, c]), np.concatenate([gp.y, np.zeros(len(c))])
        K = matern32(X, X, LS) + NOISE * np.eye(len(X))
        Ks = matern32(X, gp.grid, LS)
        sol = np.linalg.solve(K, np.column_stack([y, Ks]))
        means.append(Ks.T @ sol[:, 0])
        vars_.append(1.0 - np.einsum("ij,ij->j", Ks, sol[:, 1:]))
    return np.array(means), np.array(vars_)


def whitened(gp: GP, cands: np.ndarray) -> np.ndarray:
    """z of each candidate: its points' whitened residual from value 0 (as scoring.py)."""
    out = []
    for c in cands:
        V = gp.cross(c)
        S = matern32(c, c, LS) - V.T @ V + NOISE * np.eye(len(c))
        out.append(np.linalg.solve(np.linalg.cholesky(S), -(V.T @ gp.w)))
    return np.array(out)


CORNERS = np.array([[[0.0, 0.0], [0.0, 0.05], [0.05, 0.0]],
                    [[1.0, 1.0], [0.95, 1.0], [1.0, 0.95]],
                    [[0.0, 1.0], [0.0, 0.95], [0.05, 1.0]],
                    [[1.0, 0.0], [1.0, 0.05], [0.95, 0.0]]])


@pytest.mark.parametrize("layout", ["corners", "on_measurements", "random"])
@pytest.mark.parametrize("beta", [0.0, 1.0, 3.0])
def test_zero_mode_bound_holds(layout, beta):
    """mean after + beta sigma after <= the bound, at every grid point and candidate:
    candidates in the map's corners, on top of measurements, anywhere."""
    gp = belief(40, 13, scale=0.6)
    rng = np.random.default_rng(14)
    if layout == "corners":
        cands = CORNERS
    elif layout == "on_measurements":
        cands = gp.X[:12].reshape(4, 3, 2) + 1e-4
    else:
        cands = rng.uniform(size=(6, 3, 2))
    mean, var = exact_zero_mode(gp, cands, 0.4, beta)
    z = whitened(gp, cands)
    zmax = np.sqrt((z ** 2).sum(axis=1).max())
    bound = gp.grid_mean + np.sqrt(np.maximum(gp.grid_var, 0)) * (zmax + beta)
    after = mean + beta * np.sqrt(np.maximum(var, 0.0))
    assert (after <= bound[None, :] + 1e-9).all()
    # and what it prunes scores 0 for every candidate, by the dense refit
    keep = zero_mode_keep(gp.grid_mean, gp.grid_var, z, 0.4, beta)
    assert not (after[:, ~keep] >= 0.4).any()


def test_zero_mode_keeps_a_point_just_at_the_threshold(monkeypatch):
    """A grid point whose bound sits exactly on mu_th is kept; one PRUNE_MARGIN and a bit
    below it goes, and the scores stay those of the earlier path either way."""
    gp = belief(40, 15, scale=0.6)
    cands = CORNERS
    z = whitened(gp, cands)
    zmax = np.sqrt((z ** 2).sum(axis=1).max())
    bound = gp.grid_mean + np.sqrt(np.maximum(gp.grid_var, 0)) * (zmax + 1.0)
    g = int(np.argsort(bound)[len(bound) // 10])  # a low one: most others above it
    keep_at = zero_mode_keep(gp.grid_mean, gp.grid_var, z, bound[g], 1.0)
    assert keep_at[g]
    above = bound[g] + 2 * PRUNE_MARGIN
    keep_above = zero_mode_keep(gp.grid_mean, gp.grid_var, z, above, 1.0)
    assert not keep_above[g] and keep_above.sum() < len(bound)
    for mu_th in (bound[g], above):
        fast, ref = both(monkeypatch, gp, np.zeros((0, 2)), cands, "zero", mu_th=mu_th)
        assert_same_scores(fast, ref)


def test_mean_mode_prunes_only_points_of_no_interest():
    """In `mean` mode the pruned grid points are those of no interest now: the dense refit
    gives them a zero term for every candidate."""
    gp = belief(40, 16)
    out = ~high_interest(gp.grid_mean, gp.grid_var, 0.4, 1.0)
    assert out.any()
    cands = np.vstack([CORNERS, np.random.default_rng(17).uniform(size=(4, 3, 2))])
    for c in cands:
        X = np.vstack([gp.X, c])
        y = np.concatenate([gp.y, gp.predict(c)[0]])
        K = matern32(X, X, LS) + NOISE * np.eye(len(X))
        Ks = matern32(X, gp.grid, LS)
        sol = np.linalg.solve(K, np.column_stack([y, Ks]))
        after = high_interest(Ks.T @ sol[:, 0], 1.0 - np.einsum("ij,ij->j", Ks, sol[:, 1:]),
                              0.4, 1.0)
        assert not after[out].any()


def test_kernel_blocks_are_bit_identical():
    """The chunked kernel and the per-candidate blocks compute every entry alone, as the
    broadcast form does: the same bits at any size (the golden traces rely on it)."""
    rng = np.random.default_rng(18)
    a, b = rng.uniform(size=(700, 2)), rng.uniform(size=(900, 2))  # many row blocks
    d = a[:, None, :] - b[None, :, :]
    r = np.sqrt(3.0) * np.sqrt(np.einsum("ijk,ijk->ij", d, d)) / LS
    assert np.array_equal(matern32(a, b, LS), (1.0 + r) * np.exp(-r))
    pts = rng.uniform(size=(5, 8, 2))
    blocks = matern32_blocks(pts, LS, 1.7)
    for c in range(5):
        assert np.array_equal(blocks[c], matern32(pts[c], pts[c], LS, 1.7))
    assert matern32(np.zeros((0, 2)), b, LS).shape == (0, 900)


def test_peer_rows_kept_between_decisions_equal_fresh_ones():
    """The peers' rows brought up to date over new measurements (and new points added,
    old ones evicted) equal those solved afresh against the grown belief."""
    from belief_service.core.scoring import PeerRows

    gp = belief(0, 19)
    rows = PeerRows(len(gp.grid))
    rng = np.random.default_rng(20)
    P = rng.uniform(size=(9, 2))
    rows.EVICT_CALLS = 2  # evict soon, so that a later call finds some points gone
    for _ in range(8):
        ap, kpg = rows.rows(gp, P)
        np.testing.assert_allclose(ap, gp.cross(P), rtol=0, atol=1e-9)
        np.testing.assert_allclose(kpg, gp.kernel(P, gp.grid) - gp.cross(P).T @ gp.Vg,
                                   rtol=0, atol=1e-9)
        gp.add(rng.uniform(size=(2, 2)), rng.uniform(size=2))
        P = np.vstack([P[3:], rng.uniform(size=(3, 2)), P[:1]])  # a peer replanned; a repeat
    assert len(rows.index) < 9 + 8 * 3  # some of the 33 points seen were evicted
    other = belief(10, 21)  # another belief: the rows start over
    np.testing.assert_allclose(rows.rows(other, P)[0], other.cross(P), rtol=0, atol=1e-9)


@pytest.mark.parametrize("spec", ["greedy", "rigtree", "rigtree-pm"])
def test_an_episode_decides_alike_on_both_paths(monkeypatch, spec):
    """A 5-agent episode (peers' plans, the kept rows, pruning): every choice the same."""
    from agent_node.core.episode import run_episode
    from agent_node.planners import make_planner
    from belief_service.core.scenario import Scenario

    sc = Scenario(agents=5, budget=1.2)

    def paths():
        return run_episode(sc, 123, [make_planner(spec) for _ in range(5)]).record["paths"]

    fast = paths()
    monkeypatch.setenv(SCORING_ENV, "reference")
    assert paths() == fast


def test_hold_walks_on_along_the_last_plan_while_no_peer_replans_near_it():
    """aid@hold=2: a held decision samples and scores nothing and walks the previous plan's
    rest from where that plan left the agent; at most 2 in a row; hold=0 holds none."""
    from agent_node.core.episode import run_episode
    from agent_node.planners import make_planner, parse_spec
    from belief_service.core.scenario import Scenario

    sc = Scenario(agents=2, budget=1.5)
    plans: dict[int, list] = {0: [], 1: []}
    planners = [make_planner("aid@hold=2") for _ in range(2)]
    walked = planners[0].execute_waypoints  # waypoints a decision walks
    rec = run_episode(sc, 150, planners,
                      on_decision=lambda i, obs, plan: plans[i].append((obs, plan))).record
    held = [(i, k) for i in plans for k, (_, p) in enumerate(plans[i]) if p.info.get("held")]
    assert held, "no decision was held"
    for i, k in held:
        obs, plan = plans[i][k]
        before = plans[i][k - 1][1]
        assert plan.info["evaluations"] == {} and plan.intent is before.intent
        assert np.array_equal(plan.path, before.path[walked:])  # the rest, after the walk
        assert np.allclose(obs.position, before.path[walked - 1])
        assert plan.info["held"] <= 2
    assert rec["final_trace"] < rec["trace_curve"][0][1]
    plain = run_episode(sc, 150, [make_planner("aid") for _ in range(2)]).record
    assert not any("hold" in d["timings"] for d in plain["decisions"])
    with pytest.raises(ValueError, match="hold"):
        parse_spec("aid@hold=-1")
