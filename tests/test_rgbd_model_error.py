"""The frontend's model-error term (tracking.model_error: window; docs/rgbd_covariance.md, model-error term).

Its estimate is the method of moments on the disagreement of the windowed refinement's redundant alignments
with the chain of odometry alignments: with per-alignment errors of covariance ``Sigma_a + Q`` the
disagreement ``r`` has ``E[r r^T] = Sigma + sum_a A_a Q A_a^T``. Checked here on simulated alignments with a
known injected model error (the estimate recovers it, and the disagreements' chi2 then has its expected mean
6), without one (the estimate is zero), and on the rendered room's keyframes (the tracker's own samples).
"""
from __future__ import annotations

import numpy as np

from app.rgbd.frontend.alignment import DirectAlignmentConfig
from app.rgbd.frontend.keyframe_policy import KeyframePolicyConfig
from app.rgbd.frontend.covariance import add_covariance
from app.rgbd.frontend.tracker import (
    TrackingConfig,
    estimate_model_error,
    model_error_covariance,
    track,
    window_disagreement,
)
from factors.se3 import exp_se3, inv_se3
from _rgbd_synth import K_FR1, pose, render

N_KEYFRAMES = 160
WINDOW = 3
SIGMA_CLAIMED_T_M, SIGMA_CLAIMED_R_RAD = 1e-3, np.radians(0.02)  # what each alignment claims
SIGMA_INJECTED_T_M, SIGMA_INJECTED_R_RAD = 8e-3, np.radians(0.4)  # the model error it does not claim
# ~470 samples, each a sum of 2..4 alignment errors, neighbours sharing edges: the moment estimate of a
# variance has a relative sd of roughly sqrt(2 / (3 * 470)) ~ 4 % per block before the correlation between
# overlapping samples (measured over seeds 0..5: sigma within 9 % of the injected one), so 15 % in sigma
SIGMA_REL_TOL = 0.15
# mean chi2 of ~470 correlated 6-dof samples: sd of the mean ~ sqrt(12 / 470) = 0.16 independent, larger
# with the overlaps; expected 6
CHI2_MEAN_BAND = (5.0, 7.0)
# without injected error the estimate is zero (clipped) or small against the claimed per-alignment variance:
# its noise is that of the samples' total variance (2..4 claimed variances) at ~4 % relative sd, i.e. ~0.12
# claimed variances per sd (measured over seeds 0..5: at most 0.135); 3 sd
ZERO_MODEL_ERROR_FRACTION = 0.4


def _claimed_cov() -> np.ndarray:
    return model_error_covariance(SIGMA_CLAIMED_T_M ** 2, SIGMA_CLAIMED_R_RAD ** 2)


def _simulate(seed: int, q_t: float, q_r: float):
    """Keyframes 0.1 m / 4 deg apart; every alignment (odometry k-1 -> k, window m -> n for the WINDOW
    keyframes before n's predecessor) measured with error ~ N(0, Sigma + Q) as a right perturbation;
    returns the window disagreements the tracker would record."""
    rng = np.random.default_rng(seed)
    C = _claimed_cov()
    info = np.linalg.inv(C)
    L = np.linalg.cholesky(C + model_error_covariance(q_t, q_r))
    T_w = [np.eye(4)]
    for _ in range(N_KEYFRAMES - 1):
        step = np.concatenate([rng.normal(0, 0.06, 3), rng.normal(0, np.radians(2.5), 3)])
        T_w.append(T_w[-1] @ exp_se3(step))

    def measure(i: int, j: int) -> np.ndarray:
        return inv_se3(T_w[i]) @ T_w[j] @ exp_se3(L @ rng.normal(size=6))

    odo = {k: measure(k - 1, k) for k in range(1, N_KEYFRAMES)}
    samples = []
    for n in range(2, N_KEYFRAMES):
        for m in range(max(0, n - 1 - WINDOW), n - 1):
            chain = [(odo[k], info) for k in range(m + 1, n + 1)]
            d = window_disagreement(m, n, measure(m, n), info, chain)
            assert d is not None
            samples.append(d)
    return samples


def _mean_chi2(samples, Q: np.ndarray) -> float:
    out = []
    for s in samples:
        S = s.covariance + np.einsum("aij,jk,alk->il", s.adjoints, Q, s.adjoints)
        out.append(s.residual @ np.linalg.solve(S, s.residual))
    return float(np.mean(out))


