"""scale_intrinsics: the intrinsics of a resized image project every point where the resized pixel grid
puts it (pixel centres at integers, so fine coordinate u maps to (u + 0.5) s - 0.5)."""
import numpy as np
import pytest

from app.rgbd.frontend.pyramid import scale_intrinsics
from app.rgbd.tum import CAMERAS

PIXEL_TOL = 1e-12  # pixels; the formulas are exact up to rounding


@pytest.mark.parametrize("sx,sy", [(0.5, None), (0.25, 0.25), (0.5, 0.75), (1.5, 2.0)])
def test_scaled_intrinsics_project_onto_the_resized_grid(sx, sy):
    K = CAMERAS["fr1"].K.copy()
    K[0, 1] = 0.7  # a skew term scales with the columns
    rng = np.random.default_rng(0)
    P = np.c_[rng.uniform(-1, 1, (20, 2)), rng.uniform(0.5, 4.0, 20)]
    uv = (P @ K.T)[:, :2] / P[:, 2:]
    s = np.array([sx, sx if sy is None else sy])
    expected = (uv + 0.5) * s - 0.5
    K2 = scale_intrinsics(K, sx, sy)
    got = (P @ K2.T)[:, :2] / P[:, 2:]
    np.testing.assert_allclose(got, expected, atol=PIXEL_TOL, rtol=0)
    np.testing.assert_array_equal(K2[2], [0.0, 0.0, 1.0])


def test_default_is_one_pyramid_level():
    K = CAMERAS["fr2"].K
    np.testing.assert_array_equal(scale_intrinsics(K), scale_intrinsics(K, 0.5, 0.5))
    np.testing.assert_allclose(scale_intrinsics(scale_intrinsics(K)), scale_intrinsics(K, 0.25), atol=1e-12, rtol=0)
