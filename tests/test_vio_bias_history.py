"""The IMU-bias histories the EuRoC estimators record (``extra["bias_history"]``): the msckf per frame, the
smoothers per keyframe, their last entry the final bias, the msckf's gyro-bias sigma against its random walk, the
plot tracks built from them, and the run's metrics.json without them."""
from __future__ import annotations

import dataclasses
import json

import gtsam
import numpy as np
import pytest

from app.core.estimator import run_estimator
from app.runner import run_experiment
from app.vislam.config import VioConfig
from app.vislam.data.euroc import load_eqvio
from app.vislam.msckf import Msckf
from app.vislam.msckf_config import MsckfConfig
from app.vislam.vio_init import static_start_init
from app.vislam.vio_pipeline import final_bias_tracks
from app.vislam.vio_smoothers import VioBatch, VioFixedLag, VioIsam2
from conftest import data_root_path, require_data
from test_vio_pipeline import CONFIG, SHORT
from test_vio_smoother import NOISE, SLICE_FRAMES

STILL_S = 4.0  # the static-start window of the slice fixtures in test_msckf.py / test_vio_smoother.py
# the msckf's gyro-bias sigma never exceeds its prior grown by the bias random walk alone,
# sqrt(sigma0^2 + q^2 t): propagation adds q^2 dt per interval and every update only removes variance; the
# still frames (ZUPT, no clones) leave it on that curve (measured ratio 1 to print precision), so the
# tolerance is double rounding over 160 frames of propagation
WALK_REL_TOL = 1e-6
# once the vehicle moves the visual updates pull the gyro-bias sigma below the random walk: measured at the end
# of the 8 s slice sigma / walk = (0.83, 0.85, 0.83) per axis; asserted below this
END_OVER_WALK_MAX = 0.9
# ... and below its own peak (the end of the still start): measured end / peak = (0.89, 0.96, 0.92)
END_OVER_PEAK_MAX = 0.98
HISTORY_KEYS = ("t_s", "accel_mps2", "accel_sigma_mps2", "gyro_radps", "gyro_sigma_radps")


def _slice():
    require_data(data_root_path() / "euroc_mav/V1_01_easy/groundtruth_20hz.csv", "EuRoC V1_01 ground truth")
    seq = load_eqvio(gtsam.findExampleDataFile("eqvio_processed_30s.csv")).truncated(SLICE_FRAMES)
    return seq, static_start_init(seq, STILL_S, 9.81)


@pytest.fixture(scope="module")
def slice_data():
    return _slice()


@pytest.fixture(scope="module")
def msckf_run(slice_data):
    seq, init = slice_data
    return seq, run_estimator(Msckf("msckf", NOISE, MsckfConfig(), init), seq)


def test_msckf_history_per_frame_ends_at_the_final_bias(msckf_run):
    seq, r = msckf_run
    h = r.extra["bias_history"]
    assert set(h) == set(HISTORY_KEYS)
    assert h["t_s"].shape == (seq.num_frames,) and np.array_equal(h["t_s"], r.stamps_s)
    for part, unit in (("accel", "mps2"), ("gyro", "radps")):
        assert h[f"{part}_{unit}"].shape == h[f"{part}_sigma_{unit}"].shape == (seq.num_frames, 3)
        assert np.array_equal(h[f"{part}_{unit}"][-1], r.extra[f"{part}_bias_{unit}"])
        assert np.array_equal(h[f"{part}_sigma_{unit}"][-1], r.extra[f"{part}_bias_sigma_{unit}"])
        assert np.all(h[f"{part}_sigma_{unit}"] > 0)
    # the first frame: the static-start prior (no update touches the biases before the first propagation)
    np.testing.assert_array_equal(h["gyro_sigma_radps"][0], np.full(3, NOISE.bias_prior_sigma_gyro_radps))
    np.testing.assert_array_equal(h["accel_sigma_mps2"][0], np.full(3, NOISE.bias_prior_sigma_accel_mps2))
    # the bias estimate moves (a history, not the final value repeated)
    assert np.ptp(h["gyro_radps"], axis=0).min() > 0


