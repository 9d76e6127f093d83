"""Planar datasets: Freiburg and Victoria Park loaders (real files and malformed copies), simulator."""
from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest

from app.planar.config import (
    FreiburgDatasetConfig,
    PlanarNoiseConfig,
    PlanarSimDatasetConfig,
    VictoriaParkDatasetConfig,
)
from app.planar.data import (
    load_freiburg,
    load_freiburg_world,
    load_planar_dataset,
    load_victoria_park,
    relative_pose_to_odometry,
    simulate_planar,
)
from app.core.errors import DataError
from conftest import require_data
from factors.planar import g, h, odometry_to_relative_pose, wrap_angle


# Victoria Park values are printed by gtsam's writer with 6 significant digits; the r1/t/r2 round
# trip is exact up to floating-point rounding of atan2/hypot/cos/sin.
ROUND_TRIP_ATOL = 1e-12
# Empirical covariance test: with n samples the standard error of a variance estimate is
# sigma^2 * sqrt(2/n) and of a covariance sigma_i sigma_j / sqrt(n); 5 standard errors make a false
# failure (for this fixed seed, and ~1e-6 per entry for any seed) practically impossible while a
# wrong variance (e.g. using sigma instead of sigma^2) fails by hundreds of standard errors.
COV_TOLERANCE_SE = 5.0
COV_TEST_STEPS = 20_000


@pytest.fixture(scope="module")
def data_root(shared_data: pathlib.Path) -> pathlib.Path:
    """The data root with the Freiburg files (missing: skipped, or failed under SLAMLAB_REQUIRE_DATA)."""
    require_data(shared_data / "freiburg_ekf" / "sensor_data.dat", "Freiburg data")
    return shared_data


@pytest.fixture(scope="module")
def freiburg_pair(data_root: pathlib.Path):
    d = data_root / "freiburg_ekf"
    return load_freiburg(d / "sensor_data.dat", d / "world.dat")


@pytest.fixture(scope="module")
def freiburg(freiburg_pair):
    return freiburg_pair[0]


@pytest.fixture(scope="module")
def victoria_path() -> pathlib.Path:
    gtsam = pytest.importorskip("gtsam")
    return pathlib.Path(gtsam.findExampleDataFile("victoria_park.txt"))


# ---------------------------------------------------------------------------------------- Freiburg
def test_freiburg_real_file_counts(freiburg, freiburg_pair) -> None:
    truth = freiburg_pair[1]
    assert freiburg.num_steps == 331
    assert freiburg.landmark_ids == list(range(1, 10))
    assert truth.landmarks is not None and sorted(truth.landmarks) == list(range(1, 10))
    assert truth.poses is None
    np.testing.assert_array_equal(freiburg.initial_pose, np.zeros(3))
    assert freiburg.stamps_s.shape == (332,)
    assert all(2 <= len(s.landmark_ids) <= 7 for s in freiburg.steps[:-1])


def test_freiburg_negative_range_dropped_and_reported(freiburg, data_root: pathlib.Path) -> None:
    info = freiburg.info
    assert info["dropped_measurements"] == 1
    (detail,) = info["dropped_measurement_details"]
    sensor = data_root / "freiburg_ekf" / "sensor_data.dat"
    lines = sensor.read_text().splitlines()
    bad = [i + 1 for i, ln in enumerate(lines) if ln.startswith("SENSOR") and float(ln.split()[2]) < 0]
    assert detail["where"] == f"{sensor}:{bad[0]}"
    assert detail["landmark_id"] == 7 and detail["range_m"] < 0
    last = freiburg.steps[-1]
    assert 7 not in last.landmark_ids.tolist()
    last_odo = max(i for i, ln in enumerate(lines) if ln.startswith("ODOMETRY"))
    assert len(last.landmark_ids) == len(lines) - last_odo - 2  # all SENSOR lines of the step but one
    assert np.all(np.concatenate([s.z[:, 0] for s in freiburg.steps]) > 0)
    sensor_lines = sum(1 for ln in lines if ln.startswith("SENSOR"))
    assert info["num_measurements"] == sensor_lines - 1


