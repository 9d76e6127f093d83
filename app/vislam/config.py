"""Config schema of the visual-inertial SLAM family (ECE 276A report vs GTSAM smoothing)."""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from app.core.config import PathName, StrictModel, check_unique_estimator_names
from app.vislam.msckf_config import MsckfConfig

PositiveFloat = Annotated[float, Field(gt=0.0)]


class VislamNoiseConfig(StrictModel):
    """Noise the estimators assume, shared by the EKFs and the GTSAM graphs unless a key says otherwise
    (the simulator's true noise is in the dataset section). Sigmas (standard deviations) or, for the raw
    IMU, continuous-time densities."""

    sigma_px: PositiveFloat = Field(2.0, description="Pixel noise sigma of each of (uL, vL, uR, vR) [px].")
    stereo_row: Literal["left", "mean", "both"] = Field(
        "left", description="The stereo measurement of the EKFs, the per-frame track gate and the graphs "
        "(factors.stereo.stereo_rows): 'left' = the 3 numbers (uL, vL, uR), vR unused; 'mean' = (uL, (vL + vR) / 2, "
        "uR) with sigma_px / sqrt(2) on the row, the information of independent vL and vR; 'both' = the 4 numbers "
        "as independent (EKF; the graphs' 3-number StereoPoint2 (uL, uR, v) carries exactly that information as "
        "'mean' and uses it). On the ECE 276A files vL - vR has std 0.35-0.40 px, not sqrt(2) sigma_px: the two "
        "rows are one number, and 'mean' / 'both' count it twice (docs/vislam_real_drives.md, section 8).")
    motion_sigma_v_mps: PositiveFloat = Field(
        0.5, description="Linear-velocity noise sigma [m/s]; per step W_v = (tau * sigma)^2 [m^2].")
    motion_sigma_w_radps: PositiveFloat = Field(
        0.05, description="Angular-velocity noise sigma [rad/s]; per step W_w = (tau * sigma)^2 [rad^2].")
    nonholonomic_sigma_mps: tuple[PositiveFloat, PositiveFloat] | PositiveFloat | None = Field(
        None, description="Velocity-input estimators (dead_reckoning, visual_mapping, ekf_vislam, isam2, batch, "
        "fixed_lag; the *_preint graphs integrate raw IMU and reject the key): [sigma_lateral, sigma_vertical] [m/s] "
        "(one number: the same sigma on both) "
        "of the non-holonomic constraint of a ground vehicle, a zero pseudo-measurement of the body y and z "
        "velocity fused per axis with the measured one of sigma motion_sigma_v_mps (factors/vehicle_motion.py): "
        "v' = v s_n^2 / (s_m^2 + s_n^2), sigma'^2 = s_m^2 s_n^2 / (s_m^2 + s_n^2). The fusion is applied to the "
        "sequence's velocities by every estimator before its first frame (app.vislam.outliers.nonholonomic_sequence: "
        "the fused twist drives its motion and its track gate), and the per-axis sigma is the one motion noise of "
        "the EKF's W, the track gate and the graphs' between factors (app.vislam.outliers.motion_step_sigmas). "
        "null: no constraint (the measured velocity, sigma motion_sigma_v_mps on every axis).")
    prior_sigma_m: PositiveFloat = Field(1e-3, description="Initial-pose sigma, translation [m].")
    prior_sigma_rad: PositiveFloat = Field(1e-4, description="Initial-pose sigma, rotation [rad].")
    landmark_sigma_floor_m: float = Field(
        0.0, ge=0.0, description="EKF: added in quadrature to the triangulated landmark sigma [m].")
    landmark_prior_sigma_m: PositiveFloat | None = Field(
        50.0, description="GTSAM: weak prior on each landmark's triangulated initial value [m]; null = none.")
    accel_noise_density: PositiveFloat = Field(
        0.01, description="*_preint: accelerometer white-noise density [m/s^2/sqrt(Hz)] (GTSAM's accelerometer "
        "covariance is its square). The simulator's own value is dataset.accel_noise_density.")
    gyro_noise_density: PositiveFloat = Field(
        1e-3, description="*_preint: gyro white-noise density [rad/s/sqrt(Hz)].")
    accel_bias_rw_density: PositiveFloat = Field(
        1e-3, description="*_preint: accelerometer bias random-walk density [m/s^3/sqrt(Hz)].")
    gyro_bias_rw_density: PositiveFloat = Field(
        1e-5, description="*_preint: gyro bias random-walk density [rad/s^2/sqrt(Hz)].")
    initial_velocity_sigma_mps: PositiveFloat | None = Field(
        None, description="*_preint: sigma of the prior on the initial world velocity, which is the first "
        "measured body velocity rotated by the initial pose [m/s]; null = motion_sigma_v_mps (that "
        "measurement's sigma).")
    bias_prior_sigma_accel_mps2: PositiveFloat = Field(
        0.1, description="*_preint: sigma of the zero prior on the initial accelerometer bias [m/s^2].")
    bias_prior_sigma_gyro_radps: PositiveFloat = Field(
        0.01, description="*_preint: sigma of the zero prior on the initial gyro bias [rad/s].")
    recovery_landmark_prior_sigma_m: PositiveFloat = Field(
        100.0, description="GTSAM: prior sigma put on every landmark when the solver throws (an "
        "indeterminant system) and the smoother is rebuilt [m] (extra.indeterminant_recoveries).")
    imu_integration_sigma: PositiveFloat = Field(
        1e-4, description="*_preint: GTSAM's integration-uncertainty sigma (setIntegrationCovariance gets its "
        "square): the error of integrating the samples, on top of the sensor noise.")

    gyro_bias_prior_sigma_radps: PositiveFloat | None = Field(
        None, description="Velocity input (ekf_vislam and the graphs isam2 / batch / fixed_lag, one model): a gyro "
        "bias b (3, rad/s, body frame) estimated with a zero-mean prior of this sigma per axis; the motion uses "
        "u - [0; b]. The EKF holds it in its joint state (needs ekf.pose_error 'invariant'), the graphs as a "
        "Vector3 variable. null: no bias. (The *_preint graphs have their own biases: bias_prior_sigma_gyro_radps.)")
    gyro_bias_walk_radps_per_sqrt_s: float = Field(
        0.0, ge=0.0, description="gyro_bias_prior_sigma_radps set: random-walk density of that bias "
        "[rad/s/sqrt(s)]: per step the EKF's bias variance grows by tau times its square, and the graphs get one "
        "bias variable per frame joined by a random walk of sigma density * sqrt(tau); 0 = one constant bias.")

    @field_validator("nonholonomic_sigma_mps")
    @classmethod
    def _both_axes(cls, v: tuple[float, float] | float | None) -> tuple[float, float] | None:
        return (v, v) if isinstance(v, float) else v

    @model_validator(mode="after")
    def _walk_needs_bias(self) -> "VislamNoiseConfig":
        if self.gyro_bias_prior_sigma_radps is None and self.gyro_bias_walk_radps_per_sqrt_s != 0.0:
            raise ValueError("gyro_bias_walk_radps_per_sqrt_s applies only with gyro_bias_prior_sigma_radps set")
        return self


