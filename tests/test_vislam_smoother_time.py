"""The stereo book's per-frame batching (app/vislam/smoothers.py, _StereoBook): one reprojection-gate projection
and one measurement-model call per frame instead of one per observation. The batched results equal the model
applied to each observation alone (no timing here: bench/bench_vislam.py prints the per-frame times)."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from app.vislam.config import ViSimDatasetConfig, VislamGtsamConfig, VislamNoiseConfig
from app.vislam.data.sequence import first_features
from app.vislam.data.simulator import simulate
from app.vislam.smoothers import ViIsam2, _StereoBook
from factors.stereo import project, three_number_measurement

# batched and single projections are the same float operations up to the summation order of a 4x4 product
MEASUREMENT_ATOL_PX = 1e-9


def _noise(**kw):
    return VislamNoiseConfig(sigma_px=1.0, motion_sigma_v_mps=0.3, motion_sigma_w_radps=0.01, **kw)


@pytest.fixture(scope="module")
def sim():
    return simulate(ViSimDatasetConfig(duration_s=2.0, num_landmarks=300, outlier_prob=0.05), 5)


def test_batched_gate_equals_the_single_point_gate(sim):
    """Points in front, behind the camera and at the gate's edge from one pose: the batched gate decides as
    the per-point projection + pixel distance does."""
    seq, _ = sim
    g = VislamGtsamConfig(factor_gate_px=3.0)
    book = _StereoBook(seq, _noise(), g)
    rng = np.random.default_rng(0)
    T_w_i = seq.T_w_i0
    T_w_c = T_w_i @ seq.T_i_c
    p_c = np.column_stack([rng.uniform(-5, 5, 60), rng.uniform(-2, 2, 60), rng.uniform(-10, 40, 60)])
    m_w = p_c @ T_w_c[:3, :3].T + T_w_c[:3, 3]
    z_true, _ = project(seq.calib.K_s, seq.T_c_i @ np.linalg.inv(T_w_i), m_w)
    shift = rng.uniform(0.0, 2.0 * g.factor_gate_px, (60, 1)) * np.array([[1.0, 0.0, 0.0, 0.0]])
    z = np.nan_to_num(z_true, nan=300.0) + shift
    batched = book.reprojection_ok(m_w, T_w_i, z)
    single = np.array([np.linalg.norm(project(seq.calib.K_s, seq.T_c_i @ np.linalg.inv(T_w_i), m[None])[0][0, :3]
                                      - zz[:3]) <= g.factor_gate_px for m, zz in zip(m_w, z)])
    np.testing.assert_array_equal(batched, single)
    assert batched.any() and not batched.all()  # both decisions occur
    assert not batched[p_c[:, 2] <= 0].any() and (p_c[:, 2] <= 0).any()  # behind the camera: gated


@pytest.mark.parametrize("row", ["mean", "left"])
def test_every_stereo_factor_carries_its_observations_model_measurement(sim, row):
    """iSAM2 on the simulator: each stereo factor's (uL, uR, v) is three_number_measurement of its frame's
    observation of its landmark, taken alone."""
    seq, _ = sim
    est = ViIsam2("isam2", _noise(stereo_row=row), VislamGtsamConfig())
    est.run(seq)
    obs = {}
    for k, frame in enumerate(est.frames(seq)):
        ids, z = first_features(frame, None)
        obs.update({(X(k), L(j)): zz for j, zz in zip(ids.tolist(), z)})
    factors = est.isam.getFactorsUnsafe()
    checked = 0
    for i in range(factors.size()):
        f = factors.at(i)
        if not isinstance(f, gtsam.GenericStereoFactor3D):
            continue
        kx, kl = f.keys()
        m = f.measured()
        want = three_number_measurement(obs[(kx, kl)], 1.0, row)[0][0]
        np.testing.assert_allclose([m.uL(), m.uR(), m.v()], want, atol=MEASUREMENT_ATOL_PX)
        checked += 1
    assert checked == est.book.stats["stereo_factors"] and checked > 100
