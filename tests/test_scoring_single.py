"""Single-precision scoring (`precision=single`, docs/SCORING.md "Single precision"): the
candidates' cross-covariance with the grid in float32, everything else in float64.

Tolerance: every trace within 1e-4 (absolute; a trace is at most 900) of the double
path; measured at most 3.2e-5 on these beliefs. Values 0 are refused: there the float32
error flips the interest test (traces moved by up to 3.5%).
"""

from __future__ import annotations

import numpy as np
import pytest

from agent_node.core.episode import run_episode
from agent_node.planners import make_planner
from agent_node.policy.planning import PRECISIONS as PLANNING_PRECISIONS
from agent_node.policy.planning import PlanningConfig, PlanningError
from belief_service.core.metric import PRECISIONS, predicted_traces, with_virtual
from belief_service.core.scenario import Scenario
from tests.test_scoring import belief

TOL = 1e-4


@pytest.mark.parametrize(("n", "p", "seed"), [(0, 0, 1), (0, 7, 2), (30, 0, 3), (45, 12, 4),
                                               (120, 30, 5), (300, 40, 6)])
def test_single_is_within_tolerance_of_double(n, p, seed):
    gp = belief(n, seed)
    rng = np.random.default_rng(seed)
    peers = rng.uniform(size=(p, 2))
    cands = rng.uniform(size=(64, 8, 2))
    cands[:4] = rng.choice([0.0, 1.0], size=(4, 8, 2))  # at the map's corners
    mask = rng.uniform(size=(64, 8)) > 0.2  # padded points among them
    double = predicted_traces(with_virtual(gp, peers, "mean"), cands, 0.4, 1.0, "mean", mask)
    single = predicted_traces(with_virtual(gp, peers, "mean"), cands, 0.4, 1.0, "mean", mask,
                              "single")
    assert single.dtype == np.float64
    np.testing.assert_allclose(single, double, rtol=0, atol=TOL)
    assert not np.array_equal(single, double) or n == 0  # float32 ran: the bits differ


def test_the_float32_kernel_is_within_1e_6_of_float64():
    """The float32 kernel (complex64 points, one np.abs a pair) against the float64 one:
    every entry within 1e-6 of the prior variance (measured: 3e-7 at the default length
    scale 0.25, 6e-7 at 0.1), at the map's corners, on repeated points and for the length
    scales and variances of the scenario families."""
    from belief_service.core.gp import matern32

    rng = np.random.default_rng(7)
    for ls, pv in ((0.25, 1.0), (0.1, 2.0), (0.5, 0.3)):
        a, b = rng.uniform(size=(300, 2)), rng.uniform(size=(500, 2))
        a[:4] = b[:4]  # distance 0
        a[4:8] = rng.choice([0.0, 1.0], size=(4, 2))
        single = matern32(a, b, ls, pv, np.float32)
        assert single.dtype == np.float32 and single.shape == (300, 500)
        np.testing.assert_allclose(single, matern32(a, b, ls, pv), rtol=0, atol=1e-6 * pv)
    assert matern32(np.zeros((0, 2)), b, 0.25, 1.0, np.float32).shape == (0, 500)


def test_single_refuses_zero_values_and_unknown_precisions():
    gp = belief(30, 3)
    cands = np.random.default_rng(0).uniform(size=(8, 8, 2))
    with pytest.raises(ValueError, match="needs virtual values 'mean'"):
        predicted_traces(gp, cands, 0.4, 1.0, "zero", precision="single")
    with pytest.raises(ValueError, match="unknown scoring precision 'half'"):
        predicted_traces(gp, cands, 0.4, 1.0, "mean", precision="half")
    with pytest.raises(PlanningError, match="precision=single needs virtual=mean"):
        PlanningConfig(virtual="zero", precision="single").check_policy(8, 20)
    assert PLANNING_PRECISIONS == PRECISIONS


def test_shoot_with_single_precision_plans_within_the_budget():
    sc = Scenario(agents=2, budget=1.0)
    rec = run_episode(sc, 4, [make_planner("shoot@candidates=16,precision=single")
                              for _ in range(sc.agents)], "s").record
    for path in rec["paths"]:
        pts = np.asarray(path)
        assert ((pts >= 0) & (pts <= 1)).all()
        assert np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() <= sc.budget + 1e-9