class VislamEkfConfig(StrictModel):
    gate_probability: Annotated[float, Field(gt=0.0, le=1.0)] = Field(
        0.999, description="Chi-square Mahalanobis gate probability (degrees of freedom: the rows of "
        "noise.stereo_row, 3 or 4); 1.0 disables gating.")
    min_disparity_px: PositiveFloat = Field(1.0, description="Observations with smaller disparity are not "
                                            "triangulated into new landmarks [px].")
    max_depth_m: PositiveFloat = Field(80.0, description="Landmarks triangulated farther are not initialised [m].")
    marginalize_after_frames: int = Field(
        1, ge=1, description="A landmark not observed for this many frames is marginalised out of the joint state.")
    max_epipolar_px: PositiveFloat = Field(
        5.0, description="Observations with |vL - vR| above this [px] (or disparity <= 0) are dropped.")
    delayed_init: bool = Field(True, description="Initialise a landmark only when the triangulations of two "
                               "consecutive frames agree (chi2(3) at gate_probability); rejects outlier-first tracks.")
    posterior_check: bool = Field(True, description="Re-gate observations on their posterior residual (pixel "
                                  "noise only), drop outliers and redo the update.")
    iterations: int = Field(1, ge=1, description="Update iterations (>1: iterated EKF). Measured WORSE on the "
                            "simulator (Cartesian landmarks: ATE 0.11 -> 0.96 m at 3; inverse depth, 4 seeds: 0.114 -> "
                            "0.657 m at 2) and not monotonic on ECE 276A 2020/0027 (1 / 2 / 3 / 5 / 10: 4.31 / 3.30 / "
                            "3.60 / 4.45 / 4.51 m; docs/vislam_real_drives.md section 10).")
    landmark_param: Literal["inverse_depth", "cartesian"] = Field(
        "inverse_depth", description="'inverse_depth': [alpha, beta, rho] anchored in the first camera (linear in "
        "the stereo pixels, so the initial Gaussian is exact); 'cartesian': world point from one stereo "
        "triangulation (skewed at 20-60 m: trajectory 0.7 % short on the simulator, docs/vislam.md).")
    pose_error: Literal["invariant", "report"] = Field(
        "invariant", description="'invariant': right-invariant (world-frame) pose error with landmark errors "
        "coupled to it (consistent); 'report': the report's body-frame error and odot Jacobian.")
    iteration_step_tol: PositiveFloat = Field(
        1e-6, description="Iterated update (iterations > 1): stop when no state component moves more than "
        "this between iterations (m, rad, inverse-depth units).")
    first_observation_clone: bool = Field(
        False, description="delayed_init: keep a clone of the previous frame's pose in the joint state (stochastic "
        "cloning) and initialise a landmark that passes the two-frame check from its FIRST observation at that "
        "clone; its second observation then updates it in the same frame (the new landmark constrains the "
        "previous-to-current motion, as in the graphs). Off: the landmark enters at its second observation "
        "(docs/vislam_real_drives.md, section 10).")

    @model_validator(mode="after")
    def _clone_needs_delayed_init(self) -> "VislamEkfConfig":
        if self.first_observation_clone and not self.delayed_init:
            raise ValueError("first_observation_clone applies only with delayed_init: true")
        return self


class VislamTracksConfig(StrictModel):
    """Per-frame outlier rejection of the stereo tracks, shared by the EKF and the GTSAM graphs
    (app/vislam/outliers.py): the same observations reach every estimator."""

    frame_gate: bool = Field(
        False, description="Gate each observation of a track seen in the previous frame against its prediction "
        "from that observation and the measured motion (noise.sigma_px on both frames, noise.motion_sigma_* "
        "over the interval), on the rows of noise.stereo_row: rejected beyond chi2(3 or 4 rows, frame_gate_probability).")
    frame_gate_probability: Annotated[float, Field(gt=0.0, lt=1.0)] = Field(
        0.999, description="frame_gate: chi-square probability of the gate (dof = the rows of noise.stereo_row; "
        "0.999: 16.3 for 3 rows, 18.5 for 4).")
    on_reject: Literal["split", "drop"] = Field(
        "split", description="frame_gate: a rejected observation starts a NEW landmark with the rest of its "
        "track ('split': the tracker re-seeded the track on another scene point) or is discarded and the track "
        "keeps its id ('drop').")
    split_after_rejections: int = Field(
        1, ge=1, description="frame_gate with on_reject 'split': a track splits only at its n-th CONSECUTIVE "
        "rejected observation; the rejected ones before are dropped and its next observation is gated against "
        "its last accepted one over the gap (the composed measured motion and its covariance). 1 = split at the "
        "first rejection. The same for the EKF and the graphs; the EKF keeps a held track's landmark in its state "
        "(docs/vislam_real_drives.md, section 9: on the ECE 276A files most tracks that pass again after a drop are "
        "another scene point).")

    @model_validator(mode="after")
    def _gate_keys(self) -> "VislamTracksConfig":
        if not self.frame_gate:
            for k in ("frame_gate_probability", "on_reject", "split_after_rejections"):
                if getattr(self, k) != type(self).model_fields[k].default:
                    raise ValueError(f"{k} applies only with frame_gate: true")
        if self.on_reject != "split" and self.split_after_rejections != 1:
            raise ValueError("split_after_rejections applies only with on_reject: split")
        return self