def test_msckf_gyro_sigma_stays_under_its_random_walk_and_shrinks_once_moving(msckf_run):
    _, r = msckf_run
    h = r.extra["bias_history"]
    s = h["gyro_sigma_radps"]
    walk = np.sqrt(NOISE.bias_prior_sigma_gyro_radps**2 + NOISE.gyro_bias_rw_density**2 * (h["t_s"] - h["t_s"][0]))
    assert np.all(s <= walk[:, None] * (1 + WALK_REL_TOL))
    assert np.all(s[-1] / walk[-1] < END_OVER_WALK_MAX)
    assert np.all(s[-1] / s.max(axis=0) < END_OVER_PEAK_MAX)


@pytest.mark.parametrize("cls", [VioIsam2, VioFixedLag, VioBatch])
def test_smoother_history_per_keyframe_ends_at_the_final_bias(slice_data, cls):
    seq, init = slice_data
    est = cls(cls.__name__, NOISE, VioConfig(), init)
    r = run_estimator(est, seq)
    h = r.extra["bias_history"]
    kf = r.extra["keyframe_indices"]
    assert set(h) == set(HISTORY_KEYS)
    assert np.array_equal(h["t_s"], r.stamps_s[kf])
    for part, unit in (("accel", "mps2"), ("gyro", "radps")):
        assert h[f"{part}_{unit}"].shape == (len(kf), 3)
        assert np.array_equal(h[f"{part}_{unit}"][-1], r.extra[f"final_{part}_bias_{unit}"])
        if cls is VioFixedLag:  # no bias marginals inside its updates: only the final sigma
            assert h[f"{part}_sigma_{unit}"] is None
            assert np.all(np.asarray(r.extra[f"final_{part}_bias_sigma_{unit}"]) > 0)
            continue
        assert h[f"{part}_sigma_{unit}"].shape == (len(kf), 3)
        assert np.array_equal(h[f"{part}_sigma_{unit}"][-1], r.extra[f"final_{part}_bias_sigma_{unit}"])
        assert np.all(h[f"{part}_sigma_{unit}"] > 0)
    assert np.ptp(h["gyro_radps"], axis=0).min() > 0
    if cls is VioFixedLag:  # the marginalised keyframes: their bias when they left the window
        assert est.left
        for i, k in enumerate(kf):
            b = est.left[k][2] if k in est.left else est.est.atConstantBias(gtsam.symbol_shorthand.B(k))
            assert np.array_equal(h["gyro_radps"][i], b.gyroscope()) and np.array_equal(h["accel_mps2"][i],
                                                                                        b.accelerometer())


def test_without_covariances_the_smoother_history_has_no_sigmas(slice_data):
    seq, init = slice_data
    r = run_estimator(VioIsam2("vio_isam2", NOISE, VioConfig(compute_covariances=False), init), seq)
    h = r.extra["bias_history"]
    assert h["accel_sigma_mps2"] is None and h["gyro_sigma_radps"] is None
    assert len(h["t_s"]) == r.extra["keyframes"] and "final_gyro_bias_sigma_radps" in r.extra
    tracks = final_bias_tracks(r, 1.0)
    assert tracks["gyro"][2] is None and len(tracks["gyro"][0]) == r.extra["keyframes"]


def test_plot_tracks_are_the_history_on_the_plot_clock(msckf_run):
    seq, r = msckf_run
    t_end = 7.5
    tracks = final_bias_tracks(r, t_end)
    t, b, s = tracks["gyro"]
    assert len(t) == seq.num_frames and t[-1] == pytest.approx(t_end)
    np.testing.assert_allclose(np.diff(t), np.diff(r.stamps_s))
    assert np.array_equal(b, r.extra["bias_history"]["gyro_radps"]) and s.shape == b.shape
    # without a history: the final value as one sample
    final_only = dataclasses.replace(r, extra={k: v for k, v in r.extra.items() if k != "bias_history"})
    t1, b1, s1 = final_bias_tracks(final_only, t_end)["accel"]
    assert t1.tolist() == [t_end] and b1.shape == s1.shape == (1, 3)


def test_metrics_json_leaves_the_history_out(tmp_path):
    require_data(data_root_path() / "euroc_mav/V1_01_easy/groundtruth_20hz.csv", "EuRoC V1_01 ground truth")
    out = tmp_path / "run"
    run_experiment(CONFIG, SHORT, data_root_path(), out=out, command_line=["slamlab", "run"])
    text = (out / "metrics.json").read_text()
    assert "bias_history" not in text
    est = json.loads(text)["estimators"]
    assert "gyro_bias_sigma_radps" in est["msckf"] and "final_gyro_bias_sigma_radps" in est["vio_isam2"]
    assert (out / "plots" / "vio_bias_time.png").is_file()
