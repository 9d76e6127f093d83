"""Config section ``msckf`` of the error-state EKF (:mod:`app.vislam.msckf`). Noise values are not here: the
filter takes them from the shared ``noise`` section, as the GTSAM graphs do."""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from app.core.config import StrictModel

PositiveFloat = Annotated[float, Field(gt=0.0)]
Probability = Annotated[float, Field(gt=0.0, lt=1.0)]


class MsckfConfig(StrictModel):
    """Sliding window of IMU-pose clones with the MSCKF null-space visual update (Mourikis & Roumeliotis 2007)."""

    window_clones: int = Field(
        20, ge=2, description="Clones of the IMU pose kept (one per moving camera frame); when one more is "
        "added the oldest is marginalised, after the tracks seen in it are used in an update [frames].")
    clone_every_frames: int = Field(
        2, ge=1, description="A moving frame is cloned (and its observations kept) only every this many "
        "frames: a longer time span, so a larger baseline, for the same window [frames].")
    min_track_observations: int = Field(
        3, ge=2, description="A track is used only with at least this many observations at cloned frames.")
    triangulation_iterations: int = Field(
        10, ge=1, description="Gauss-Newton iterations at most of the inverse-depth triangulation.")
    triangulation_step_tol: PositiveFloat = Field(
        1e-6, description="Triangulation stops when no inverse-depth coordinate moves more than this "
        "(alpha, beta unitless; rho in 1/m).")
    min_depth_m: PositiveFloat = Field(
        0.2, description="Cheirality: a triangulated point nearer than this in any view is rejected [m].")
    max_depth_m: PositiveFloat = Field(
        60.0, description="A triangulated point farther than this in any view is rejected [m].")
    min_parallax_rad: PositiveFloat = Field(
        0.005, description="A track whose viewing rays span a smaller angle is rejected (depth "
        "unconstrained) [rad].")
    max_reprojection_px: PositiveFloat = Field(
        15.0, description="A track with any observation farther than this from its triangulated point's "
        "projection is rejected (outlier track) [px]. Loose: the clone poses' own error also shows here, "
        "and the chi-square gate (which knows their covariance) does the fine rejection.")
    first_estimate_jacobians: bool = Field(
        False, description="First-estimate Jacobians: each frame's transition at the propagated state "
        "before that frame's updates, each clone's visual Jacobians at its value when cloned (the residual "
        "always at the current estimate), so the unobservable yaw gains no information.")
    gate_probability: Probability = Field(
        0.95, description="Chi-square gate of each track's null-space residual (2m - 3 dof) and of the "
        "zero-velocity update (3 dof): rejected above this quantile.")
    imu_integration: Literal["midpoint", "zero_order_hold"] = Field(
        "midpoint", description="Rate and specific force over each IMU interval: the mean of its two "
        "samples ('midpoint') or the first sample ('zero_order_hold').")
    zupt: bool = Field(
        True, description="Zero-velocity update on frames where the vehicle stands still (tracked pixels "
        "move less than zupt_max_disparity_px and v = 0 passes the gate); such frames are not cloned.")
    zupt_max_disparity_px: PositiveFloat = Field(
        0.6, description="Still frame: median pixel motion of the tracks seen in this and the previous "
        "frame below this [px].")
    zupt_sigma_mps: PositiveFloat = Field(
        0.01, description="Sigma of the zero-velocity pseudo-measurement v_w = 0 [m/s].")

    @model_validator(mode="after")
    def _depths(self) -> "MsckfConfig":
        if not self.max_depth_m > self.min_depth_m:
            raise ValueError(f"max_depth_m ({self.max_depth_m}) must exceed min_depth_m ({self.min_depth_m})")
        return self
