"""Planar landmark-SLAM datasets: the Freiburg EKF files, Victoria Park (gtsam) and a seeded simulator.

Every loader returns a ``(PlanarSequence, PlanarGroundTruth)`` pair (:mod:`app.planar.sequence`): the
measurements estimators receive and, apart, the ground truth only evaluation reads. Every malformed
input raises :class:`~app.core.errors.DataError` naming ``file:line``.

The initial pose of each sequence is the gauge every estimator anchors pose 0 to (EKF initial mean,
smoother prior). Where it comes from (also in ``info["initial_pose"]``):

* Freiburg: the origin ``(0, 0, 0)``, the exercise framework's initial state; ``world.dat`` gives the
  landmarks in that same frame (every estimator's map lies ~0.3 m RMS from it with no alignment), so
  landmark errors are computed unaligned.
* Victoria Park: the origin, i.e. the frame of the file's first pose (the file holds only relative
  odometry and relative landmark observations). No ground truth.
* Simulator: the true start pose of the simulated run, ``(0.3 W, 0, pi/2)`` on the loop and the
  origin on the random walk. It is a constant of the trajectory type, not a draw, and it is the gauge
  convention: estimates are expressed in the simulator's world frame, so ATE needs no alignment.

Decisions (documented in ``docs/`` and reported in ``PlanarSequence.info``):

* Freiburg ``sensor_data.dat``: bearings are wrapped to [-pi, pi) (they are not wrapped in the file).
  A SENSOR line with a range <= 0 (the file's last line has ``-0.035``; a range of exactly 0 has an
  undefined bearing) is unusable: ``negative_range="drop"`` (default) drops it and records it in
  ``info["dropped_measurements"]`` (count) and ``info["dropped_measurement_details"]`` (``file:line``
  and values); ``"error"`` raises DataError. The files carry no time stamps: ``stamps_s`` is the
  step index (1 s per step, synthetic). No ground-truth poses; ``world.dat`` gives ground-truth
  landmarks.
* Victoria Park (``victoria_park.txt`` shipped with gtsam): ``ODOMETRY i j dx dy dtheta`` + 6
  covariance values is the relative Pose2 of pose j in the frame of pose i; it is converted exactly to
  the rotate-translate-rotate controls ``r1 = atan2(dy, dx)``, ``t = hypot(dx, dy)``,
  ``r2 = dtheta - r1`` (``r1 = 0`` when ``t`` is ~0). ``LANDMARK p l lx ly`` + 3 covariance values
  is landmark l in the robot frame of pose p, converted to range ``hypot(lx, ly)`` and bearing
  ``atan2(ly, lx)`` (as gtsam's own ``dataset.cpp`` does) and attached to the step that ends at pose
  p. Measurements of the initial pose (p = the first ODOMETRY's ``i``) have no step to attach to and
  are dropped and counted (the shipped file has none). Pose and landmark ids share one namespace in
  the file; landmark ids are kept as in the file. No time stamps (step index) and no ground truth.
* Simulator: see :func:`simulate_planar`.
"""
from __future__ import annotations

import math
import os
import pathlib
from collections.abc import Iterator
from typing import Literal

import numpy as np

from app.planar.config import (
    FreiburgDatasetConfig,
    PlanarNoiseConfig,
    PlanarSimDatasetConfig,
    VictoriaParkDatasetConfig,
)
from app.planar.sequence import PlanarGroundTruth, PlanarSequence, PlanarStep
from app.core.errors import ConfigError, DataError
from app.core.parsing import parse_float, parse_int, read_text
from factors.planar import g, h, wrap_angle

PathLike = str | os.PathLike[str]

# Below this translation [m] an odometry step is a pure rotation: r1 = atan2(dy, dx) would be
# numerically meaningless, so r1 = 0 and r2 = dtheta (g() then reproduces the step exactly).
_PURE_ROTATION_T_M = 1e-12

