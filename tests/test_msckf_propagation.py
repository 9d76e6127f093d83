"""IMU propagation of the error-state EKF (factors/imu.py): transition Jacobian vs central differences at a
perturbed state, and the propagated covariance vs GTSAM's PreintegratedCombinedMeasurements over the same
samples and densities."""
import numpy as np
import pytest

from factors.imu import STATE_DIM, gravity_vector, imu_step, imu_step_jacobians, propagate
from factors.se3 import exp_so3, log_so3

G_MPS2 = 9.81
DT_S = 0.005  # 200 Hz, EuRoC's IMU rate
# EuRoC (Kalibr) densities x5: gyro, accel, gyro bias walk, accel bias walk
DENSITIES = (1.6968e-4 * 5, 2.0e-3 * 5, 1.9393e-5 * 5, 3.0e-3 * 5)
# central differences with step 1e-6 on a smooth map: truncation ~1e-12, rounding ~1e-10
FD_STEP = 1e-6
FD_TOL = 1e-7
# a single wrong block (a sign, a missing dt) changes Phi by at least dt * |a| ~ 1e-2 for these inputs
WRONG_JACOBIAN_MIN_ERR = 1e-4
# GTSAM's preintegration (ManifoldPreintegration) and ours discretise the same continuous model; measured
# relative difference of the covariances over 0.5 s: 2.4e-3 (of sqrt(P_ii P_jj)) -- 1 % leaves room, a missing
# noise term or a wrong dt power is > 30 %
GTSAM_COV_RTOL = 0.01


def _retract(state, dx):
    R, v, p, bg, ba = state
    return (R @ exp_so3(dx[0:3]), v + dx[3:6], p + dx[6:9], bg + dx[9:12], ba + dx[12:15])


def _error(state, ref):
    return np.r_[log_so3(ref[0].T @ state[0]), state[1] - ref[1], state[2] - ref[2], state[3] - ref[3],
                 state[4] - ref[4]]


def _random_state(rng):
    R = exp_so3(rng.normal(0, 1.0, 3))
    return (R, rng.normal(0, 1.0, 3), rng.normal(0, 3.0, 3), rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3))


def _step(state, w_m, a_m, dt):
    R, v, p, bg, ba = state
    return (*imu_step(R, v, p, bg, ba, w_m, a_m, dt, gravity_vector(G_MPS2)), bg, ba)


def _numeric_phi(f, state):
    ref = f(state)
    J = np.zeros((STATE_DIM, STATE_DIM))
    for i in range(STATE_DIM):
        d = np.zeros(STATE_DIM)
        d[i] = FD_STEP
        J[:, i] = (_error(f(_retract(state, d)), ref) - _error(f(_retract(state, -d)), ref)) / (2 * FD_STEP)
    return J


def _samples(rng, n):
    w = rng.normal(0, 0.8, (n, 3))
    a = rng.normal(0, 2.0, (n, 3)) + np.array([0.0, 0.0, G_MPS2])
    return w, a


def test_step_jacobian_matches_central_differences():
    rng = np.random.default_rng(3)
    state = _random_state(rng)
    w_m, a_m = rng.normal(0, 1.0, 3), rng.normal(0, 3.0, 3)
    dt = 0.05  # 10 IMU intervals long: the second-order terms (dt^2 / 2) matter
    Phi, _ = imu_step_jacobians(state[0], state[3], state[4], w_m, a_m, dt)
    num = _numeric_phi(lambda s: _step(s, w_m, a_m, dt), state)
    assert np.max(np.abs(Phi - num)) < FD_TOL
    # control: the comparison catches a wrong block (sign of the attitude -> velocity coupling)
    bad = Phi.copy()
    bad[3:6, 0:3] *= -1
    assert np.max(np.abs(bad - num)) > WRONG_JACOBIAN_MIN_ERR


