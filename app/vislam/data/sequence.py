"""The measurement container of the visual-inertial family and its per-frame view.

Frames (names say which): ``w`` world, ``i`` IMU/body (x forward, y left, z up), ``c`` left camera
(x right, y down, z forward). ``T_a_b`` maps b-frame points into frame a.

A :class:`VISequence` is iterated frame by frame (:class:`ViFrame`): that iteration is what
:func:`app.core.estimator.run_estimator` feeds to each estimator's ``step``.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from factors.se3 import inv_se3
from factors.stereo import StereoCalib

# IMU samples whose stamp is within this of a camera stamp count as taken at that stamp [s]
IMU_STAMP_TOL_S = 1e-9


@dataclass(frozen=True)
class ImuSamples:
    """Raw IMU samples: (n,) stamps, (n, 3) body-frame specific force [m/s^2] and angular rate [rad/s]."""

    stamps_s: np.ndarray
    accel_mps2: np.ndarray
    gyro_radps: np.ndarray


def _interpolated(imu: ImuSamples, j: int, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(accel, gyro)`` linearly interpolated at ``t_s`` between samples ``j`` and ``j + 1``."""
    st = imu.stamps_s
    f = (t_s - st[j]) / (st[j + 1] - st[j])
    return (imu.accel_mps2[j] + f * (imu.accel_mps2[j + 1] - imu.accel_mps2[j]),
            imu.gyro_radps[j] + f * (imu.gyro_radps[j + 1] - imu.gyro_radps[j]))


def imu_window(imu: ImuSamples, t0_s: float, t1_s: float) -> ImuSamples:
    """The samples of the camera interval ``[t0_s, t1_s]``: one at ``t0_s``, the raw samples strictly
    between, one at ``t1_s``. An end stamp within IMU_STAMP_TOL_S of a raw sample takes that sample
    unchanged (EuRoC, the simulator: camera stamps are IMU sample times); an end between two samples gets
    the linear interpolation of its bracketing samples at the stamp, so the stretch from the previous
    camera stamp to the first raw sample after it is integrated too. Beyond the first / last raw sample
    the window starts / ends at that sample (no extrapolation)."""
    st = imu.stamps_s
    n = len(st)
    i0 = max(int(np.searchsorted(st, t0_s + IMU_STAMP_TOL_S, side="right")) - 1, 0)  # last at/before t0
    i1 = min(int(np.searchsorted(st, t1_s - IMU_STAMP_TOL_S, side="left")), n - 1)    # first at/after t1
    i1 = max(i1, i0)
    stamps = st[i0:i1 + 1].copy()
    acc = imu.accel_mps2[i0:i1 + 1].copy()
    gyr = imu.gyro_radps[i0:i1 + 1].copy()
    if stamps[0] < t0_s - IMU_STAMP_TOL_S and i0 + 1 < n:
        stamps[0] = t0_s
        acc[0], gyr[0] = _interpolated(imu, i0, t0_s)
    if stamps[-1] > t1_s + IMU_STAMP_TOL_S and i1 >= 1 and len(stamps) > 1:
        stamps[-1] = t1_s
        acc[-1], gyr[-1] = _interpolated(imu, i1 - 1, t1_s)
    return ImuSamples(stamps, acc, gyr)


def raw_imu_span(imu: ImuSamples, t0_s: float, t1_s: float) -> ImuSamples:
    """The raw samples from the last at or before ``t0_s`` through the first at or after ``t1_s`` (no
    interpolation: a truncated sequence's ``raw_imu``, from which every frame window can be cut)."""
    st = imu.stamps_s
    i0 = max(int(np.searchsorted(st, t0_s + IMU_STAMP_TOL_S, side="right")) - 1, 0)
    i1 = min(int(np.searchsorted(st, t1_s - IMU_STAMP_TOL_S, side="left")), len(st) - 1)
    return ImuSamples(st[i0:i1 + 1], imu.accel_mps2[i0:i1 + 1], imu.gyro_radps[i0:i1 + 1])


def integrate_interval(pim, imu: ImuSamples, t1_s: float, trapezoid: bool = True) -> None:
    """Add one frame interval's samples (a frame's ``imu``: :func:`imu_window`, from a sample at the
    previous stamp through one at this stamp) up to ``t1_s`` to a GTSAM preintegration ``pim``. ``trapezoid``: each sub-interval with the mean of
    its two samples (the samples are instantaneous; holding the first one over dt is a first-order error:
    noise-free, 200 Hz, 30 s, 0.50 m position drift, docs/vislam.md); else the first sample held (Euler)."""
    st = imu.stamps_s
    for i in range(len(st) - 1):
        if st[i] >= t1_s - IMU_STAMP_TOL_S:
            break
        dt = min(st[i + 1], t1_s) - st[i]
        if dt > 0:
            if trapezoid:
                a = 0.5 * (imu.accel_mps2[i] + imu.accel_mps2[i + 1])
                om = 0.5 * (imu.gyro_radps[i] + imu.gyro_radps[i + 1])
            else:
                a, om = imu.accel_mps2[i], imu.gyro_radps[i]
            pim.integrateMeasurement(a, om, dt)