def test_freiburg_negative_range_error(data_root: pathlib.Path) -> None:
    sensor = data_root / "freiburg_ekf" / "sensor_data.dat"
    with pytest.raises(DataError, match=rf"{sensor}:\d+: negative range"):
        load_freiburg(sensor, None, negative_range="error")


def test_freiburg_bearings_wrapped(freiburg, data_root: pathlib.Path) -> None:
    b = np.concatenate([s.z[:, 1] for s in freiburg.steps])
    assert np.all(b >= -np.pi) and np.all(b < np.pi)
    # the file does contain unwrapped bearings (> pi): they must have been wrapped, not dropped
    raw = [float(ln.split()[3]) for ln in (data_root / "freiburg_ekf" / "sensor_data.dat").read_text().splitlines()
           if ln.startswith("SENSOR") and float(ln.split()[2]) > 0]
    assert max(raw) > np.pi
    np.testing.assert_allclose(np.sort(b), np.sort(np.asarray(wrap_angle(np.asarray(raw)))), atol=0)


def test_freiburg_world(data_root: pathlib.Path) -> None:
    world = load_freiburg_world(data_root / "freiburg_ekf" / "world.dat")
    np.testing.assert_array_equal(world[1], [2.0, 1.0])
    np.testing.assert_array_equal(world[9], [5.0, 9.0])


GOOD_HEAD = "ODOMETRY 0.1 0.1 0.0\nSENSOR 1 1.5 0.3\n"


@pytest.mark.parametrize(
    ("body", "bad_line", "message"),
    [
        (GOOD_HEAD + "SENSOR 2 1.0\n", 3, "expected 4 tokens"),
        (GOOD_HEAD + "ODOMETRY 0.1 0.1 0.0 9\n", 3, "expected 4 tokens"),
        (GOOD_HEAD + "SENSOR 2 nan 0.1\n", 3, "not finite"),
        (GOOD_HEAD + "SENSOR 2 1.0 inf\n", 3, "not finite"),
        (GOOD_HEAD + "SENSOR 2 1.0 abc\n", 3, "not a number"),
        (GOOD_HEAD + "SENSOR x 1.0 0.1\n", 3, "not an integer"),
        (GOOD_HEAD + "LASER 1 2 3\n", 3, "unknown record type"),
        ("SENSOR 1 1.5 0.3\nODOMETRY 0.1 0.1 0.0\n", 1, "before the first ODOMETRY"),
        (GOOD_HEAD + "SENSOR 1 1.6 0.2\n", 3, "observed twice"),
    ],
)
def test_freiburg_malformed_lines(tmp_path: pathlib.Path, body: str, bad_line: int, message: str) -> None:
    f = tmp_path / "sensor_data.dat"
    f.write_text(body)
    with pytest.raises(DataError, match=message) as err:
        load_freiburg(f)
    assert str(err.value).startswith(f"{f}:{bad_line}:")
    assert err.value.line == bad_line


def test_freiburg_zero_range_treated_like_negative(tmp_path: pathlib.Path) -> None:
    f = tmp_path / "sensor_data.dat"
    f.write_text(GOOD_HEAD + "SENSOR 2 0.0 0.1\n")
    seq, _ = load_freiburg(f)
    assert seq.info["dropped_measurements"] == 1
    assert seq.steps[0].landmark_ids.tolist() == [1]
    with pytest.raises(DataError, match=f"{f}:3: zero range"):
        load_freiburg(f, negative_range="error")


def test_freiburg_missing_and_bad_world(tmp_path: pathlib.Path) -> None:
    with pytest.raises(DataError, match="file not found"):
        load_freiburg(tmp_path / "nope.dat")
    f = tmp_path / "sensor_data.dat"
    f.write_text(GOOD_HEAD)
    w = tmp_path / "world.dat"
    w.write_text("1 2 1\n2 0\n")
    with pytest.raises(DataError, match=f"{w}:2: expected 3 tokens"):
        load_freiburg(f, w)
    w.write_text("1 2 1\n1 0 4\n")
    with pytest.raises(DataError, match=f"{w}:2: landmark 1 defined twice"):
        load_freiburg(f, w)