def test_propagated_transition_matches_central_differences():
    """The product over 20 intervals (one camera frame and more) is the Jacobian of the composed steps."""
    rng = np.random.default_rng(4)
    state = _random_state(rng)
    w, a = _samples(rng, 20)
    dt = np.full(20, DT_S)

    def run(s):
        R, v, p, bg, ba = s
        R, v, p, _, _ = propagate(R, v, p, bg, ba, w, a, dt, gravity_vector(G_MPS2), DENSITIES)
        return (R, v, p, bg, ba)

    R, v, p, bg, ba = state
    _, _, _, Phi, _ = propagate(R, v, p, bg, ba, w, a, dt, gravity_vector(G_MPS2), DENSITIES)
    num = _numeric_phi(run, state)
    assert np.max(np.abs(Phi - num)) < FD_TOL
    bad = Phi.copy()
    bad[6:9, 12:15] *= 0.5  # a wrong dt^2 factor
    assert np.max(np.abs(bad - num)) > WRONG_JACOBIAN_MIN_ERR


# GTSAM's preintegration covariance order: [rotation, position, velocity, accel bias, gyro bias]; ours
# [rotation, velocity, position, gyro bias, accel bias]
OURS_TO_GTSAM = np.r_[0:3, 6:9, 3:6, 12:15, 9:12]


@pytest.mark.parametrize("attitude_seed", [None, 7])
def test_covariance_matches_gtsam_preintegration(attitude_seed):
    """Starting from a known state (zero covariance), our Phi/Q propagation over 0.5 s of samples equals
    GTSAM's PreintegratedCombinedMeasurements covariance of the preintegrated deltas. GTSAM's deltas are in
    the start frame i: Delta v = R_i^T (v_j - v_i - g dt), Delta p likewise, Delta R = R_i^T R_j, so our
    world-frame velocity / position errors are rotated by R_i^T; its bias errors are ours negated."""
    import gtsam

    rng = np.random.default_rng(11)
    n = 100
    w, a = _samples(rng, n)
    dt = np.full(n, DT_S)
    bg, ba = np.array([0.001, 0.002, -0.001]), np.array([0.01, -0.02, 0.03])
    R0 = np.eye(3) if attitude_seed is None else exp_so3(np.random.default_rng(attitude_seed).normal(0, 1, 3))
    prm = gtsam.PreintegrationCombinedParams.MakeSharedU(G_MPS2)
    prm.setGyroscopeCovariance(np.eye(3) * DENSITIES[0] ** 2)
    prm.setAccelerometerCovariance(np.eye(3) * DENSITIES[1] ** 2)
    prm.setBiasOmegaCovariance(np.eye(3) * DENSITIES[2] ** 2)
    prm.setBiasAccCovariance(np.eye(3) * DENSITIES[3] ** 2)
    prm.setIntegrationCovariance(np.eye(3) * 1e-20)  # no integration noise: ours has none
    pim = gtsam.PreintegratedCombinedMeasurements(prm, gtsam.imuBias.ConstantBias(ba, bg))
    for j in range(n):
        pim.integrateMeasurement(a[j], w[j], dt[j])
    expected = np.asarray(pim.preintMeasCov())
    _, _, _, _, Q = propagate(R0, np.zeros(3), np.zeros(3), bg, ba, w, a, dt, gravity_vector(G_MPS2), DENSITIES)
    T = np.eye(STATE_DIM)
    T[3:6, 3:6] = R0.T
    T[6:9, 6:9] = R0.T
    T[9:15, 9:15] *= -1  # GTSAM's bias error has the opposite sign of ours (measured: every bias cross-term)
    actual = (T @ Q @ T.T)[np.ix_(OURS_TO_GTSAM, OURS_TO_GTSAM)]
    scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))
    assert np.max(np.abs(actual - expected) / scale) < GTSAM_COV_RTOL
    # control: the same comparison without the accelerometer white noise fails
    _, _, _, _, Q_bad = propagate(R0, np.zeros(3), np.zeros(3), bg, ba, w, a, dt, gravity_vector(G_MPS2),
                                  (DENSITIES[0], 1e-9, DENSITIES[2], DENSITIES[3]))
    bad = (T @ Q_bad @ T.T)[np.ix_(OURS_TO_GTSAM, OURS_TO_GTSAM)]
    assert np.max(np.abs(bad - expected) / scale) > GTSAM_COV_RTOL