_STAMP_NOTE = "synthetic: step index in seconds (the file has no time stamps)"
_ORIGIN_GAUGE = "origin (0, 0, 0): the frame of the first pose"


# --------------------------------------------------------------------------------------------- utils
def _lines(path: pathlib.Path) -> Iterator[tuple[int, list[str]]]:
    """(1-based line number, tokens) of every non-blank, non-comment (``#``) line."""
    for lineno, raw in enumerate(read_text(path).splitlines(), start=1):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        yield lineno, stripped.split()


def _number(tok: str, path: pathlib.Path, lineno: int, what: str) -> float:
    return parse_float(tok, path, lineno, what)


def _integer(tok: str, path: pathlib.Path, lineno: int, what: str) -> int:
    return parse_int(tok, path, lineno, what, minimum=0)


def _expect_tokens(toks: list[str], n: int, path: pathlib.Path, lineno: int, form: str) -> None:
    if len(toks) != n:
        raise DataError(path, f"expected {n} tokens ({form}), got {len(toks)}", lineno)


class _StepBuilder:
    """Accumulates the measurements of one step, rejecting a landmark seen twice in it."""

    def __init__(self, odometry: np.ndarray) -> None:
        self.odometry = odometry
        self.ids: list[int] = []
        self.z: list[tuple[float, float]] = []
        self._lines: dict[int, int] = {}

    def add(self, lid: int, rng: float, bearing: float, path: pathlib.Path, lineno: int) -> None:
        if lid in self._lines:
            raise DataError(
                path, f"landmark {lid} observed twice in one step (first at line {self._lines[lid]})", lineno
            )
        self._lines[lid] = lineno
        self.ids.append(lid)
        self.z.append((rng, float(wrap_angle(bearing))))

    def build(self) -> PlanarStep:
        return PlanarStep(
            odometry=self.odometry,
            landmark_ids=np.asarray(self.ids, dtype=np.int64),
            z=np.asarray(self.z, dtype=float).reshape(-1, 2),
        )


def _count_info(steps: list[PlanarStep]) -> dict[str, int]:
    ids: set[int] = set()
    for s in steps:
        ids.update(int(i) for i in s.landmark_ids)
    return {
        "num_steps": len(steps),
        "num_measurements": int(sum(len(s.landmark_ids) for s in steps)),
        "num_landmarks_observed": len(ids),
    }


# ------------------------------------------------------------------------------------------ Freiburg
def load_freiburg_world(world_path: PathLike) -> dict[int, np.ndarray]:
    """``world.dat``: lines ``id x y`` -> {id: (2,) position [m]}."""
    path = pathlib.Path(world_path)
    landmarks: dict[int, np.ndarray] = {}
    first_line: dict[int, int] = {}
    for lineno, toks in _lines(path):
        _expect_tokens(toks, 3, path, lineno, "id x y")
        lid = _integer(toks[0], path, lineno, "landmark id")
        xy = np.array([_number(t, path, lineno, "landmark position") for t in toks[1:]])
        if lid in landmarks:
            raise DataError(path, f"landmark {lid} defined twice (first at line {first_line[lid]})", lineno)
        landmarks[lid] = xy
        first_line[lid] = lineno
    if not landmarks:
        raise DataError(path, "no landmarks in file")
    return landmarks