def test_dispatcher_freiburg_max_steps(data_root: pathlib.Path) -> None:
    cfg = FreiburgDatasetConfig(max_steps=10)
    seq, _ = load_planar_dataset(cfg, data_root, PlanarNoiseConfig(), seed=0)
    assert seq.num_steps == 10 and seq.stamps_s.shape == (11,)
    assert seq.info["dropped_measurements"] == 0  # the negative range is in the last step
    full, full_truth = load_planar_dataset(FreiburgDatasetConfig(world_file=None), data_root, PlanarNoiseConfig(),
                                           seed=0)
    assert full_truth.landmarks is None and full.num_steps == 331
    with pytest.raises(DataError, match="file not found"):
        load_planar_dataset(FreiburgDatasetConfig(sensor_file="nope/x.dat"), data_root, PlanarNoiseConfig(), 0)


# ------------------------------------------------------------------------------------ Victoria Park
def test_victoria_park_counts(victoria_path: pathlib.Path) -> None:
    seq, truth = load_victoria_park(victoria_path)
    lines = victoria_path.read_text().splitlines()
    n_odo = sum(1 for ln in lines if ln.startswith("ODOMETRY"))
    n_lm = sum(1 for ln in lines if ln.startswith("LANDMARK"))
    assert seq.num_steps == n_odo == 6968
    assert len(seq.landmark_ids) == 151
    assert seq.info["num_measurements"] + seq.info["dropped_initial_pose_measurements"] == n_lm
    assert truth.poses is None and truth.landmarks is None
    z = np.concatenate([s.z for s in seq.steps])
    assert np.all(z[:, 0] > 0) and np.all((z[:, 1] >= -np.pi) & (z[:, 1] < np.pi))


def test_victoria_park_round_trip(victoria_path: pathlib.Path) -> None:
    """r1/t/r2 back to (dx, dy, dtheta) reproduces the file; range/bearing back to (lx, ly) too."""
    seq, _ = load_victoria_park(victoria_path)
    lines = victoria_path.read_text().splitlines()
    odo = np.array([[float(v) for v in ln.split()[3:6]] for ln in lines if ln.startswith("ODOMETRY")])
    back = np.array([odometry_to_relative_pose(s.odometry) for s in seq.steps])
    np.testing.assert_allclose(back[:, :2], odo[:, :2], rtol=0, atol=ROUND_TRIP_ATOL)
    np.testing.assert_allclose(wrap_angle(back[:, 2] - odo[:, 2]), 0.0, atol=ROUND_TRIP_ATOL)
    lm = np.array([[float(v) for v in ln.split()[3:5]] for ln in lines if ln.startswith("LANDMARK")])
    z = np.concatenate([s.z for s in seq.steps])
    xy = z[:, :1] * np.column_stack([np.cos(z[:, 1]), np.sin(z[:, 1])])
    np.testing.assert_allclose(xy, lm, rtol=0, atol=1e-9)


def test_victoria_park_landmarks_attached_to_their_pose(tmp_path: pathlib.Path) -> None:
    f = tmp_path / "vp.txt"
    cov = "0.0001 0 0 4e-06 0 4e-06"
    f.write_text(
        f"ODOMETRY 0 1 1.0 0.0 0.5 {cov}\n"
        "LANDMARK 0 7 3.0 4.0 0.4 0 0.4\n"  # seen from the initial pose: dropped and counted
        f"ODOMETRY 1 2 0.0 0.0 0.2 {cov}\n"  # pure rotation
        "LANDMARK 2 9 0.0 -2.0 0.4 0 0.4\n"
        "LANDMARK 1 8 3.0 4.0 0.4 0 0.4\n"  # attached to the step ending at pose 1
    )
    seq, _ = load_victoria_park(f)
    assert seq.num_steps == 2 and seq.info["dropped_initial_pose_measurements"] == 1
    assert seq.steps[0].landmark_ids.tolist() == [8]
    np.testing.assert_allclose(seq.steps[0].z[0], [5.0, math.atan2(4.0, 3.0)])
    np.testing.assert_allclose(seq.steps[1].z[0], [2.0, -np.pi / 2])
    np.testing.assert_allclose(seq.steps[1].odometry, [0.0, 0.0, 0.2])
    pose = g(g(np.zeros(3), seq.steps[0].odometry), seq.steps[1].odometry)
    np.testing.assert_allclose(pose, [1.0, 0.0, 0.7], atol=1e-15)
    assert load_victoria_park(f, max_steps=1)[0].num_steps == 1