def test_window_disagreement_recovers_an_injected_model_error():
    samples = _simulate(0, SIGMA_INJECTED_T_M ** 2, SIGMA_INJECTED_R_RAD ** 2)
    q_t, q_r = estimate_model_error(samples)
    assert abs(np.sqrt(q_t) / SIGMA_INJECTED_T_M - 1) < SIGMA_REL_TOL
    assert abs(np.sqrt(q_r) / SIGMA_INJECTED_R_RAD - 1) < SIGMA_REL_TOL
    # what the derivation says the added term does: the claimed covariance alone is far too small, the
    # claimed one plus the estimated term makes the disagreements chi2 with 6 dof on average
    assert _mean_chi2(samples, np.zeros((6, 6))) > 10 * CHI2_MEAN_BAND[1]
    lo, hi = CHI2_MEAN_BAND
    assert lo < _mean_chi2(samples, model_error_covariance(q_t, q_r)) < hi


def test_no_model_error_when_the_claimed_covariance_explains_the_spread():
    samples = _simulate(1, 0.0, 0.0)
    q_t, q_r = estimate_model_error(samples)
    assert q_t <= ZERO_MODEL_ERROR_FRACTION * SIGMA_CLAIMED_T_M ** 2
    assert q_r <= ZERO_MODEL_ERROR_FRACTION * SIGMA_CLAIMED_R_RAD ** 2
    lo, hi = CHI2_MEAN_BAND
    assert lo < _mean_chi2(samples, np.zeros((6, 6))) < hi
    assert estimate_model_error([]) == (0.0, 0.0)


def test_add_covariance_is_the_information_of_the_summed_covariance():
    C = _claimed_cov() * np.linspace(1, 3, 6)
    Q = model_error_covariance(4e-6, 1e-5)
    info = add_covariance(np.linalg.inv(C), Q)
    np.testing.assert_allclose(np.linalg.inv(info), C + Q, rtol=1e-9)
    lost = np.zeros((6, 6))
    np.testing.assert_array_equal(add_covariance(lost, Q), lost)  # no measurement stays none


# rendered room, 160x120 (K scaled by 1/4), camera panning 1 deg and moving 2 cm per frame
RENDER_FRAMES = 24
RENDER_SCALE = 0.25


def _rendered_frames():
    K = K_FR1.copy()
    K[:2] *= RENDER_SCALE
    frames = []
    for k in range(RENDER_FRAMES):
        T = pose([0.02 * k, 0.0, 0.0], [0.0, np.radians(1.0 * k), 0.0])
        g, d = render(T, K, width=160, height=120, noise_sigma=0.01, noise_seed=k)
        frames.append((0.1 * k, g, d))
    return frames, K


def test_on_the_render_the_term_is_what_the_window_disagreements_ask_for():
    """On the render's keyframes the claimed covariance (sandwich x information_scale, calibrated on the
    rendered fr2/desk sequence to be conservative for single edges) already exceeds the disagreement
    spread, so the estimated term is zero and the edges keep their information; the disagreements are
    recorded (one per accepted window alignment whose chain has no lost edge)."""
    frames, K = _rendered_frames()
    acfg = DirectAlignmentConfig(finest_level=0, coarsest_level=2, levels=3)
    kf = KeyframePolicyConfig(max_translation_m=0.05, max_rotation_deg=2.5)
    runs = {me: track(frames, K, acfg, kf, TrackingConfig(window_keyframes=WINDOW, model_error=me))
            for me in ("window", "none")}
    vo, vo_none = runs["window"], runs["none"]
    assert len(vo.keyframes) >= WINDOW + 3
    assert len(vo.window_disagreements) >= WINDOW
    assert _mean_chi2(vo.window_disagreements, np.zeros((6, 6))) < CHI2_MEAN_BAND[1]
    q_t, q_r = estimate_model_error(vo.window_disagreements)
    np.testing.assert_array_equal(vo.model_error_cov, model_error_covariance(q_t, q_r))
    for e, e0 in zip(vo.edges, vo_none.edges):
        np.testing.assert_allclose(e.information, add_covariance(e0.information, vo.model_error_cov),
                                   rtol=1e-9)
