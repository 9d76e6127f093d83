"""Static-start initialisation of a visual-inertial estimator from the IMU alone (no ground truth).

EuRoC sequences start with the vehicle standing still for a few seconds (V1_01_easy: the ground-truth speed
first exceeds 0.05 m/s 5.2 s after the first frame). Over the first ``still_s`` seconds:

- gyro bias = the mean gyro reading (a body at rest does not rotate; Earth rate, 7e-5 rad/s, is below the
  gyro noise and ignored);
- gravity direction: at rest the accelerometer measures the specific force ``f = R_w_i^T [0, 0, g] + b_a``,
  so the mean reading's direction ``f / |f|`` is the world's up axis in the body frame (the accelerometer
  bias tilts it by at most ``|b_a| / g``: 0.008 rad for EuRoC's ~0.08 m/s^2). ``R_w_i0`` is the rotation
  that maps it to world ``+z`` with ZYX yaw 0: ``R = Ry(pitch) Rx(roll)``, pitch = asin(-f_x / |f|),
  roll = atan2(f_y, f_z). Yaw is unobservable from the IMU: world x is the body's heading at frame 0;
- position 0 (the world origin is the IMU at frame 0), velocity 0;
- accelerometer bias: only its component along gravity is observable at rest, ``(|f| - g) f / |f|``
  (``accel_bias="along_gravity"``, the default), or zero (``"zero"``). Measured on V1_01_easy over 4 s:
  |f| = 9.7767 m/s^2, so -0.033 m/s^2 along up with g = 9.81 (ground truth's component: -0.027 m/s^2).

Every estimator (filter and smoothers) starts from the one :class:`StaticInit` the pipeline computes.

The tilt and the horizontal accelerometer bias are ONE error at a static start: the mean specific force gives
``g u + b_a`` and the start puts all of its horizontal part into the tilt, so a horizontal bias ``b_h`` is a tilt
error ``dtheta = [u]x (b_h + n) / g`` (``n``: the error of the mean reading, body-frame attitude error
``R = R_hat Exp(dtheta)``, ``u`` the measured up direction). :func:`static_start_prior_covariance` is the joint
prior of ``[dtheta; db_a]`` this gives from the accel-bias prior sigma and the standard error of the mean
specific force; its tilt sigma (:func:`tilt_sigma_rad`) is what an attitude prior that cannot carry the
correlation (the graphs' isotropic ``prior_sigma_rad``) has to be.

The still samples also measure the IMU noise (:func:`still_noise`, ``info["gyro_still_noise"]`` /
``["accel_still_noise"]``): the white-noise density at the keyframe horizon and the standard error of the
mean gyro, from which the ``noise`` section's densities and gyro-bias prior sigma are derived
(docs/vio_euroc.md).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from app.core.errors import DataError
from app.vislam.data.euroc import MonoViSequence
from factors.se3 import hat3

MIN_STILL_SAMPLES = 10  # fewer IMU samples than this cannot average the noise out
# horizon of the white-noise densities measured from the still samples: the keyframe interval of the smoothers
# (vio.keyframe_every 2 frames at 20 Hz) and the clone spacing of the filter (msckf.clone_every_frames 2) [s]
NOISE_HORIZON_S = 0.1
# batch length of the standard error of the still mean (the static gyro bias): much longer than the rotor
# vibration's correlation (lag-1 autocorrelation 0.8 at 5 ms on V1_01, gone within ~50 ms) [s]
BIAS_BATCH_S = 0.5


def still_noise(stamps_s: np.ndarray, samples: np.ndarray, horizon_s: float = NOISE_HORIZON_S,
                batch_s: float = BIAS_BATCH_S) -> dict[str, list[float]]:
    """White-noise figures of IMU samples taken at rest (n, 3), per axis, no ground truth needed:

    - ``sample_density``: the sample spread times sqrt(dt), the density of a white sequence with that spread;
    - ``density``: the spread of the means over ``horizon_s`` batches times sqrt(horizon_s), the white density
      that gives the measured uncertainty of the increments over that horizon (what a preintegration over it
      sees; vibration averages out faster than white noise, so this is below ``sample_density``);
    - ``mean_standard_error``: the standard error of the mean over all samples from ``batch_s`` batch means
      (std / sqrt(number of batches)), the uncertainty of a bias taken as that mean."""
    dt = float(np.median(np.diff(stamps_s)))
    x = samples - samples.mean(axis=0)
    n = len(x)

    def batch_means(span_s: float) -> np.ndarray:
        m = max(int(round(span_s / dt)), 1)
        if n // m < 2:
            raise ValueError(f"{n} samples make fewer than 2 batches of {span_s} s")
        return x[: (n // m) * m].reshape(-1, m, 3).mean(axis=1)

    b = batch_means(batch_s)
    return {"sample_density": (x.std(axis=0, ddof=1) * np.sqrt(dt)).tolist(),
            "density": (batch_means(horizon_s).std(axis=0, ddof=1) * np.sqrt(horizon_s)).tolist(),
            "mean_standard_error": (b.std(axis=0, ddof=1) / np.sqrt(len(b))).tolist()}


def has_still_measurement(init: "StaticInit") -> bool:
    """Whether ``init`` comes from still IMU samples (:func:`static_start_init`): only then are its tilt and
    accel-bias errors one error (the diagnosis start from the ground truth has no still reading)."""
    return "mean_specific_force_mps2" in init.info and "accel_still_noise" in init.info


def up_direction(init: "StaticInit") -> np.ndarray:
    """The measured up direction in the body frame ``u = f / |f|`` of the still mean specific force."""
    f = np.asarray(init.info["mean_specific_force_mps2"], dtype=float)
    return f / np.linalg.norm(f)


def static_start_prior_covariance(init: "StaticInit", accel_bias_sigma_mps2: float,
                                  yaw_sigma_rad: float) -> np.ndarray:
    """(6, 6) joint prior covariance of the static start's ``[dtheta; db_a]`` (body-frame attitude error,
    accelerometer-bias error; module docstring): ``db_a ~ N(0, s_b^2 I)`` (s_b = ``accel_bias_sigma_mps2``),
    the error of the mean specific force ``n ~ N(0, diag(se^2))`` (``se``: its standard error,
    ``info["accel_still_noise"]["mean_standard_error"]``), ``dtheta = [u]x (db_a + n) / g + u e_yaw`` with the
    rotation about the up axis ``e_yaw ~ N(0, yaw_sigma_rad^2)`` (the heading gauge, not measured by the IMU).
    So ``P_thth = [u]x (s_b^2 I + diag(se^2)) [u]x^T / g^2 + yaw^2 u u^T``, ``P_thb = s_b^2 [u]x / g``,
    ``P_bb = s_b^2 I``: the predicted horizontal specific force ``g [u]x dtheta + db_a`` keeps only ``n``."""
    u = up_direction(init)
    g = float(init.gravity_mps2)
    se = np.asarray(init.info["accel_still_noise"]["mean_standard_error"], dtype=float)
    U = hat3(u)
    sb2 = float(accel_bias_sigma_mps2) ** 2
    P = np.zeros((6, 6))
    P[:3, :3] = U @ (sb2 * np.eye(3) + np.diag(se**2)) @ U.T / g**2 + float(yaw_sigma_rad) ** 2 * np.outer(u, u)
    P[:3, 3:] = sb2 * U / g
    P[3:, :3] = P[:3, 3:].T
    P[3:, 3:] = sb2 * np.eye(3)
    return P


def tilt_sigma_rad(init: "StaticInit", accel_bias_sigma_mps2: float) -> float:
    """The static start's tilt sigma [rad]: the rms over the two horizontal axes of the tilt block of
    :func:`static_start_prior_covariance` (accel-bias prior and the mean specific force's standard error)."""
    P = static_start_prior_covariance(init, accel_bias_sigma_mps2, 0.0)[:3, :3]
    return float(np.sqrt(np.trace(P) / 2.0))  # the up axis carries no tilt variance (yaw 0 here)


@dataclass(frozen=True)
class StaticInit:
    """The initial state every estimator starts from: at ``stamp_s`` (frame 0), ``T_w_i0`` (world z up,
    gravity-aligned, yaw 0, position 0), world velocity, IMU biases, the gravity magnitude used, and
    ``info`` (still window, sample counts, reading spreads)."""

    stamp_s: float
    T_w_i0: np.ndarray
    v_w0_mps: np.ndarray
    gyro_bias_radps: np.ndarray
    accel_bias_mps2: np.ndarray
    gravity_mps2: float
    info: dict[str, Any] = field(default_factory=dict)


def gravity_aligned_rotation(f_body: np.ndarray) -> tuple[np.ndarray, float, float]:
    """``R_w_i`` mapping the body-frame up direction ``f_body`` (any length) to world +z with ZYX yaw 0;
    also (roll, pitch) in radians."""
    u = np.asarray(f_body, dtype=float) / np.linalg.norm(f_body)
    pitch = float(np.arcsin(np.clip(-u[0], -1.0, 1.0)))
    roll = float(np.arctan2(u[1], u[2]))
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Ry @ Rx, roll, pitch


def static_start_init(seq: MonoViSequence, still_s: float, gravity_mps2: float,
                      accel_bias: Literal["along_gravity", "zero"] = "along_gravity") -> StaticInit:
    """The initial state from the IMU samples of the first ``still_s`` seconds (module docstring)."""
    t0 = float(seq.stamps_s[0])
    imu = seq.raw_imu
    if imu.stamps_s[-1] < t0 + still_s - 1e-6:
        raise DataError(seq.info.get("file", seq.name), f"static-start window of {still_s} s exceeds the "
                        f"{imu.stamps_s[-1] - t0:.3f} s of IMU in the sequence (lower dataset.still_s)")
    sel = (imu.stamps_s >= t0 - 1e-9) & (imu.stamps_s <= t0 + still_s + 1e-9)
    n = int(np.count_nonzero(sel))
    if n < MIN_STILL_SAMPLES:
        raise DataError(seq.info.get("file", seq.name), f"static-start window of {still_s} s holds {n} IMU "
                        f"samples; need at least {MIN_STILL_SAMPLES}")
    g_mean = imu.gyro_radps[sel].mean(axis=0)
    f_mean = imu.accel_mps2[sel].mean(axis=0)
    f_norm = float(np.linalg.norm(f_mean))
    R, roll, pitch = gravity_aligned_rotation(f_mean)
    up_b = f_mean / f_norm
    b_a = (f_norm - gravity_mps2) * up_b if accel_bias == "along_gravity" else np.zeros(3)
    T = np.eye(4)
    T[:3, :3] = R
    info = {"still_s": float(still_s), "imu_samples": n, "t_first_s": t0,
            "t_last_s": float(imu.stamps_s[sel][-1]),
            "mean_gyro_radps": g_mean.tolist(), "mean_specific_force_mps2": f_mean.tolist(),
            "specific_force_norm_mps2": f_norm, "gyro_std_radps": imu.gyro_radps[sel].std(axis=0).tolist(),
            "accel_std_mps2": imu.accel_mps2[sel].std(axis=0).tolist(),
            "roll_deg": float(np.degrees(roll)), "pitch_deg": float(np.degrees(pitch)),
            # the noise figures of the still samples (still_noise): where the noise section's values come from
            "gyro_still_noise": still_noise(imu.stamps_s[sel], imu.gyro_radps[sel]),
            "accel_still_noise": still_noise(imu.stamps_s[sel], imu.accel_mps2[sel]),
            "accel_bias": accel_bias,
            # residual of the model: gravity in the world after the rotation (should be (0, 0, |f|))
            "up_residual_mps2": (R @ f_mean - np.array([0.0, 0.0, f_norm])).tolist()}
    return StaticInit(stamp_s=t0, T_w_i0=T, v_w0_mps=np.zeros(3), gyro_bias_radps=g_mean,
                      accel_bias_mps2=b_a, gravity_mps2=float(gravity_mps2), info=info)