class Ece276aDatasetConfig(StrictModel):
    kind: Literal["ece276a"] = Field(
        "ece276a", description="Selects this dataset section: an ECE 276A visual-inertial .npz file (KITTI "
        "stereo features + body velocities).")
    path: str = Field(description="The .npz file, relative to the data root.")
    ground_truth: str | None = Field(None, description="Optional KITTI odometry poses file (relative to the data root).")
    extrinsic: Literal["auto", "as_stored", "inverted"] = Field(
        "auto", description="'auto': key name checked against geometry; the others override the detection.")
    extrinsic_translation: Literal["as_stored", "camera_position_in_imu"] = Field(
        "camera_position_in_imu", description="How the stored extrinsic's translation column t is read (the rotation's "
        "direction is `extrinsic`'s): 'as_stored' keeps t as the translation of the normalised T_c_i; "
        "'camera_position_in_imu' takes t as the camera's position in IMU axes, T_c_i = [R | -R t]. The ECE 276A "
        "files store t = (1.144, -0.313, 0.727) m: as T_c_i's translation the camera sits 0.73 m behind, 1.14 m "
        "left of and 0.31 m below the IMU; as the camera's position it is 1.14 m forward, 0.31 m right and 0.73 m "
        "up, the KITTI rig's layout (KITTI calibration: ~1.08 m forward, ~0.32 m right, ~0.72 m up). Measured "
        "without ground truth: each track's next pixels in turns predicted 2.7x better with the second reading on "
        "2019/0027 and 2019/0020 (docs/vislam_real_drives.md sections 15.6, 16). The ground-truth IMU poses are "
        "converted through the same extrinsic. The default is the reading all four known files need (for a "
        "stored imu_T_cam both readings agree); 'as_stored' reproduces the reading used before.")
    max_frames: int | None = Field(None, ge=2, description="Use only the first N frames.")
    twist_sample: Literal["start", "end"] = Field(
        "end", description="Which of the file's twist samples (linear_velocity, rotational_velocity) carries the "
        "motion from frame k to k+1, for every estimator and the track gate: 'start' the sample at frame k (the "
        "file read as stored), 'end' the sample at frame k+1 (the file's twist at frame t is the motion of the "
        "interval ending at t; the last frame keeps its own sample, no interval starts there). Measured without "
        "ground truth on the 2019 files: each track's next pixels predicted from the twist, median |uL error| "
        "0.646 -> 0.283 px (2019/0027), 0.612 -> 0.433 (2019/0020), 0.890 -> 0.759 (2019/0042) from 'start' to "
        "'end' (docs/vislam_real_drives.md section 15); with the camera-position extrinsic 'end' fits best on all "
        "four files (section 16), hence the default.")


