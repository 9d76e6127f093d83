"""The time keys of the EuRoC smoothers (app/vislam/vio_smoothers.py), checked on results, not on times:
vio_isam2's final marginals from one batch elimination of iSAM2's factors at its linearisation point equal the
marginals of the iSAM2 Bayes tree itself (vio.isam2_marginals), with projection and with smart factors (the
latter leave removed, empty factor slots in iSAM2's graph); vio_batch's intermediate LM tolerance
(vio.batch_relative_error_tol) shortens the intermediate solves and leaves the converged final solve's result."""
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
from app.vislam.vio_smoothers import VioBatch, VioIsam2

SLICE_FRAMES = 160  # 8 s of V1_01: 5.2 s standing still, then take-off
NOISE = VislamNoiseConfig(**yaml.safe_load(
    (Path(__file__).resolve().parents[1] / "configs" / "vio_euroc_v1_01.yaml").read_text())["noise"])
# the two are eliminations of one Gaussian in different orders: they differ by rounding only (measured on
# V1_01 30 s: relative difference of the covariance entries <= 4e-10); 1e-6 leaves room for the slice's
# worse conditioning (standing still)
MARGINALS_REL_TOL = 1e-6
# the final solve runs to GTSAM's 1e-5 from either start: measured final graph errors 64.387342697 (1e-3) and
# 64.387342621 (1e-9) on the slice, 1.2e-9 apart
FINAL_ERROR_REL_TOL = 1e-6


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


@pytest.mark.slow
def test_batch_intermediate_tolerance_shortens_only_the_intermediate_solves(slice_seq):
    seq, init = slice_seq
    runs = {tol: run_estimator(VioBatch("vio_batch", NOISE, VioConfig(compute_covariances=False,
                                                                      batch_relative_error_tol=tol), init), seq)
            for tol in (1e-3, 1e-9)}
    loose, tight = (runs[t].extra for t in (1e-3, 1e-9))
    assert len(loose["lm_iterations"]) == len(tight["lm_iterations"]) > 2  # solves every 1 s + the final one
    assert sum(loose["lm_iterations"][:-1]) < sum(tight["lm_iterations"][:-1])  # measured 16 vs 23
    assert abs(loose["final_graph_error"] / tight["final_graph_error"] - 1.0) < FINAL_ERROR_REL_TOL
