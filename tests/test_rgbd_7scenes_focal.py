"""7-Scenes redkitchen at the colour focal length estimated from the data (528 px,
app/rgbd/frontend/intrinsics_calibration.py) instead of the depth camera's 585: the registration stays
consistent with it (the depth camera's own focal length, fitted at the new colour K, is the 585 the
dataset gives), and the known shortfall that keeps the config at 585 — the translation is over-estimated
while the camera rotates fast — is pinned (docs/rgbd_direct_alignment.md, "7-Scenes: why the colour focal
length from the data loses on frames 0-299")."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import data_root_path, require_data

from app.experiment import load_config
from app.rgbd.frontend.registration import estimate_registration
from app.rgbd.frontend.tracker import Tracker
from app.rgbd.tum import DepthRegistrationConfig, load_tum_sequence, read_depth_raw, read_gray
from factors.se3 import inv_se3, rotation_angle

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "rgbd_7scenes_redkitchen.yaml"
F_COLOUR_PX = 528.0  # the photometric calibration's colour focal length (config comment)
F_DEPTH_PX = 585.0  # the 7-Scenes depth-camera default
# the registration re-fitted at f = 528 (config comment): (c_dx, c_dy) [px], (t_x, t_y) [m]
REG_528 = (328.40, 234.63, -0.0039, -0.0179)
# pairs of the registration fit: the frames of the dataset's registration estimate and 5 frames later
REG_PAIRS = tuple((i, i + 5) for i in (0, 60, 120, 180, 240))
FIT_EVALUATIONS = 120
# the fitted depth focal length must be the dataset's: 5 px = 0.9 %, a tenth of the 57 px between the
# two cameras' focal lengths (measured 583.3 px)
DEPTH_FOCAL_TOL_PX = 5.0
WINDOW_FRAMES = 10  # relative motions over 1/3 s
FAST_ROTATION_DEG = 6.0  # windows rotating >= 6 deg in 10 frames (49 of 290) ...
SLOW_ROTATION_DEG = 2.0  # ... against windows rotating < 2 deg (100 of 290)
# translation length ratio (estimate / ground truth) of the fast windows may exceed the slow windows' by
# this much: a translation scale that does not depend on the rotation (the 10-frame noise keeps the
# ratios within a few % of each other at equal rotation)
RATIO_EXCESS_TOL = 0.10


def _dataset(cfg, **update):
    return cfg.dataset.model_copy(update=update)


@pytest.fixture(scope="module")
def redkitchen_cfg():
    require_data(data_root_path() / "7scenes_redkitchen" / "rgb.txt", "7-Scenes redkitchen (TUM layout)")
    return load_config(CONFIG, [])


def _registration(c_dx, c_dy, t_x, t_y, f_d=F_DEPTH_PX) -> DepthRegistrationConfig:
    T = np.eye(4)
    T[0, 3], T[1, 3] = t_x, t_y
    return DepthRegistrationConfig(mode="reproject", depth_fx=f_d, depth_fy=f_d, depth_cx=c_dx, depth_cy=c_dy,
                                   T_c_d=T.tolist())


@pytest.mark.slow
def test_depth_focal_refitted_at_the_colour_focal_stays_the_datasets(redkitchen_cfg):
    seq = load_tum_sequence(_dataset(redkitchen_cfg, registration=None), data_root_path())
    need = sorted({j for p in REG_PAIRS for j in p})
    gray = [read_gray(seq.rgb_paths[i]) if i in need else None for i in range(len(seq))]
    depth = [read_depth_raw(seq.depth_paths[i]).astype(np.float32) / np.float32(seq.depth_scale) if i in need
             else None for i in range(len(seq))]
    K = np.array([[F_COLOUR_PX, 0, 320.0], [0, F_COLOUR_PX, 240.0], [0, 0, 1.0]])
    est = estimate_registration(gray, depth, K, REG_PAIRS, list(REG_528) + [0.0, F_DEPTH_PX, 1.0],
                                redkitchen_cfg.estimators[0].alignment, max_evaluations=FIT_EVALUATIONS,
                                free=("c_dx", "c_dy", "t_x", "t_y", "f_d"))
    assert est.cost <= est.cost_initial
    assert abs(est.params[5] - F_DEPTH_PX) <= DEPTH_FOCAL_TOL_PX


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="measured at f = 528 with the re-fitted registration, frames 0-299: "
                   "translation length ratio 1.323 in the windows rotating >= 6 deg against 1.015 in those "
                   "rotating < 2 deg (excess 0.31) with the default pixel selection (every pixel: 1.321 against "
                   "1.013; at the config's 585, every pixel: 1.082 against 0.940)")
def test_translation_scale_does_not_grow_with_the_rotation_at_the_calibrated_focal(redkitchen_cfg):
    ds = _dataset(redkitchen_cfg, fx=F_COLOUR_PX, fy=F_COLOUR_PX, registration=_registration(*REG_528))
    seq = load_tum_sequence(ds, data_root_path())
    vo = redkitchen_cfg.estimators[0]
    tracker = Tracker(seq.K, vo.alignment, vo.keyframes, vo.tracking)
    level = vo.alignment.finest_level
    for stamp, gray, depth in seq.frames(level=level):
        tracker.step(stamp, gray, depth, level)
    T_est = tracker.result().T_w_c
    T_gt, ok = seq.gt_T_w_c()
    assert ok.all()
    rot, t_est, t_gt = [], [], []
    for i in range(len(T_est) - WINDOW_FRAMES):
        R_gt = inv_se3(T_gt[i]) @ T_gt[i + WINDOW_FRAMES]
        R_est = inv_se3(T_est[i]) @ T_est[i + WINDOW_FRAMES]
        rot.append(np.degrees(rotation_angle(R_gt)))
        t_est.append(np.linalg.norm(R_est[:3, 3]))
        t_gt.append(np.linalg.norm(R_gt[:3, 3]))
    rot, t_est, t_gt = map(np.asarray, (rot, t_est, t_gt))
    fast, slow = rot >= FAST_ROTATION_DEG, rot < SLOW_ROTATION_DEG
    assert fast.sum() > 0 and slow.sum() > 0
    ratio_fast = t_est[fast].sum() / t_gt[fast].sum()
    ratio_slow = t_est[slow].sum() / t_gt[slow].sum()
    assert ratio_fast - ratio_slow <= RATIO_EXCESS_TOL
