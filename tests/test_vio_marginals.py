"""vio_isam2's final marginals (app/vislam/vio_smoothers.py): one batch elimination of iSAM2's factors at its
linearisation point gives the marginals of the iSAM2 Bayes tree itself (vio.isam2_marginals), with projection
and with smart factors (the latter leave removed, empty factor slots in iSAM2's graph)."""
from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml

from app.core.estimator import run_estimator
from app.vislam.config import VioConfig, VislamNoiseConfig
from app.vislam.data.euroc import load_eqvio
from app.vislam.vio_init import static_start_init
from app.vislam.vio_smoothers import VioIsam2

SLICE_FRAMES = 160  # 8 s of V1_01: 5.2 s standing still, then take-off
NOISE = VislamNoiseConfig(**yaml.safe_load(
    (Path(__file__).resolve().parents[1] / "configs" / "vio_euroc_v1_01.yaml").read_text())["noise"])
# the two are eliminations of one Gaussian in different orders: they differ by rounding only (measured on
# V1_01 30 s: relative difference of the covariance entries <= 4e-10); 1e-6 leaves room for the slice's
# worse conditioning (standing still)
MARGINALS_REL_TOL = 1e-6


@pytest.fixture(scope="module")
def slice_seq():
    seq = load_eqvio(gtsam.findExampleDataFile("eqvio_processed_30s.csv")).truncated(SLICE_FRAMES)
    return seq, static_start_init(seq, 4.0, 9.81)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    """Largest entry difference of a stack of covariances, relative to each matrix's largest entry."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = np.abs(b).reshape(len(b), -1).max(axis=1)
    return float((np.abs(a - b).reshape(len(b), -1).max(axis=1) / scale).max())


@pytest.mark.slow
@pytest.mark.parametrize("vision", ["projection", "smart"])
def test_batch_marginals_equal_the_isam2_trees(slice_seq, vision):
    seq, init = slice_seq
    runs = {m: run_estimator(VioIsam2("vio_isam2", NOISE, VioConfig(vision_factor=vision, isam2_marginals=m), init),
                             seq) for m in ("batch", "incremental")}
    fast, slow = runs["batch"], runs["incremental"]
    assert fast.extra["marginals"] == "batch" and slow.extra["marginals"] == "incremental"
    np.testing.assert_array_equal(fast.poses, slow.poses)  # the marginals do not touch the estimate
    assert fast.pose_covs.shape == (SLICE_FRAMES, 6, 6)
    assert _rel(fast.pose_covs, slow.pose_covs) < MARGINALS_REL_TOL
    for name in ("accel_sigma_mps2", "gyro_sigma_radps"):
        a, b = fast.extra["bias_history"][name], slow.extra["bias_history"][name]
        assert a.shape == (len(fast.extra["keyframe_indices"]), 3)
        np.testing.assert_allclose(a, b, rtol=MARGINALS_REL_TOL)
    np.testing.assert_allclose(fast.extra["final_gyro_bias_sigma_radps"], slow.extra["final_gyro_bias_sigma_radps"],
                               rtol=MARGINALS_REL_TOL)
