"""Keyframe policy shared by the RGB-D odometry estimators (our direct VO and the Open3D peer)."""
from __future__ import annotations

import numpy as np
from pydantic import Field

from app.core.config import StrictModel
from factors.se3 import rotation_angle


class KeyframePolicyConfig(StrictModel):
    """A new keyframe when the pose relative to the current keyframe exceeds either threshold, or when
    tracking against the keyframe fails (DVO-SLAM style frame-to-keyframe tracking)."""

    max_translation_m: float = Field(0.10, gt=0.0, description="Translation from the keyframe [m].")
    max_rotation_deg: float = Field(5.0, gt=0.0, description="Rotation angle from the keyframe [deg].")


def needs_keyframe(T_kf_c: np.ndarray, policy: KeyframePolicyConfig) -> bool:
    """True if the camera pose relative to the keyframe exceeds a threshold."""
    return bool(np.linalg.norm(T_kf_c[:3, 3]) > policy.max_translation_m
                or np.degrees(rotation_angle(T_kf_c)) > policy.max_rotation_deg)