@dataclass(frozen=True)
class ViFrame:
    """The measurements of camera frame ``k``.

    linear_velocity_mps / angular_velocity_radps: the body twist measured at this frame; it carries the
    body from this frame to the next (``T_{k+1} = T_k exp(tau_k [v_k; w_k])``), so an estimator applies
    it when the next frame arrives. obs_ids (n,) landmark ids and obs_z (n, 4) ``(uL, vL, uR, vR)`` pixels
    seen now. imu: raw IMU samples from the previous camera stamp through the first sample at or after
    this one (:func:`imu_window`: interpolated at the stamps when they fall between samples); None at frame 0
    or without raw IMU.
    """

    k: int
    stamp_s: float
    linear_velocity_mps: np.ndarray
    angular_velocity_radps: np.ndarray
    obs_ids: np.ndarray
    obs_z: np.ndarray
    imu: ImuSamples | None = None

    @property
    def twist(self) -> np.ndarray:
        """``[v; w]`` (6,) measured at this frame."""
        return np.r_[self.linear_velocity_mps, self.angular_velocity_radps]


@dataclass
class VISequence:
    """The measurements of a stereo visual-inertial sequence with T frames: all an estimator gets (the
    ground truth is a separate :class:`ViGroundTruth`, seen by evaluation only).

    linear_velocity_mps / angular_velocity_radps: (T, 3) IMU-frame body twist at each frame; the
    motion from frame t to t+1 uses the twist at t over ``tau_t = stamps_s[t+1] - stamps_s[t]``.
    obs_ids[t]: (n_t,) landmark ids seen at frame t (ascending); obs_z[t]: (n_t, 4) ``(uL, vL, uR, vR)``;
    ids are below num_landmarks. T_w_i0: the initial IMU pose, which fixes the gauge (identity: world = IMU
    frame of frame 0; ``info["initial_pose"]`` says where it comes from). world_z_up: the world frame of
    T_w_i0 is gravity-aligned with z up (what the IMU-preintegration graph needs). raw_imu: raw samples
    (simulator only).
    """

    name: str
    stamps_s: np.ndarray
    linear_velocity_mps: np.ndarray
    angular_velocity_radps: np.ndarray
    obs_ids: list[np.ndarray]
    obs_z: list[np.ndarray]
    num_landmarks: int
    calib: StereoCalib
    T_c_i: np.ndarray
    T_w_i0: np.ndarray = field(default_factory=lambda: np.eye(4))
    world_z_up: bool = False
    raw_imu: ImuSamples | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return len(self.stamps_s)

    @property
    def T_i_c(self) -> np.ndarray:
        return inv_se3(self.T_c_i)

    def __iter__(self) -> Iterator[ViFrame]:
        """The frames in order, each with the raw IMU samples of the interval that ends at it."""
        imu = self.raw_imu
        for k in range(self.num_frames):
            window = None
            if imu is not None and k > 0:
                window = imu_window(imu, float(self.stamps_s[k - 1]), float(self.stamps_s[k]))
            yield ViFrame(k, float(self.stamps_s[k]), self.linear_velocity_mps[k], self.angular_velocity_radps[k],
                          self.obs_ids[k], self.obs_z[k], window)

    def truncated(self, n: int) -> VISequence:
        """The first ``n`` frames."""
        return dataclasses.replace(self, stamps_s=self.stamps_s[:n], linear_velocity_mps=self.linear_velocity_mps[:n],
                                   angular_velocity_radps=self.angular_velocity_radps[:n],
                                   obs_ids=self.obs_ids[:n], obs_z=self.obs_z[:n])


@dataclass
class ViGroundTruth:
    """What the data knows but no estimator may see: evaluation's reference.

    stamps_s / T_w_i: (N,) and (N, 4, 4) true IMU poses in the dataset's world frame (None: no ground truth);
    landmarks_w: (M, 3) true landmark positions by id; accel_bias_mps2 / gyro_bias_radps: (K, 3) true IMU
    biases at the raw IMU stamps; v_w_mps: (T, 3) true world velocity at the camera frames; info: what
    evaluation reports about it (file, frames, path length, simulated outliers).
    """

    stamps_s: np.ndarray | None = None
    T_w_i: np.ndarray | None = None
    landmarks_w: np.ndarray | None = None
    accel_bias_mps2: np.ndarray | None = None
    gyro_bias_radps: np.ndarray | None = None
    v_w_mps: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)


def first_features(frame: ViFrame, max_per_frame: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The frame's observations, at most ``max_per_frame`` (lowest landmark ids: a kept landmark keeps its
    whole track); all of them for None."""
    if not max_per_frame:
        return frame.obs_ids, frame.obs_z
    return frame.obs_ids[:max_per_frame], frame.obs_z[:max_per_frame]