def load_freiburg(
    sensor_path: PathLike,
    world_path: PathLike | None = None,
    negative_range: Literal["drop", "error"] = "drop",
    max_steps: int | None = None,
) -> tuple[PlanarSequence, PlanarGroundTruth]:
    """Load the Freiburg ``sensor_data.dat`` (``ODOMETRY r1 t r2`` / ``SENSOR id range bearing``) and,
    as the ground truth, the landmarks of ``world_path`` (no ground-truth poses).

    Raises DataError (``file:line``) on a wrong token count, a non-number, NaN/inf, an unknown record
    type, a SENSOR line before the first ODOMETRY, a landmark observed twice in one step, a landmark
    missing from ``world_path``, a missing file, and (``negative_range="error"``) on a range <= 0. See the module docstring.
    ``max_steps``: stop reading at the ODOMETRY line that would start step ``max_steps + 1``.
    """
    if negative_range not in ("drop", "error"):
        raise ValueError(f"negative_range must be 'drop' or 'error', got {negative_range!r}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    path = pathlib.Path(sensor_path)
    builders: list[_StepBuilder] = []
    dropped: list[dict[str, object]] = []
    first_seen: dict[int, int] = {}  # landmark id -> line of its first observation
    for lineno, toks in _lines(path):
        tag = toks[0]
        if tag == "ODOMETRY":
            _expect_tokens(toks, 4, path, lineno, "ODOMETRY r1 t r2")
            u = np.array([_number(t, path, lineno, "odometry") for t in toks[1:]])
            if max_steps is not None and len(builders) >= max_steps:
                break
            builders.append(_StepBuilder(u))
        elif tag == "SENSOR":
            _expect_tokens(toks, 4, path, lineno, "SENSOR id range bearing")
            if not builders:
                raise DataError(path, "SENSOR line before the first ODOMETRY line", lineno)
            lid = _integer(toks[1], path, lineno, "landmark id")
            rng = _number(toks[2], path, lineno, "range")
            bearing = _number(toks[3], path, lineno, "bearing")
            if rng <= 0.0:
                reason = "negative range" if rng < 0.0 else "zero range (bearing undefined)"
                if negative_range == "error":
                    raise DataError(path, f"{reason} {rng} for landmark {lid}", lineno)
                dropped.append(
                    {"where": f"{path}:{lineno}", "landmark_id": lid, "range_m": rng,
                     "bearing_rad": bearing, "reason": reason}
                )
                continue
            builders[-1].add(lid, rng, bearing, path, lineno)
            first_seen.setdefault(lid, lineno)
        else:
            raise DataError(path, f"unknown record type {tag!r} (expected ODOMETRY or SENSOR)", lineno)
    if not builders:
        raise DataError(path, "no ODOMETRY lines in file")
    steps = [b.build() for b in builders]
    gt_landmarks = None if world_path is None else load_freiburg_world(world_path)
    if gt_landmarks is not None:
        # an observed landmark the ground truth lacks would be left out of the landmark RMSE unsaid
        unknown = sorted(set(first_seen) - set(gt_landmarks))
        if unknown:
            lid = unknown[0]
            more = f" ({len(unknown)} such ids: {unknown[:10]})" if len(unknown) > 1 else ""
            raise DataError(path, f"landmark {lid} is not in the world file {world_path}{more}: another map's "
                            "world file? (dataset.world_file: null runs without landmark ground truth)",
                            first_seen[lid])
    info: dict[str, object] = {
        "name": "freiburg",
        "kind": "freiburg",
        "sensor_file": str(path),
        "world_file": None if world_path is None else str(world_path),
        **_count_info(steps),
        "num_gt_landmarks": 0 if gt_landmarks is None else len(gt_landmarks),
        "max_steps": max_steps,
        "negative_range": negative_range,
        "dropped_measurements": len(dropped),
        "dropped_measurement_details": dropped,
        "stamps": _STAMP_NOTE,
        "initial_pose": _ORIGIN_GAUGE + " (the exercise's convention; world.dat is in this frame)",
        "ground_truth": "landmarks (world.dat)" if gt_landmarks is not None else "none",
    }
    seq = PlanarSequence(
        name="freiburg",
        steps=steps,
        stamps_s=np.arange(len(steps) + 1, dtype=float),
        initial_pose=np.zeros(3),
        info=info,
    )
    return seq, PlanarGroundTruth(poses=None, landmarks=gt_landmarks)


# -------------------------------------------------------------------------------------- Victoria Park
def relative_pose_to_odometry(dx: float, dy: float, dtheta: float) -> np.ndarray:
    """Relative Pose2 (dx, dy in the start frame, dtheta) -> ``[r1, t, r2]``; the inverse of
    :func:`factors.planar.odometry_to_relative_pose`, so ``g(pose, u)`` reproduces the file's step."""
    t = math.hypot(dx, dy)
    r1 = math.atan2(dy, dx) if t > _PURE_ROTATION_T_M else 0.0
    r2 = float(wrap_angle(dtheta - r1))
    return np.array([r1, t, r2])


def load_victoria_park(path: PathLike, max_steps: int | None = None) -> tuple[PlanarSequence, PlanarGroundTruth]:
    """Load gtsam's ``victoria_park.txt`` (see the module docstring for the format and decisions); the
    ground truth is empty (the file has none).

    ``max_steps``: stop after that many ODOMETRY lines (their LANDMARK lines included).
    """
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    p = pathlib.Path(path)
    builders: list[_StepBuilder] = []
    pose_ids: list[int] = []  # pose_ids[k] = file id of pose k (k = 0 initial pose)
    step_of_pose: dict[int, int] = {}  # file pose id -> index into builders of the step ending there
    dropped_initial = 0
    odo_cov: list[np.ndarray] = []
    meas_cov: list[np.ndarray] = []
    for lineno, toks in _lines(p):
        tag = toks[0]
        if tag == "ODOMETRY":
            _expect_tokens(toks, 12, p, lineno, "ODOMETRY i j dx dy dtheta + 6 covariance values")
            i = _integer(toks[1], p, lineno, "pose id")
            j = _integer(toks[2], p, lineno, "pose id")
            vals = [_number(t, p, lineno, "odometry") for t in toks[3:]]
            if not pose_ids:
                pose_ids.append(i)
            elif i != pose_ids[-1]:
                raise DataError(p, f"odometry chain broken: edge starts at pose {i}, last pose is {pose_ids[-1]}", lineno)
            if j in step_of_pose or j == pose_ids[0]:
                raise DataError(p, f"pose {j} defined twice", lineno)
            if max_steps is not None and len(builders) >= max_steps:
                break
            pose_ids.append(j)
            step_of_pose[j] = len(builders)
            builders.append(_StepBuilder(relative_pose_to_odometry(*vals[:3])))
            odo_cov.append(np.asarray(vals[3:]))
        elif tag == "LANDMARK":
            _expect_tokens(toks, 8, p, lineno, "LANDMARK pose_id landmark_id lx ly + 3 covariance values")
            pid = _integer(toks[1], p, lineno, "pose id")
            lid = _integer(toks[2], p, lineno, "landmark id")
            vals = [_number(t, p, lineno, "landmark") for t in toks[3:]]
            if not pose_ids:
                raise DataError(p, "LANDMARK line before the first ODOMETRY line", lineno)
            if pid == pose_ids[0]:
                dropped_initial += 1
                continue
            if pid not in step_of_pose:
                raise DataError(p, f"LANDMARK refers to unknown pose {pid}", lineno)
            lx, ly = vals[0], vals[1]
            rng = math.hypot(lx, ly)
            if rng <= 0.0:
                raise DataError(p, f"landmark {lid} at zero range (bearing undefined)", lineno)
            builders[step_of_pose[pid]].add(lid, rng, math.atan2(ly, lx), p, lineno)
            meas_cov.append(np.asarray(vals[2:]))
        else:
            raise DataError(p, f"unknown record type {tag!r} (expected ODOMETRY or LANDMARK)", lineno)
    if not builders:
        raise DataError(p, "no ODOMETRY lines in file")
    steps = [b.build() for b in builders]
    info: dict[str, object] = {
        "name": "victoria_park",
        "kind": "victoria_park",
        "file": str(p),
        **_count_info(steps),
        "max_steps": max_steps,
        "dropped_initial_pose_measurements": dropped_initial,
        "file_pose_ids": {"first": pose_ids[0], "last": pose_ids[-1]},
        # The file's own covariances are not used (the experiment's noise config is); summarised here.
        "file_odometry_cov_upper_median": np.median(np.asarray(odo_cov), axis=0).tolist(),
        "file_landmark_cov_xx_xy_yy_median": (
            np.median(np.asarray(meas_cov), axis=0).tolist() if meas_cov else None
        ),
        "stamps": _STAMP_NOTE,
        "initial_pose": _ORIGIN_GAUGE + " (the file holds relative odometry only)",
        "ground_truth": "none",
    }
    seq = PlanarSequence(
        name="victoria_park",
        steps=steps,
        stamps_s=np.arange(len(steps) + 1, dtype=float),
        initial_pose=np.zeros(3),
        info=info,
    )
    return seq, PlanarGroundTruth()


# ------------------------------------------------------------------------------------------ simulator
# Landmarks closer than this many range standard deviations are not reported (a sensor blind zone):
# a noisy range then stays positive with probability 1 - 1e-9, so every measurement is usable by the
# inverse observation model (which needs range > 0).
_MIN_RANGE_SIGMAS = 6.0
# "loop": radius of the circuit as a fraction of the world side (inside the landmark square).
_LOOP_RADIUS_FRAC = 0.3
# "loop": the pursuit target is this many steps ahead on the circle.
_LOOP_LOOKAHEAD_STEPS = 3.0
# Largest commanded heading change per step [rad] (r1 + r2).
_MAX_TURN_RAD = 0.6
# "random": std-dev of the random heading change per step [rad], and the half-width (fraction of the
# world side) of the central box outside which the walker turns back towards the centre.
_RANDOM_TURN_SIGMA_RAD = 0.3
_RANDOM_BOX_FRAC = 0.35


def _steer(delta: float) -> np.ndarray:
    """Control for a heading change ``delta`` (clipped), split equally before/after the translation."""
    d = float(np.clip(delta, -_MAX_TURN_RAD, _MAX_TURN_RAD))
    return np.array([d / 2.0, 0.0, d / 2.0])


def simulate_planar(cfg: PlanarSimDatasetConfig, noise: PlanarNoiseConfig, seed: int
                    ) -> tuple[PlanarSequence, PlanarGroundTruth]:
    """A seeded planar world with exact ground truth, generated with the estimators' own model.

    Returns the measurements (odometry, range-bearing observations, the initial pose) and, apart, the
    ground truth (true poses, true landmarks, and in its ``info`` the noise variances drawn with).
    The initial pose is the TRUE start pose (a constant of the trajectory type, see the module
    docstring): the gauge convention, so every estimate is in the simulator's world frame.

    * Landmarks (ids 0..N-1) uniform in the square ``[-W/2, W/2]^2`` (W = ``world_size_m``).
    * Controls ``u = [r1, t, r2]`` with ``t = speed_m_per_step``, steering computed from the TRUE pose:
      ``"loop"`` pursues a point a few steps ahead on a circle of radius 0.3 W about the centre
      (counter-clockwise, repeated laps = loop closures); ``"random"`` turns by N(0, 0.3^2) rad per step
      and heads back to the centre when outside the central box of half-width 0.35 W.
    * True motion ``x_t = g(x_{t-1}, u_t) + eps_t``, ``eps ~ N(0, diag(noise.motion_var))`` in world
      (x, y, theta), theta wrapped: exactly the EKF's model, so NEES is meaningful. The reported
      odometry is ``u_t`` itself.
    * Measurements ``z = h(x_t, l) + delta``, ``delta ~ N(0, diag(noise.meas_var))``, bearing wrapped,
      for every landmark with ``min_range <= true range <= sensor_range_m`` and
      ``|true bearing| <= fov_rad / 2``; ``min_range`` = 6 range sigmas (a blind zone keeping noisy
      ranges positive).
    * ``noise_free``: eps = delta = 0. All randomness comes from ``np.random.default_rng(seed)``.
    """
    rng = np.random.default_rng(seed)
    w = float(cfg.world_size_m)
    n_steps = int(cfg.num_steps)
    speed = float(cfg.speed_m_per_step)
    landmarks = rng.uniform(-w / 2.0, w / 2.0, size=(int(cfg.num_landmarks), 2))
    ids = np.arange(landmarks.shape[0], dtype=np.int64)
    motion_sd = np.sqrt(np.asarray(noise.motion_var, dtype=float))
    meas_sd = np.sqrt(np.asarray(noise.meas_var, dtype=float))
    min_range = _MIN_RANGE_SIGMAS * float(meas_sd[0])
    half_fov = float(cfg.fov_rad) / 2.0
    radius = _LOOP_RADIUS_FRAC * w

    if cfg.trajectory == "loop":
        pose = np.array([radius, 0.0, np.pi / 2.0])
    else:
        pose = np.array([0.0, 0.0, 0.0])
    initial = pose.copy()
    poses = np.empty((n_steps + 1, 3))
    poses[0] = pose
    steps: list[PlanarStep] = []
    for k in range(n_steps):
        x, y, th = pose
        if cfg.trajectory == "loop":
            phi = math.atan2(y, x) + _LOOP_LOOKAHEAD_STEPS * speed / radius
            target = radius * np.array([math.cos(phi), math.sin(phi)])
            u = _steer(wrap_angle(math.atan2(target[1] - y, target[0] - x) - th))
        else:
            if max(abs(x), abs(y)) > _RANDOM_BOX_FRAC * w:
                u = _steer(wrap_angle(math.atan2(-y, -x) - th))
            else:
                u = _steer(rng.normal(0.0, _RANDOM_TURN_SIGMA_RAD))
        u[1] = speed
        pose = g(pose, u)
        if not cfg.noise_free:
            pose = pose + rng.normal(0.0, 1.0, 3) * motion_sd
            pose[2] = wrap_angle(pose[2])
        poses[k + 1] = pose
        z_true = h(pose, landmarks)
        visible = (z_true[:, 0] >= min_range) & (z_true[:, 0] <= cfg.sensor_range_m) & (
            np.abs(z_true[:, 1]) <= half_fov
        )
        z = z_true[visible]
        if not cfg.noise_free:
            z = z + rng.normal(0.0, 1.0, z.shape) * meas_sd
            z[:, 1] = wrap_angle(z[:, 1])
        steps.append(PlanarStep(odometry=u, landmark_ids=ids[visible].copy(), z=z.reshape(-1, 2)))

    info: dict[str, object] = {
        "name": "planar_sim",
        "kind": "planar_sim",
        "seed": int(seed),
        "trajectory": cfg.trajectory,
        "num_landmarks": int(cfg.num_landmarks),
        **_count_info(steps),
        "world_size_m": w,
        "speed_m_per_step": speed,
        "sensor_range_m": float(cfg.sensor_range_m),
        "min_range_m": min_range,
        "fov_rad": float(cfg.fov_rad),
        "noise_free": bool(cfg.noise_free),
        "stamps": "synthetic: step index in seconds",
        "initial_pose": "the simulator's true start pose (gauge convention: estimates in its world frame)",
        "ground_truth": "poses and landmarks (exact)",
    }
    seq = PlanarSequence(
        name="planar_sim",
        steps=steps,
        stamps_s=np.arange(n_steps + 1, dtype=float),
        initial_pose=initial,
        info=info,
    )
    truth = PlanarGroundTruth(
        poses=poses,
        landmarks={int(i): landmarks[i].copy() for i in ids},
        info={"true_motion_var": [0.0] * 3 if cfg.noise_free else list(noise.motion_var),
              "true_meas_var": [0.0] * 2 if cfg.noise_free else list(noise.meas_var)},
    )
    return seq, truth


# ---------------------------------------------------------------------------------------- dispatcher
_GTSAM_PREFIX = "gtsam:"


def resolve_data_path(ref: str, data_root: pathlib.Path) -> pathlib.Path:
    """``"gtsam:NAME"`` -> ``gtsam.findExampleDataFile(NAME)``; otherwise ``data_root / ref``."""
    if ref.startswith(_GTSAM_PREFIX):
        name = ref[len(_GTSAM_PREFIX):]
        import gtsam  # deferred: importing gtsam costs ~0.3 s and only this branch needs it

        try:
            return pathlib.Path(gtsam.findExampleDataFile(name))
        except (FileNotFoundError, RuntimeError) as exc:
            raise DataError(ref, f"not a gtsam example data file: {exc}") from exc
    return pathlib.Path(data_root) / ref


def load_planar_dataset(
    cfg: FreiburgDatasetConfig | VictoriaParkDatasetConfig | PlanarSimDatasetConfig,
    data_root: pathlib.Path,
    noise: PlanarNoiseConfig,
    seed: int,
) -> tuple[PlanarSequence, PlanarGroundTruth]:
    """Build the (measurements, ground truth) pair a planar experiment config asks for (paths relative
    to ``data_root``; ``noise`` and ``seed`` drive only the simulator)."""
    if isinstance(cfg, FreiburgDatasetConfig):
        sensor = resolve_data_path(cfg.sensor_file, data_root)
        world = None if cfg.world_file is None else resolve_data_path(cfg.world_file, data_root)
        loaded = load_freiburg(sensor, world, negative_range=cfg.negative_range, max_steps=cfg.max_steps)
    elif isinstance(cfg, VictoriaParkDatasetConfig):
        loaded = load_victoria_park(resolve_data_path(cfg.file, data_root), max_steps=cfg.max_steps)
    elif isinstance(cfg, PlanarSimDatasetConfig):
        min_range = _MIN_RANGE_SIGMAS * math.sqrt(noise.meas_var[0])
        if min_range >= cfg.sensor_range_m:
            raise ConfigError(
                f"keys 'noise.meas_var' / 'dataset.sensor_range_m': the simulator observes ranges from "
                f"{_MIN_RANGE_SIGMAS:g} range sigmas ({min_range:.3g} m) up to sensor_range_m "
                f"({cfg.sensor_range_m:g} m), so it would produce no observation: every estimator would be "
                "dead reckoning")
        loaded = simulate_planar(cfg, noise, seed)
    else:
        raise TypeError(f"unknown planar dataset config {type(cfg).__name__}")
    check_measurements_carry_weight(loaded[0], noise)
    return loaded


# A range measurement whose noise sigma exceeds this many times the longest range measured says nothing about
# where the landmark is; a bearing whose sigma exceeds pi is uniform on the circle. When both hold, no
# measurement carries weight: the EKF's gain and the smoothers' factors vanish next to the motion noise and
# every estimator silently returns dead reckoning (meas_var 1e300 did, with exit code 0).
RANGE_SIGMA_MAX_RANGES = 10.0
BEARING_SIGMA_MAX_RAD = math.pi


def check_measurements_carry_weight(seq: PlanarSequence, noise: PlanarNoiseConfig) -> None:
    """ConfigError naming ``noise.meas_var`` when, for the ranges in ``seq``, neither the range nor the
    bearing variance leaves a measurement any weight (:data:`RANGE_SIGMA_MAX_RANGES`,
    :data:`BEARING_SIGMA_MAX_RAD`). A sequence without measurements passes (nothing to weigh)."""
    ranges = [float(np.max(st.z[:, 0])) for st in seq.steps if len(st.z)]
    if not ranges:
        return
    longest = max(ranges)
    sigma_r, sigma_b = math.sqrt(noise.meas_var[0]), math.sqrt(noise.meas_var[1])
    if sigma_r > RANGE_SIGMA_MAX_RANGES * longest and sigma_b > BEARING_SIGMA_MAX_RAD:
        raise ConfigError(
            f"key 'noise.meas_var': range sigma {sigma_r:.3g} m is over {RANGE_SIGMA_MAX_RANGES:g} x the longest "
            f"range of {seq.name} ({longest:.3g} m) and bearing sigma {sigma_b:.3g} rad over pi: no measurement "
            "carries weight, every estimator would return dead reckoning")
