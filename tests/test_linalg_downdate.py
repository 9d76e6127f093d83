"""In-place symmetric downdate P -= W^T W used by the planar EKF (app/core/linalg.py)."""
from __future__ import annotations

import numpy as np
import pytest

from app.core.linalg import SMALL_DIM, downdate_symmetric

# Same products, different BLAS summation blocking than numpy's syrk path: agreement to a few ulp of the
# largest entry, not bit for bit.
REL_TOL = 1e-13


def _spd(rng: np.random.Generator, d: int) -> np.ndarray:
    a = rng.normal(size=(d, d))
    p = a @ a.T + d * np.eye(d)
    return 0.5 * (p + p.T)


@pytest.mark.parametrize("d", [SMALL_DIM - 1, SMALL_DIM, 2 * SMALL_DIM + 37])
def test_downdate_in_strided_view_matches_numpy_and_stays_symmetric(d: int) -> None:
    rng = np.random.default_rng(d)
    cap = d + 29  # the EKF's covariance is the top-left block of a larger buffer
    buf = np.full((cap, cap), 7.0)
    p0 = _spd(rng, d)
    buf[:d, :d] = p0
    view = buf[:d, :d]
    ref = p0.copy()
    for _ in range(5):
        w = rng.normal(size=(6, d)) * 0.1
        downdate_symmetric(view, w)
        ref -= w.T @ w
    np.testing.assert_array_equal(view, view.T)  # exactly symmetric
    assert np.abs(view - ref).max() <= REL_TOL * np.abs(ref).max()
    # nothing outside the view touched
    assert (buf[d:, :] == 7.0).all() and (buf[:, d:] == 7.0).all()


def test_downdate_rejects_mismatched_shapes_and_layouts() -> None:
    p = np.eye(300)
    with pytest.raises(ValueError, match="do not match"):
        downdate_symmetric(p, np.ones((4, 299)))
    with pytest.raises(ValueError, match="unit column stride"):
        downdate_symmetric(np.asfortranarray(np.eye(300))[:, ::2][:150, :150], np.ones((4, 150)))
    with pytest.raises(ValueError, match="float64"):
        downdate_symmetric(np.eye(300, dtype=np.float32), np.ones((4, 300)))