SAME_STEPS_TOL = 1e-12  # the same arithmetic in another order (compiled vs numpy): double rounding only


def test_propagate_equals_the_single_steps():
    """The compiled multi-interval propagation equals imu_step / imu_step_jacobians applied one by one
    (mean, Phi product, and Q accumulated as Phi Q Phi^T + G diag(sigma^2 / dt) G^T)."""
    from factors.imu import imu_noise_variances

    rng = np.random.default_rng(5)
    R, v, p, bg, ba = _random_state(rng)
    w, a = _samples(rng, 12)
    dt = np.full(12, DT_S) + rng.uniform(0, 1e-3, 12)
    Rr, vr, pr = R, v, p
    Phi_r, Q_r = np.eye(STATE_DIM), np.zeros((STATE_DIM, STATE_DIM))
    for j in range(12):
        Phi, G = imu_step_jacobians(Rr, bg, ba, w[j], a[j], dt[j])
        Rr, vr, pr = imu_step(Rr, vr, pr, bg, ba, w[j], a[j], dt[j], gravity_vector(G_MPS2))
        Phi_r = Phi @ Phi_r
        Q_r = Phi @ Q_r @ Phi.T + (G * imu_noise_variances(dt[j], *DENSITIES)) @ G.T
    R2, v2, p2, Phi2, Q2 = propagate(R, v, p, bg, ba, w, a, dt, gravity_vector(G_MPS2), DENSITIES)
    tol = SAME_STEPS_TOL
    assert np.allclose(R2, Rr, atol=tol) and np.allclose(v2, vr, atol=tol) and np.allclose(p2, pr, atol=tol)
    assert np.allclose(Phi2, Phi_r, atol=tol)
    assert np.allclose(Q2, Q_r, rtol=1e4 * tol, atol=0.0)  # Q entries span 1e-16..1e-4: relative


# a random walk integrated over n intervals: the discrete double sum differs from the continuous T^3 / 3 by
# O(1/n) (n = 1000: 0.15 %); 1 % leaves room, a density applied per step as sigma^2 dt^2 or sigma^2 is off by
# a factor 200 or more
WALK_RTOL = 0.01


def test_bias_walk_units_continuous_density_to_variance():
    """The bias random-walk densities [unit/s/sqrt(Hz)] enter each interval as variance sigma^2 dt: at rest over
    T = 5 s the bias blocks of Q are sigma_bw^2 T exactly and the attitude picks up the integrated gyro-bias walk
    sigma_bwg^2 T^3 / 3 (white gyro noise off), the continuous-time values; irregular intervals alike."""
    rng = np.random.default_rng(8)
    n = 1000
    dt = DT_S + rng.uniform(-1e-3, 1e-3, n)
    T = float(dt.sum())
    w = np.zeros((n, 3))
    a = np.tile([0.0, 0.0, G_MPS2], (n, 1))
    dens = (1e-12, DENSITIES[1], DENSITIES[2], DENSITIES[3])
    _, _, _, _, Q = propagate(np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), w, a, dt,
                              gravity_vector(G_MPS2), dens)
    np.testing.assert_allclose(np.diag(Q)[9:12], DENSITIES[2] ** 2 * T, rtol=1e-12)
    np.testing.assert_allclose(np.diag(Q)[12:15], DENSITIES[3] ** 2 * T, rtol=1e-12)
    np.testing.assert_allclose(np.diag(Q)[0:3], DENSITIES[2] ** 2 * T**3 / 3, rtol=WALK_RTOL)
    # attitude-gyro bias cross-covariance: -sigma^2 T^2 / 2 (the attitude error integrates minus the bias error)
    np.testing.assert_allclose(np.diag(Q[0:3, 9:12]), -DENSITIES[2] ** 2 * T**2 / 2, rtol=WALK_RTOL)
