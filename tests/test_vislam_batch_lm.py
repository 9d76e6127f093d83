"""The batch graph's Levenberg-Marquardt driven from Python (app/vislam/smoothers.py, ``_lm_python_loop``, used when
the graph has the gyro bias CustomFactors): the same algorithm as GTSAM's LevenbergMarquardtOptimizer, so the same
iterations and the same optimum. (No timing here: bench/bench_vislam.py --batch-lm prints both optimizers' times.)"""
import dataclasses

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import G, X

from app.vislam.config import ViSimDatasetConfig, VislamGtsamConfig, VislamNoiseConfig
from app.vislam.data.simulator import simulate
from app.vislam.smoothers import ViBatch, _optimize_lm

# the two optimizers run the same floating-point operations (same COLAMD ordering of the same graph, the damping
# factors in the same key order, the same elimination): agreement to round-off; measured bit-identical on the
# simulator and on the first 300 frames of ECE 276A 2020/0027 (docs/vislam_real_drives.md section 14)
ERROR_REL_TOL = 1e-9
POSE_TOL = 1e-7       # [m] and [rad]
BIAS_TOL_RADPS = 1e-9
# a gyro offset on the simulated twist [rad/s] (of the order of the 2020/0027 file's, as tests/test_vislam_graph_bias.py)
GYRO_OFFSET_RADPS = np.array([0.004, -0.005, 0.005])
# the simulation seed: with it GTSAM's LM from dead reckoning at lambda_initial 1e-5 rejects 3 trials
# (setVerbosityLM("TRYLAMBDA")), so the comparison covers the lambda increase too
SEED = 4


def _noise(**kw):
    return VislamNoiseConfig(sigma_px=1.5, motion_sigma_v_mps=0.3, motion_sigma_w_radps=0.01, **kw)


@pytest.fixture(scope="module")
def batch_graph():
    """The batch graph with the gyro bias variable, built from dead reckoning (so that LM has many steps to do),
    on an 8 s simulated drive with a gyro offset."""
    seq, _ = simulate(ViSimDatasetConfig(duration_s=8.0, num_landmarks=400, max_features_per_frame=40,
                                         velocity_noise_mps=0.3, velocity_noise_radps=0.01), SEED)
    seq = dataclasses.replace(seq, angular_velocity_radps=seq.angular_velocity_radps + GYRO_OFFSET_RADPS)
    est = ViBatch("batch", _noise(gyro_bias_prior_sigma_radps=0.01), VislamGtsamConfig())
    est.start(seq)
    for k, frame in enumerate(est.frames(seq)):
        est.step(k, frame)
    est.book.finish()
    assert any(isinstance(est.graph.at(i), gtsam.CustomFactor) for i in range(est.graph.size()))
    return est.graph, est.values, len(est.stamps)


def _max_pose_difference(a: gtsam.Values, b: gtsam.Values, frames: int) -> float:
    return max(np.abs(gtsam.Pose3.Logmap(a.atPose3(X(k)).between(b.atPose3(X(k))))).max() for k in range(frames))


@pytest.mark.parametrize("lambda_initial", [1e-5, 1.0, 1e3])
def test_python_driven_lm_reaches_gtsams_optimum_in_the_same_iterations(batch_graph, lambda_initial):
    graph, values, frames = batch_graph
    py, it_py, ms_py = _optimize_lm(graph, values, 50, lambda_initial, python_loop=True)
    gt, it_gt, _ = _optimize_lm(graph, values, 50, lambda_initial, python_loop=False)
    e_py, e_gt = graph.error(py), graph.error(gt)
    assert it_py == it_gt and it_py > 1, (it_py, it_gt)
    assert len(ms_py) >= it_py  # one wall time per iteration (an iteration ending without a step included)
    assert e_py < graph.error(values)  # it optimised
    assert abs(e_py - e_gt) <= ERROR_REL_TOL * e_gt, (e_py, e_gt)
    assert _max_pose_difference(py, gt, frames) < POSE_TOL
    assert np.abs(py.atVector(G(0)) - gt.atVector(G(0))).max() < BIAS_TOL_RADPS
    lm_keys = [k for k in gtsam.KeyVector(values.keys()) if gtsam.Symbol(k).chr() == ord("l")]
    assert max(np.abs(py.atPoint3(k) - gt.atPoint3(k)).max() for k in lm_keys) < POSE_TOL


@pytest.mark.parametrize("cap", [1, 3])
def test_python_driven_lm_honours_the_iteration_cap(batch_graph, cap):
    graph, values, frames = batch_graph
    py, it_py, _ = _optimize_lm(graph, values, cap, 1e-5, python_loop=True)
    gt, it_gt, _ = _optimize_lm(graph, values, cap, 1e-5, python_loop=False)
    assert it_py == it_gt == cap
    assert abs(graph.error(py) - graph.error(gt)) <= ERROR_REL_TOL * graph.error(gt)
    assert _max_pose_difference(py, gt, frames) < POSE_TOL


def test_the_batch_estimator_drives_lm_from_python_only_with_the_bias_factors(monkeypatch):
    """With the bias key the batch estimator runs the Python-driven LM; without it GTSAM's optimizer (the old graphs
    run exactly as before)."""
    import app.vislam.smoothers as smoothers

    calls = []
    loop = smoothers._lm_python_loop
    monkeypatch.setattr(smoothers, "_lm_python_loop", lambda *a: calls.append(1) or loop(*a))
    seq, _ = simulate(ViSimDatasetConfig(duration_s=3.0, num_landmarks=300, max_features_per_frame=30,
                                         velocity_noise_mps=0.3, velocity_noise_radps=0.01), SEED)
    for n, want in ((_noise(), 0), (_noise(gyro_bias_prior_sigma_radps=0.01), 1)):
        calls.clear()
        r = ViBatch("batch", n, VislamGtsamConfig(batch_retry_lambda=None)).run(seq)
        assert r.extra["lm_iterations"] > 0
        assert len(calls) == want


def test_a_custom_factor_gets_the_python_values_from_python_and_a_copy_from_a_gtsam_optimizer():
    """Why the loop is in Python: a CustomFactor evaluated by a Python call receives the caller's Values object
    itself; evaluated inside a GTSAM optimizer at the optimizer's own Values it receives a new Python object per call
    (a copy of that Values: its cost grows with the number of variables, docs/vislam_real_drives.md section 14)."""
    seen = []

    def error(this, values, jacobians):
        seen.append(values)
        x = values.atVector(this.keys()[0])
        if jacobians is not None:
            jacobians[0] = np.eye(1)
        return x - 1.0

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), gtsam.KeyVector([0]), error))
    values = gtsam.Values()
    values.insert(0, np.zeros(1))
    graph.error(values)
    graph.linearize(values)
    assert len(seen) == 2 and all(v is values for v in seen)
    seen.clear()
    gtsam.GaussNewtonOptimizer(graph, values).optimize()
    at_optimizer_values = [v for v in seen if v.atVector(0)[0] != 0.0]  # after its first step (x = 1)
    assert at_optimizer_values and not any(v is values for v in at_optimizer_values)
    assert len({id(v) for v in at_optimizer_values}) == len(at_optimizer_values)  # a new object per call