@pytest.mark.parametrize(
    ("body", "bad_line", "message"),
    [
        ("ODOMETRY 0 1 1.0 0.0 0.5 0.1 0 0 0.1 0\n", 1, "expected 12 tokens"),
        ("LANDMARK 0 7 3.0 4.0 0.4 0 0.4\n", 1, "before the first ODOMETRY"),
        ("ODOMETRY 0 1 1.0 0.0 nan 0.1 0 0 0.1 0 0.1\n", 1, "not finite"),
        ("ODOMETRY 0 1 1.0 0.0 0.5 0.1 0 0 0.1 0 0.1\nODOMETRY 5 6 1.0 0.0 0.5 0.1 0 0 0.1 0 0.1\n", 2,
         "chain broken"),
        ("ODOMETRY 0 1 1.0 0.0 0.5 0.1 0 0 0.1 0 0.1\nLANDMARK 4 7 3.0 4.0 0.4 0 0.4\n", 2, "unknown pose 4"),
        ("ODOMETRY 0 1 1.0 0.0 0.5 0.1 0 0 0.1 0 0.1\nPOINT 1 2\n", 2, "unknown record type"),
    ],
)
def test_victoria_park_malformed(tmp_path: pathlib.Path, body: str, bad_line: int, message: str) -> None:
    f = tmp_path / "vp.txt"
    f.write_text(body)
    with pytest.raises(DataError, match=message) as err:
        load_victoria_park(f)
    assert str(err.value).startswith(f"{f}:{bad_line}:")


def test_relative_pose_to_odometry_pure_rotation() -> None:
    np.testing.assert_allclose(relative_pose_to_odometry(0.0, 0.0, 0.3), [0.0, 0.0, 0.3], rtol=0, atol=ROUND_TRIP_ATOL)


def test_dispatcher_victoria_and_unknown_gtsam_file(victoria_path: pathlib.Path, tmp_path: pathlib.Path) -> None:
    seq, _ = load_planar_dataset(VictoriaParkDatasetConfig(max_steps=50), tmp_path, PlanarNoiseConfig(), 0)
    assert seq.num_steps == 50
    with pytest.raises(DataError, match="gtsam:no_such_file.txt"):
        load_planar_dataset(VictoriaParkDatasetConfig(file="gtsam:no_such_file.txt"), tmp_path, PlanarNoiseConfig(), 0)


# ---------------------------------------------------------------------------------------- simulator
def _same(pa, pb) -> bool:
    (a, ta), (b, tb) = pa, pb
    if a.num_steps != b.num_steps or not np.array_equal(ta.poses, tb.poses):
        return False
    if any(not np.array_equal(ta.landmarks[i], tb.landmarks[i]) for i in ta.landmarks):
        return False
    return all(
        np.array_equal(sa.odometry, sb.odometry) and np.array_equal(sa.landmark_ids, sb.landmark_ids)
        and np.array_equal(sa.z, sb.z)
        for sa, sb in zip(a.steps, b.steps)
    )


@pytest.mark.parametrize("trajectory", ["loop", "random"])
def test_simulator_determinism(trajectory: str) -> None:
    cfg = PlanarSimDatasetConfig(num_steps=60, trajectory=trajectory)
    noise = PlanarNoiseConfig()
    a, b, c = simulate_planar(cfg, noise, 7), simulate_planar(cfg, noise, 7), simulate_planar(cfg, noise, 8)
    assert _same(a, b)
    assert not _same(a, c)
    seq, truth = a
    assert truth.poses.shape == (61, 3) and len(seq.steps) == 60
    # the gauge convention: the sequence starts at the simulator's true start pose
    np.testing.assert_array_equal(truth.poses[0], seq.initial_pose)