class ViSimDatasetConfig(StrictModel):
    kind: Literal["vi_sim"] = Field(
        "vi_sim", description="Selects this dataset section: the seeded visual-inertial simulator (KITTI-like "
        "stereo, body velocities, raw IMU; exact ground truth; seeded by the experiment's `seed`).")
    duration_s: PositiveFloat = Field(30.0, description="Length of the generated drive [s] ('generated' only).")
    camera_rate_hz: PositiveFloat = Field(
        10.0, description="Camera (and body-velocity) rate [Hz]; for 'file' with KITTI poses (no stamps), the "
        "rate assigned to the poses.")
    imu_rate_hz: Annotated[float, Field(ge=100.0)] = Field(
        200.0, description="Raw IMU rate [Hz] ('generated' only); rounded to an integer multiple of "
        "camera_rate_hz.")
    trajectory: Literal["generated", "file"] = Field(
        "generated", description="'generated': a smooth car-like drive (sums of sinusoids) with raw IMU; 'file': "
        "the poses of trajectory_file as the camera frames (TUM stamps, or camera_rate_hz for KITTI poses); no raw "
        "IMU, so no *_preint estimators.")
    trajectory_file: str | None = Field(None, description="TUM/KITTI poses (relative to the data root) for 'file'.")
    speed_mps: PositiveFloat = Field(
        8.0, description="Mean forward speed of the generated drive [m/s] (varies by +-25 %).")
    num_landmarks: int = Field(2000, ge=1, description="Landmarks scattered left and right of the path.")
    landmark_lateral_m: tuple[float, float] = Field(
        (4.0, 30.0), description="Lateral distance range of the landmarks from the path (either side) [m].")
    landmark_height_m: tuple[float, float] = Field(
        (-1.5, 8.0), description="Height range of the landmarks relative to the body at their anchor [m].")
    landmark_along_m: tuple[float, float] = Field(
        (-10.0, 40.0), description="Along-track range of the landmarks relative to their anchor frame [m].")
    min_depth_m: PositiveFloat = Field(2.0, description="A landmark is observed only beyond this camera depth [m].")
    max_depth_m: PositiveFloat = Field(60.0, description="... and only below this camera depth [m].")
    min_disparity_px: PositiveFloat = Field(
        2.0, description="A landmark is observed only with at least this true disparity [px]; outliers get a "
        "random disparity between this and outlier_max_disparity_px.")
    outlier_max_disparity_px: PositiveFloat = Field(60.0, description="Largest disparity of an outlier [px].")
    image_width_px: int = Field(1241, ge=1, description="Image width: observations have 0 <= uL, uR < width [px] "
                                "(KITTI; the calibration is KITTI's).")
    image_height_px: int = Field(376, ge=1, description="Image height: observations have 0 <= vL < height [px].")
    track_length_frames: int = Field(
        20, ge=2, description="A landmark is observed for at most this many consecutive frames after it is first "
        "seen; an ended track never restarts [frames].")
    max_features_per_frame: int = Field(
        200, ge=1, description="Observations per frame at most (live tracks first, then new ones at random).")
    sigma_px: PositiveFloat = Field(1.0, description="True pixel noise sigma [px].")
    pixel_noise_autocorrelation: Annotated[float, Field(ge=0.0, lt=1.0)] = Field(
        0.0, description="Lag-1 autocorrelation rho of the pixel noise along a track: per landmark and pixel "
        "number an AR(1) across consecutive frames, e_k = rho e_(k-1) + sqrt(1 - rho^2) n_k with n_k ~ "
        "N(0, sigma_px^2), so the marginal sigma stays sigma_px (a track's first frame draws n_k alone). "
        "0 = independent noise (the draws of earlier versions, bit for bit).")
    outlier_prob: Annotated[float, Field(ge=0.0, le=1.0)] = Field(
        0.01, description="Probability that an observation is replaced by a random pixel (same row in both "
        "images, positive disparity).")
    velocity_noise_mps: float = Field(0.1, ge=0.0, description="True body-velocity noise sigma [m/s] (per sample).")
    velocity_noise_radps: float = Field(0.005, ge=0.0, description="True angular-velocity noise sigma [rad/s].")
    accel_noise_density: float = Field(0.01, ge=0.0, description="True accelerometer white-noise density "
                                       "[m/s^2/sqrt(Hz)] (the estimators are told noise.accel_noise_density).")
    gyro_noise_density: float = Field(1e-3, ge=0.0, description="True gyro white-noise density [rad/s/sqrt(Hz)].")
    accel_bias_rw_density: float = Field(1e-3, ge=0.0, description="True accelerometer bias random-walk density "
                                         "[m/s^3/sqrt(Hz)].")
    gyro_bias_rw_density: float = Field(1e-5, ge=0.0, description="True gyro bias random-walk density "
                                        "[rad/s^2/sqrt(Hz)].")
    accel_bias_init_mps2: float = Field(0.05, ge=0.0, description="Sigma of the initial accelerometer bias "
                                        "(per axis) [m/s^2].")
    gyro_bias_init_radps: float = Field(0.002, ge=0.0, description="Sigma of the initial gyro bias (per axis) "
                                        "[rad/s].")
    gravity_mps2: PositiveFloat = Field(9.81, description="True gravity magnitude of the simulated z-up world "
                                        "[m/s^2] (the estimators use gtsam.gravity_mps2).")
    velocity_sampling: Literal["interval", "instantaneous"] = Field(
        "interval", description="Body velocities: the constant twist carrying frame k to k+1 (exact for the "
        "EKF's motion model) or the instantaneous twist at t_k (includes discretisation error).")
    initial_pose: Literal["identity", "ground_truth"] = Field(
        "identity", description="The initial IMU pose given to the estimators (their gauge): 'identity' = world "
        "is the IMU frame of frame 0 (nothing from the truth; evaluation expresses the ground truth in it); "
        "'ground_truth' = the true first pose in the gravity-aligned world, which the *_preint estimators need "
        "(the simulated data has no other source of the gravity direction at frame 0; metrics.json "
        "dataset.initial_pose says so).")


    @field_validator("landmark_lateral_m", "landmark_height_m", "landmark_along_m")
    @classmethod
    def _increasing(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not v[0] < v[1]:
            raise ValueError(f"range must be (low, high) with low < high, got {v}")
        return v

    @field_validator("max_depth_m")
    @classmethod
    def _depths(cls, v: float, info) -> float:
        if "min_depth_m" in info.data and not v > info.data["min_depth_m"]:
            raise ValueError(f"max_depth_m ({v}) must exceed min_depth_m ({info.data['min_depth_m']})")
        return v

    @model_validator(mode="after")
    def _trajectory_keys(self) -> "ViSimDatasetConfig":
        if self.trajectory == "file":
            if not self.trajectory_file:
                raise ValueError("trajectory 'file' needs trajectory_file")
            default = ViSimDatasetConfig()
            changed = [k for k in GENERATED_ONLY_KEYS if getattr(self, k) != getattr(default, k)]
            if changed:
                raise ValueError(f"{changed[0]} applies only to trajectory 'generated' (a file trajectory has "
                                 "its own stamps and no raw IMU)")
        elif self.trajectory_file is not None:
            raise ValueError("trajectory_file applies only to trajectory 'file'")
        return self


# simulator keys of the generated drive and its raw IMU; a file trajectory has its poses' stamps and twists
GENERATED_ONLY_KEYS = ("duration_s", "imu_rate_hz", "speed_mps", "velocity_sampling", "accel_noise_density",
                       "gyro_noise_density", "accel_bias_rw_density", "gyro_bias_rw_density", "accel_bias_init_mps2",
                       "gyro_bias_init_radps", "gravity_mps2")


class EurocEqvioDatasetConfig(StrictModel):
    kind: Literal["euroc_eqvio"] = Field(
        "euroc_eqvio", description="Selects this dataset section: EuRoC MAV monocular feature tracks + raw IMU "
        "in the eqvio csv format (app/vislam/data/euroc.py), for the monocular VIO estimators.")
    path: str = Field(
        "gtsam:eqvio_processed_30s.csv", description="The measurement csv: 'gtsam:NAME' = "
        "gtsam.findExampleDataFile(NAME) (the wheel ships 30 s of V1_01_easy), otherwise relative to the data root.")
    ground_truth: str | None = Field(
        "euroc_mav/V1_01_easy/groundtruth_20hz.csv", description="EuRoC ground-truth csv (time ns, pose, "
        "velocity, biases), relative to the data root; null = no evaluation against ground truth.")
    max_frames: int | None = Field(None, ge=2, description="Use only the first N camera frames (null = all).")
    still_s: PositiveFloat = Field(
        4.0, description="Static-start initialisation: the first seconds the vehicle stands still; their mean "
        "gyro is the initial gyro bias and their mean specific force the gravity direction (app/vislam/vio_init.py).")
    init_accel_bias: Literal["along_gravity", "zero"] = Field(
        "along_gravity", description="Static start: initial accelerometer bias = (|mean specific force| - "
        "gravity) along its direction (the only observable part at rest), or zero.")
    initial_state: Literal["static_start", "ground_truth"] = Field(
        "static_start", description="Initial state of every estimator: 'static_start' = from the IMU of the "
        "still seconds (measurements only); 'ground_truth' = the ground-truth pose tilt, velocity and biases at "
        "frame 0 (yaw and position still zero), for diagnosis only: metrics.json dataset.initial_state says so.")


VislamDatasetConfig = Annotated[Ece276aDatasetConfig | ViSimDatasetConfig | EurocEqvioDatasetConfig,
                                Field(discriminator="kind")]

EstimatorName = Literal["dead_reckoning", "visual_mapping", "ekf_vislam", "isam2", "batch", "isam2_preint", "batch_preint",
                        "fixed_lag", "fixed_lag_preint", "imu_only", "vio_isam2", "vio_fixed_lag", "vio_batch", "msckf"]
# the noise keys the monocular VIO estimators read (filter and smoothers: one noise section)
VIO_NOISE_KEYS = ("sigma_px", "accel_noise_density", "gyro_noise_density", "accel_bias_rw_density",
                  "gyro_bias_rw_density", "imu_integration_sigma", "prior_sigma_m", "prior_sigma_rad",
                  "initial_velocity_sigma_mps", "bias_prior_sigma_accel_mps2", "bias_prior_sigma_gyro_radps")
# the monocular visual-inertial estimators (dataset kind euroc_eqvio, and only they run on it)
MONO_ESTIMATORS = ("imu_only", "vio_isam2", "vio_fixed_lag", "vio_batch", "msckf")
# the velocity-input estimators that estimate a gyro bias with noise.gyro_bias_prior_sigma_radps
GYRO_BIAS_ESTIMATORS = ("ekf_vislam", "isam2", "batch", "fixed_lag")
# ... and the noise keys of that bias model (one for the filter and the graphs)
GYRO_BIAS_NOISE_KEYS = ("gyro_bias_prior_sigma_radps", "gyro_bias_walk_radps_per_sqrt_s")
# the VIO smoothers (config section vio)
VIO_GRAPH_ESTIMATORS = ("vio_isam2", "vio_fixed_lag", "vio_batch")


class VioConfig(StrictModel):
    """Monocular VIO smoothers (app/vislam/vio_smoothers.py); the noise values are the noise section's."""

    vision_factor: Literal["projection", "smart"] = Field(
        "projection", description="'projection': GenericProjectionFactorCal3_S2 on triangulated landmarks under "
        "a Huber kernel; 'smart': SmartProjectionPoseFactorCal3_S2 per track (no robust kernel: GTSAM smart "
        "factors take only isotropic noise; vio_isam2 / vio_batch only).")
    keyframe_every: int = Field(2, ge=1, description="A keyframe (IMU factor, vision factors, solver update) "
                                "every N camera frames; the frames between are IMU predictions (30 s fixed lag: "
                                "every frame 0.0250 m, every 2nd 0.0236 m at half the step time, docs/vislam.md).")
    huber_px: PositiveFloat = Field(
        1.0, description="projection: Huber threshold on the reprojection error [px] (GTSAM's k = huber_px / "
        "noise.sigma_px on the whitened 2-vector norm). 30 s fixed lag: 3 px 0.0250 m, 1.5 px 0.0149 m, 1 px "
        "0.0141 m (the data's outlier tracks, docs/vislam.md).")
    min_track_observations: int = Field(
        3, ge=2, description="Keyframe observations a track needs before it is triangulated into a landmark.")
    max_pending_observations: int = Field(
        10, ge=2, description="projection: observations kept per not-yet-triangulated track; when full, the "
        "oldest is dropped after each failed triangulation.")
    min_parallax_deg: PositiveFloat = Field(
        1.0, description="projection: triangulation check, the widest angle between the track's rays [deg].")
    min_depth_m: PositiveFloat = Field(0.2, description="Triangulation check: depth in every camera above this "
                                       "(cheirality) [m] (projection).")
    max_depth_m: PositiveFloat = Field(
        30.0, description="Triangulation check: depth in every camera below this [m] (projection); smart: "
        "setLandmarkDistanceThreshold.")
    max_reprojection_px: PositiveFloat = Field(
        4.0, description="Triangulation check: every observation reprojects within this [px] (projection: the "
        "worst is dropped and the track re-triangulated while not); smart: setDynamicOutlierRejectionThreshold.")
    rank_tolerance_px: PositiveFloat = Field(
        1.0, description="smart: SmartProjectionParams.setRankTolerance, in MEASUREMENT units (pixels here; "
        "the same value with normalised coordinates rejects every track: docs/vislam.md).")
    obs_gate_px: PositiveFloat = Field(
        20.0, description="projection: a new observation of a landmark becomes a factor only if it is within "
        "this of the landmark reprojected at the predicted pose [px].")
    relinearize_threshold: PositiveFloat = Field(0.1, description="iSAM2 / fixed lag: relinearisation "
                                                 "threshold (tangent units: rad, m, m/s).")
    relinearize_skip: int = Field(10, ge=1, description="iSAM2 / fixed lag: check relinearisation every N updates "
                                  "(1 with threshold 0.01: iSAM2 264 ms/frame on the 30 s, 0.0343 m; 10 / 0.1: "
                                  "21 ms, 0.0365 m in the same load).")
    zupt: bool = Field(True, description="Zero-velocity prior v_w = 0 on keyframes whose tracks stand still "
                       "(the static start gives no parallax).")
    zupt_max_disparity_px: PositiveFloat = Field(
        0.6, description="Still keyframe: median pixel motion since the previous frame of the tracks seen in both "
        "below this [px] (the filter's msckf.zupt_max_disparity_px test).")
    zupt_sigma_mps: PositiveFloat = Field(0.01, description="Sigma of the zero-velocity prior [m/s].")
    imu_factor: Literal["imu_between", "combined"] = Field(
        "imu_between", description="IMU factor between keyframes: 'imu_between' = ImuFactor + "
        "BetweenFactorConstantBias (bias walk sigma = density * sqrt(dt)); 'combined' = CombinedImuFactor (needs "
        "isam2_factorization QR in iSAM2 / fixed lag: Cholesky threw on a one-interval static graph, docs/vislam.md).")
    isam2_factorization: Literal["QR", "CHOLESKY"] = Field(
        "CHOLESKY", description="iSAM2 / fixed lag: elimination factorisation (GTSAM ISAM2Params.factorization). "
        "Without the zero-velocity prior and with keyframes every frame, CHOLESKY threw "
        "IndeterminantLinearSystem on V1_01 once the vehicle moves "
        "(x107; x125 with vision off: an ill-conditioned IMU chain, docs/vislam.md); QR factorised it.")
    isam2_marginals: Literal["batch", "incremental"] = Field(
        "batch", description="vio_isam2 with compute_covariances: the final marginals from one batch elimination "
        "of iSAM2's factors at its linearisation point ('batch': the same Gaussian, V1_01 30 s 5.2 s instead of "
        "84 s, relative difference <= 4e-10) or from the iSAM2 Bayes tree itself ('incremental').")
    extra_isam2_updates: int = Field(0, ge=0, description="vio_isam2: extra isam.update() calls per keyframe "
                                     "(more Gauss-Newton iterations).")
    fixed_lag_s: PositiveFloat = Field(3.0, description="vio_fixed_lag: window of camera time [s].")
    batch_every_s: PositiveFloat = Field(
        1.0, description="vio_batch: Levenberg-Marquardt on the whole graph every this much camera time [s] "
        "(and at the end).")
    batch_max_iterations: int = Field(50, ge=1, description="vio_batch: cap on LM iterations per solve.")
    batch_relative_error_tol: PositiveFloat = Field(
        1e-3, description="vio_batch: an intermediate LM solve (every batch_every_s) stops when an iteration lowers "
        "the graph error by less than this fraction (the final solve: GTSAM's default 1e-5). V1_01 30 s: 1e-3 "
        "instead of 1e-5 took 119 instead of 223 LM iterations (9.2 vs 15.9 s), ATE 0.0149 m both.")
    compute_covariances: bool = Field(
        True, description="Pose marginals for NEES (iSAM2 / batch: of the final graph at the end; fixed lag: of "
        "the newest pose after each update, inside step).")


class VislamGtsamConfig(StrictModel):
    sigma_px: PositiveFloat | None = Field(
        None, description="Pixel sigma of the stereo factors [px]; null = noise.sigma_px. The EKF may need an "
        "inflated sigma for its single-frame landmark initialisation, the smoother does not.")
    huber_k: PositiveFloat = Field(2.8, description="Huber threshold on the NORM of the whitened 3-vector "
                                   "(GTSAM Robust): sqrt(chi2_3(0.95)) = 2.8; 1.345 down-weights 61 % of inliers. "
                                   "Used when robust_threshold_px is null.")
    robust_kernel: Literal["huber", "cauchy", "none"] = Field(
        "huber", description="M-estimator of the stereo factors (GTSAM Robust, on the norm of the whitened "
        "(uL, uR, vL) residual): 'huber' (linear beyond the threshold), 'cauchy' (redescending-like, weight "
        "1/(1+(r/c)^2)), 'none' (Gaussian).")
    robust_threshold_px: PositiveFloat | None = Field(
        None, description="Threshold of robust_kernel on the norm of the (uL, uR, vL) residual [px] (the kernel "
        "gets it divided by the stereo sigma); null = huber_k whitened units (huber_k * sigma px).")
    max_depth_m: PositiveFloat | None = Field(
        None, description="Skip LANDMARKS whose initial triangulation is farther [m]; null = none. Never applied "
        "per observation (a cut on the measured disparity biases far landmarks near: docs/vislam.md).")
    observation_max_depth_m: PositiveFloat | None = Field(
        None, description="Drop OBSERVATIONS with measured depth above this [m] (or disparity < "
        "gtsam.min_disparity_px). Biased under Gaussian noise (simulator); on the real files it filters bad far "
        "matches (docs/vislam.md). null = keep every observation with positive disparity.")
    min_observations: int = Field(2, ge=2, description="Observations needed before a landmark enters the graph.")
    min_disparity_px: PositiveFloat = Field(
        1.0, description="Only observations with at least this disparity are triangulated for a landmark's "
        "initial value (and, with observation_max_depth_m, become factors) [px].")
    init_agree_rel: float = Field(
        0.1, ge=0.0, description="Landmark admission: triangulations from different frames agree within "
        "init_agree_rel * range + init_agree_abs_m of their median (stereo depth error grows with range).")
    init_agree_abs_m: float = Field(
        1.0, ge=0.0, description="Landmark admission: the absolute part of the agreement radius [m] (dead-"
        "reckoning pose drift between the frames).")
    max_pending_observations: int = Field(
        6, ge=2, description="Observations buffered per not-yet-admitted landmark; when full without agreement "
        "the oldest is dropped (init_outliers_dropped).")
    factor_gate_px: PositiveFloat = Field(
        50.0, description="An observation of a landmark in the graph becomes a factor only if (uL, vL, uR) is "
        "within this of the landmark's initial value reprojected at the current pose [px] "
        "(gated_observations).")
    factor_gate_reference: Literal["initial", "estimate"] = Field(
        "initial", description="What factor_gate_px gates an observation against: the landmark's 'initial' "
        "triangulation, or the solver's current 'estimate' of it (iSAM2 / fixed lag: the estimate before this "
        "frame's update; batch: the iSAM2 pass's with batch_init isam2, else the initial value), as the EKF's "
        "innovation gate uses its current state (docs/vislam_real_drives.md).")
    relinearize_threshold: PositiveFloat = Field(0.1, description="iSAM2: relinearise a variable whose "
                                                 "update exceeds this (tangent units: rad, m).")
    relinearize_skip: int = Field(10, ge=1, description="iSAM2: check relinearisation every N updates "
                                  "(GTSAM's default 10; 1 is ~6x slower on 2020/0027).")
    partial_relinearization_check: bool = Field(
        True, description="iSAM2 enablePartialRelinearizationCheck: check only the variables this update "
        "touched (the full check made every relinearize_skip-th frame cost 140-320 ms on 2020/0027).")
    isam2_final_relinearizations: int = Field(
        0, ge=0, description="iSAM2 / isam2_preint: at the end of the run, up to this many extra iSAM2 updates "
        "that relinearise every variable and solve the whole Bayes tree (force_relinearize, forceFullSolve), "
        "stopping when the graph error falls by less than 1e-5 of itself (LM's default), so the final estimate "
        "is the optimum of iSAM2's own graph, not stopped by relinearize_threshold and the wildfire threshold "
        "(2019/0042: graph error 1222.9 -> 1170.7 = LM's optimum of the same graph; docs/vislam_real_drives.md "
        "section 11). 0 = the incremental estimate. Not used by batch's iSAM2 pass (LM continues from it).")
    batch_max_iterations: int = Field(50, ge=1, description="Batch graphs: cap on Levenberg-Marquardt iterations.")
    batch_lambda_initial: PositiveFloat = Field(
        1e-5, description="Batch graphs: LM's initial damping (GTSAM lambdaInitial). 1.0 from the start avoids "
        "landmark flips on the simulator but needs 171 iterations on 2020/0027 (docs/vislam.md).")
    batch_init: Literal["dead_reckoning", "isam2"] = Field(
        "dead_reckoning", description="Batch graphs' initial values: 'dead_reckoning' = integrated velocities "
        "(or IMU) + stereo triangulation; 'isam2' = the result of an iSAM2 pass over the same graph (standard; "
        "measured better on the 30 s simulator, worse on the real 2020/0027 file: docs/vislam.md).")
    batch_retry_lambda: PositiveFloat | None = Field(
        1.0, description="Batch graphs: if LM's result has stereo factors whose landmark ended behind the camera "
        "(GenericStereoFactor3D then has a zero Jacobian: stuck), re-run LM from the same initial values with "
        "this initial damping (GTSAM lambdaInitial; default 1e-5) and keep the lower-error result; null = no "
        "retry.")
    fixed_lag_relinearize_skip: int | None = Field(
        1, ge=1, description="fixed_lag*: check relinearisation every N updates (null = relinearize_skip). A "
        "key leaves the window with a marginal linearised at its current point; checked only every 10th update "
        "it may leave still at its first guess and anchor the window there (docs/vislam.md).")
    track_error_model: Literal["white", "ar1"] = Field(
        "white", description="Graphs only (isam2, batch, fixed_lag and their *_preint kinds; the EKF keeps white "
        "per-frame pixel errors): 'white' = every stereo observation its own GenericStereoFactor3D with independent "
        "errors; 'ar1' = the errors of a track are AR(1) across consecutive frames, e_k = rho e_{k-1} + eta_k "
        "(rho = track_autocorrelation), and the graph holds their exact prewhitened (Prais-Winsten) likelihood: a "
        "track's first factor (and the first after a gap: an observation not in the frame after the track's previous "
        "factor) is the marginal GenericStereoFactor3D, every later one the CustomFactor r_k - rho r_{k-1} on "
        "(X(k-1), X(k), L(j)) with the stereo sigmas times sqrt(1 - rho^2) (factors/stereo_ar1.py). The robust "
        "kernel acts on each factor's whitened residual (the prewhitened one for the CustomFactors; a threshold in "
        "pixels applies to its px residual: divided by that factor's sigma); factor_gate_px still gates each "
        "observation's own reprojection (one frame, px) before it becomes a factor.")
    track_autocorrelation: Annotated[float, Field(ge=0.0, lt=1.0)] = Field(
        0.5, description="track_error_model 'ar1': rho, the lag-1 autocorrelation of a track's pixel errors "
        "between consecutive frames (GT-free: slamlab noise-estimate's track_autocorrelation_pooled); the stereo "
        "sigma (gtsam.sigma_px or noise.sigma_px) is the errors' marginal sigma. Read only with 'ar1' (with 'white' no "
        "factor depends on it).")
    compute_marginals: bool = Field(False, description="Pose marginals for NEES (slow on long runs; not for "
                                    "fixed_lag*, whose full graph no longer exists).")
    gravity_mps2: PositiveFloat = Field(
        9.81, description="*_preint: gravity magnitude of the z-up world [m/s^2] (GTSAM MakeSharedU).")
    imu_integration: Literal["trapezoid", "euler"] = Field(
        "trapezoid", description="*_preint: each IMU interval integrated with the mean of its two bracketing "
        "samples ('trapezoid') or its first sample held ('euler': first-order error, 0.50 m drift in 30 s "
        "noise-free at 200 Hz; docs/vislam.md).")
    fixed_lag_s: PositiveFloat = Field(
        3.0, description="fixed_lag / fixed_lag_preint: smoother window [s] of camera time; poses (and V, B) "
        "older than the newest frame minus this, and landmarks without a factor for this long, are "
        "marginalised (IncrementalFixedLagSmoother).")

    @model_validator(mode="after")
    def _robust_keys(self) -> "VislamGtsamConfig":
        if self.robust_kernel == "none" and self.robust_threshold_px is not None:
            raise ValueError("robust_threshold_px applies only with a robust_kernel (not 'none')")
        if self.robust_kernel == "cauchy" and self.robust_threshold_px is None:
            raise ValueError("robust_kernel 'cauchy' needs robust_threshold_px (its threshold in pixels)")
        return self


class VislamExperimentConfig(StrictModel):
    family: Literal["vislam"] = Field("vislam", description="Experiment family (picks this schema).")
    experiment: PathName = Field(description="Name used for the run folder and reports.")
    seed: int = Field(0, ge=0, description="Seed of the simulator (dataset kind vi_sim); must stay 0 for ece276a (a "
                      "recorded file has no randomness).")
    dataset: VislamDatasetConfig = Field(description="Tagged by `kind`: ece276a | vi_sim | euroc_eqvio.")
    noise: VislamNoiseConfig = Field(
        VislamNoiseConfig(), description="Noise sigmas assumed by the EKFs and the GTSAM graphs (not the "
        "simulator's).")
    ekf: VislamEkfConfig = Field(VislamEkfConfig(), description="Settings of the EKF estimators.")
    gtsam: VislamGtsamConfig = Field(VislamGtsamConfig(), description="Settings of the GTSAM smoothers.")
    vio: VioConfig = Field(VioConfig(), description="Settings of the monocular VIO smoothers (dataset kind "
                           "euroc_eqvio).")
    msckf: MsckfConfig = Field(MsckfConfig(), description="Settings of the msckf estimator (error-state EKF, "
                               "dataset kind euroc_eqvio).")
    tracks: VislamTracksConfig = Field(
        VislamTracksConfig(), description="Outlier rejection of the stereo tracks, the same for the EKF and the "
        "GTSAM graphs.")
    max_features_per_frame: int | None = Field(
        None, ge=1, description="Feature subsampling for ekf_vislam and the graphs (null = all).")
    estimators: list[EstimatorName] = Field(
        default_factory=lambda: ["dead_reckoning", "visual_mapping", "ekf_vislam", "isam2", "batch"],
        description="Estimators to run; each name is its key in metrics.json and its trajectory file name. "
        "'dead_reckoning': integrated velocities (EKF prediction only); 'visual_mapping': EKF landmarks on the "
        "dead-reckoned poses; 'ekf_vislam': joint pose + landmark EKF; 'isam2' / 'batch': GTSAM iSAM2 / batch LM "
        "on the velocity-input graph; 'isam2_preint' / 'batch_preint': the same on an IMU-preintegration graph "
        "(needs raw IMU: vi_sim); 'fixed_lag' / 'fixed_lag_preint': GTSAM incremental fixed-lag smoother "
        "(window gtsam.fixed_lag_s) on the velocity-input / IMU-preintegration graph.")

    @model_validator(mode="after")
    def _keys_that_apply(self) -> "VislamExperimentConfig":
        check_unique_estimator_names(list(self.estimators))
        # a key accepted where it does nothing would make runs that differ only in it identical
        if not isinstance(self.dataset, ViSimDatasetConfig) and self.seed != 0:
            raise ValueError(f"seed applies only to dataset kind vi_sim (the {self.dataset.kind} file has no "
                             f"randomness), got seed={self.seed}")
        mono = [n for n in self.estimators if n in MONO_ESTIMATORS]
        other = [n for n in self.estimators if n not in MONO_ESTIMATORS]
        if self.noise.gyro_bias_prior_sigma_radps is not None:
            if not any(n in GYRO_BIAS_ESTIMATORS for n in self.estimators):
                raise ValueError("noise.gyro_bias_prior_sigma_radps applies only to the estimators "
                                 f"{', '.join(GYRO_BIAS_ESTIMATORS)}, none is in 'estimators'")
            if "ekf_vislam" in self.estimators and self.ekf.pose_error != "invariant":
                raise ValueError("noise.gyro_bias_prior_sigma_radps (a gyro bias state of ekf_vislam) needs "
                                 "ekf.pose_error: invariant")
        preint = [n for n in self.estimators if n.endswith("_preint")]
        if self.noise.nonholonomic_sigma_mps is not None and preint:
            raise ValueError(f"noise.nonholonomic_sigma_mps applies only to the velocity-input estimators; "
                             f"{preint[0]!r} integrates raw IMU and would ignore it")
        if isinstance(self.dataset, EurocEqvioDatasetConfig):
            if other:
                raise ValueError(f"estimator {other[0]!r} needs stereo data (dataset kind ece276a / vi_sim); "
                                 f"dataset kind euroc_eqvio runs {', '.join(MONO_ESTIMATORS)}")
            for section, used in (("noise", VIO_NOISE_KEYS), ("gtsam", ("gravity_mps2",)), ("ekf", ()),
                                  ("tracks", ())):
                model = getattr(self, section)
                default = type(model)()
                changed = [k for k in type(model).model_fields if k not in used and getattr(model, k) != getattr(default, k)]
                if changed:
                    raise ValueError(f"{section}.{changed[0]} does nothing for dataset kind euroc_eqvio (its "
                                     f"estimators read noise.{', noise.'.join(VIO_NOISE_KEYS)} and gtsam.gravity_mps2)")
            if self.max_features_per_frame is not None:
                raise ValueError("max_features_per_frame does nothing for dataset kind euroc_eqvio")
        elif mono:
            raise ValueError(f"estimator {mono[0]!r} needs dataset kind euroc_eqvio (monocular tracks + raw IMU), "
                             f"got {self.dataset.kind}")
        for section, users in (("vio", VIO_GRAPH_ESTIMATORS), ("msckf", ("msckf",))):
            model = getattr(self, section)
            if not any(n in users for n in self.estimators) and model != type(model)():
                changed = next(k for k in type(model).model_fields if getattr(model, k) != getattr(type(model)(), k))
                raise ValueError(f"{section}.{changed} applies only to the estimators {', '.join(users)}, none is "
                                 "in 'estimators'")
        if self.vio.vision_factor == "smart" and "vio_fixed_lag" in self.estimators:
            raise ValueError("vio.vision_factor 'smart' is not supported by vio_fixed_lag (use 'projection')")
        if not any(n.endswith("_preint") for n in self.estimators) and not mono:
            for section, keys in PREINT_ONLY_KEYS.items():
                model = getattr(self, section)
                default = type(model)()
                changed = [k for k in keys if getattr(model, k) != getattr(default, k)]
                if changed:
                    raise ValueError(f"{section}.{changed[0]} applies only to the *_preint estimators, none is "
                                     "in 'estimators'")
        return self


# keys used only by the IMU-preintegration graphs
PREINT_ONLY_KEYS = {
    "noise": ("accel_noise_density", "gyro_noise_density", "accel_bias_rw_density", "gyro_bias_rw_density",
              "initial_velocity_sigma_mps", "bias_prior_sigma_accel_mps2", "bias_prior_sigma_gyro_radps",
              "imu_integration_sigma"),
    "gtsam": ("gravity_mps2", "imu_integration"),
}
