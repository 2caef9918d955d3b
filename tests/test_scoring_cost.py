"""What the scoring's cost work must keep: the candidates' distinct points by a lexsort are
numpy's, row for row and in the same order (the solve's columns, so the same bits)."""

from __future__ import annotations

import numpy as np
import pytest

from belief_service.core.scoring import unique_rows


@pytest.mark.parametrize("kind", ["distinct", "repeats", "one", "signed zeros", "same x"])
def test_unique_rows_equals_numpys(kind):
    rng = np.random.default_rng(7)
    pts = {"distinct": rng.random((512, 2)),
           "repeats": np.round(rng.random((2048, 2)) * 6) / 6,  # rigtree's shared prefixes
           "one": rng.random((1, 2)),
           "signed zeros": np.array([[0.0, 0.5], [-0.0, 0.5], [0.3, -0.0], [0.3, 0.0]]),
           "same x": np.column_stack([np.full(64, 0.25), rng.random(64)])}[kind]
    want_u, want_i = np.unique(pts, axis=0, return_inverse=True)
    uniq, inverse = unique_rows(pts)
    np.testing.assert_array_equal(uniq, want_u)  # -0.0 == 0.0: either sign is the point
    np.testing.assert_array_equal(inverse, want_i.ravel())
    np.testing.assert_array_equal(uniq[inverse], pts)