@pytest.mark.parametrize("trajectory", ["loop", "random"])
def test_simulator_noise_free_is_exact_and_sensor_limits(trajectory: str) -> None:
    cfg = PlanarSimDatasetConfig(num_steps=150, trajectory=trajectory, noise_free=True,
                                 sensor_range_m=6.0, fov_rad=np.pi / 2)
    seq, truth = simulate_planar(cfg, PlanarNoiseConfig(), 3)
    ids_all = np.array(sorted(truth.landmarks))
    lm_all = np.vstack([truth.landmarks[i] for i in ids_all])
    n_obs = 0
    for k, step in enumerate(seq.steps):
        pose = truth.poses[k + 1]
        np.testing.assert_array_equal(g(truth.poses[k], step.odometry), pose)
        if len(step.landmark_ids):
            lm = np.vstack([truth.landmarks[int(i)] for i in step.landmark_ids])
            np.testing.assert_array_equal(step.z, h(pose, lm))
        # visible set = exactly those inside range and field of view (and outside the blind zone)
        zz = h(pose, lm_all)
        expect = (zz[:, 0] <= cfg.sensor_range_m) & (np.abs(zz[:, 1]) <= cfg.fov_rad / 2) & (
            zz[:, 0] >= seq.info["min_range_m"]
        )
        assert step.landmark_ids.tolist() == ids_all[expect].tolist()
        n_obs += len(step.landmark_ids)
    assert n_obs > 0
    assert seq.info["min_range_m"] < cfg.sensor_range_m / 2


def test_simulator_noisy_measurements_within_sensor_limits() -> None:
    cfg = PlanarSimDatasetConfig(num_steps=100, sensor_range_m=5.0, fov_rad=2.0)
    seq, truth = simulate_planar(cfg, PlanarNoiseConfig(), 11)
    for k, step in enumerate(seq.steps):
        if len(step.landmark_ids):
            lm = np.vstack([truth.landmarks[int(i)] for i in step.landmark_ids])
            zt = h(truth.poses[k + 1], lm)
            assert np.all(zt[:, 0] <= 5.0) and np.all(np.abs(zt[:, 1]) <= 1.0)
            assert np.all(step.z[:, 0] > 0) and np.all((step.z[:, 1] >= -np.pi) & (step.z[:, 1] < np.pi))


def test_simulator_motion_noise_covariance() -> None:
    noise = PlanarNoiseConfig(motion_var=(0.1, 0.05, 0.01))
    cfg = PlanarSimDatasetConfig(num_steps=COV_TEST_STEPS, num_landmarks=1, trajectory="random")
    seq, truth = simulate_planar(cfg, noise, 123)
    pred = np.array([g(truth.poses[k], s.odometry) for k, s in enumerate(seq.steps)])
    eps = truth.poses[1:] - pred
    eps[:, 2] = wrap_angle(eps[:, 2])
    n = eps.shape[0]
    emp = eps.T @ eps / n  # zero-mean noise: second moment about 0
    sd = np.sqrt(np.asarray(noise.motion_var))
    expected = np.diag(noise.motion_var)
    se = np.outer(sd, sd) / math.sqrt(n)
    se[np.diag_indices(3)] = np.asarray(noise.motion_var) * math.sqrt(2.0 / n)
    assert np.all(np.abs(emp - expected) <= COV_TOLERANCE_SE * se), (emp, expected)
    assert np.all(np.abs(eps.mean(axis=0)) <= COV_TOLERANCE_SE * sd / math.sqrt(n))


def test_simulator_measurement_noise_variance() -> None:
    noise = PlanarNoiseConfig(meas_var=(0.04, 0.01))
    cfg = PlanarSimDatasetConfig(num_steps=2000)
    seq, truth = simulate_planar(cfg, noise, 5)
    resid = []
    for k, step in enumerate(seq.steps):
        if len(step.landmark_ids):
            lm = np.vstack([truth.landmarks[int(i)] for i in step.landmark_ids])
            d = step.z - h(truth.poses[k + 1], lm)
            d[:, 1] = wrap_angle(d[:, 1])
            resid.append(d)
    r = np.vstack(resid)
    n = r.shape[0]
    var = (r**2).mean(axis=0)
    assert np.all(np.abs(var - noise.meas_var) <= COV_TOLERANCE_SE * np.asarray(noise.meas_var) * math.sqrt(2 / n))


def test_dispatcher_simulator(tmp_path: pathlib.Path) -> None:
    cfg = PlanarSimDatasetConfig(num_steps=20)
    a = load_planar_dataset(cfg, tmp_path, PlanarNoiseConfig(), seed=4)
    assert _same(a, simulate_planar(cfg, PlanarNoiseConfig(), 4))
