"""The pixel noise (and the velocity noise) of a drive estimated from its own residuals, without ground truth.

Variance-component estimation (Helmert / method of moments) at the batch optimum of the velocity-input graph
(:class:`app.vislam.smoothers.ViBatch`, configured by the config's ``noise`` / ``gtsam`` / ``tracks``
sections): for a group g of rows whitened with the assumed sigma_g,

    sigma_hat_g^2 = sigma_g^2 * sum_{rows in g} r_w^2 / r_g,   r_g = sum_{rows in g} (1 - h_ii),

where h_ii are the diagonal entries of the hat matrix ``J (J^T J)^-1 J^T`` of the whitened Jacobian J of
every accepted row at the optimum (r_g is the group's part of the redundancy rows - parameters; the residual
projector's trace restricted to the group). The trace is computed by Hutchinson's estimator
``E[z^T J_g N^-1 J_g^T z]`` with Rademacher probes z (seeded from the config), one sparse factorisation of
``N = J^T J``: its relative error is below ``sqrt(2 / (probes * trace))`` (eigenvalues in [0, 1]).

Groups: the stereo rows (sigma_px; every row of the 3-number factor, whitened per row, so one pixel sigma
scales all of them), the motion factors' rotation rows (motion_sigma_w_radps) and translation rows
(motion_sigma_v_mps); the priors enter J (parameters) but are not estimated.

Accepted stereo observations: a factor whose whitened 3-vector has ``||r_w||^2 <= chi2_3(gate_probability)``
at the current sigma (not the graph's robust kernel: Huber 1.345 on a 3-vector norm would cut Gaussian
residuals, chi2_3's median is 2.37 = 1.54^2). Rejected factors leave J (outliers); the accepted residuals are
those of a chi2_3 truncated at the gate, whose mean is ``3 * F_5(g) / F_3(g)``, so the sum is divided by that
factor too (the estimate is then unbiased for Gaussian rows plus far outliers). The gate moves with the
estimate: with the solve fixed, gate and sigma are iterated to a fixed point (the redundancy per accepted row
held at the solve's value); the graph is then re-solved at the new sigma, until the sigma changes by less than
``OUTER_RELATIVE_TOL``.

Robust check: ``1.4826 * median(|r_w|)`` of the accepted and rejected stereo rows together (every usable
observation), times ``sigma * sqrt(rows / redundancy)`` (the rows' residual variance is (1 - h) sigma^2).

Whiteness check: the estimate assumes independent rows. The lag-1 autocorrelation of the accepted residuals of
one landmark in consecutive frames (:func:`track_lag1_autocorrelation`) is ~0 for white noise (simulator -0.03
to -0.08); above ``MAX_TRACK_AUTOCORRELATION`` the estimate is flagged (``NoiseEstimate.white`` False): the
rows are a correlated process whose white-noise scatter is not the weight the estimators need.

Effective sigma for correlated track errors: if the errors along a track are an AR(1) process with lag-1
autocorrelation rho and marginal sigma s, the mean of n of them has variance ``s^2 / n * (1 + rho) / (1 - rho)``
for n >> 1 / (1 - rho) (the sum of the autocovariances ``s^2 (1 + 2 sum_k rho^k)``), i.e. a track carries the
information about a constant (its landmark) of n white rows of sigma

    sigma_eff = sigma_hat * sqrt((1 + rho) / (1 - rho)).

The estimators assume white rows, so this is the sigma at which their weight of a track's information matches
its variance. The procedure (deterministic, no choice after the fact): ``sigma_hat`` = the Helmert fixed point
above; ``rho`` = the POOLED lag-1 autocorrelation of the accepted, whitened stereo rows (uL, uR, v stacked: one
correlation over every (k, k+1) pair of every row, i.e. the three rows weighted by their pairs, which are the
same pairs) at the last solve of that fixed point (solved within ``OUTER_RELATIVE_TOL`` of sigma_hat); one
rho because one pixel sigma scales all three rows; clipped at 0 (white rows give a slightly negative lag-1
from the landmark fit, -1 / (n - 1) for a fitted mean: a deflation would be an artefact of the fit, not of the
noise); the factor is applied once, not iterated (rho measured at sigma_eff instead differs: the residuals
of a solve depend on its weights). Caveats: the residuals are those after the landmark fit, which absorbs
part of a slowly varying error (both sigma_hat and rho are then low), and tracks of n frames carry a little
more than the asymptotic factor says (the finite-n term ``-2 rho (1 - rho^n) / (n (1 - rho)^2)``, not used).

Pure functions (residuals in, sigma out) first; :func:`estimate_noise` runs the solves on a config. The module
knows no files or command line: ``slamlab noise-estimate <config.yaml> --data-root <dir>`` (app/commands/noise.py,
the config through the experiment loader with ``--set``) prints the estimate. Ground truth is never loaded (the simulator generates its own, which is dropped).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.stats import chi2

from app.core.errors import ConfigError
from app.core.estimator import run_estimator
from app.vislam.config import Ece276aDatasetConfig, VislamExperimentConfig
from app.vislam.data.sequence import VISequence
from app.vislam.data.simulator import simulate
from app.vislam.pipeline import load_ece276a_sequence
from app.vislam.smoothers import ViBatch, graph_stereo_row, stereo_sigma_px
from factors.gtsam_adapters import pose3
from factors.stereo import three_number_measurement

# Gaussian sigma from the median absolute deviation: 1 / Phi^-1(3/4)
MAD_TO_SIGMA = 1.482602218505602
# accepted stereo observations: whitened squared 3-vector norm below chi2_3 at this probability (1 % of Gaussian
# observations are rejected, and the truncation is corrected for; 0.999 lets more of a heavy tail in)
GATE_PROBABILITY = 0.99
STEREO_DOF = 3
# Hutchinson probes of the redundancy trace: relative error < sqrt(2 / (probes * trace)), < 1 % for traces > 400
HUTCHINSON_PROBES = 64
# re-solve until the pixel sigma changes by less than this fraction (the estimate's own sampling error on the
# 2019 drives, ~1800-4000 observations, is 1-2 %)
OUTER_RELATIVE_TOL = 0.02
OUTER_MAX_SOLVES = 12
# the gate/sigma fixed point with the solve fixed: stop at this relative change
INNER_RELATIVE_TOL = 1e-6
INNER_MAX_ITERATIONS = 100
# whiteness check: the lag-1 autocorrelation of the accepted stereo residuals of one landmark in consecutive frames.
# White rows give ~0 (slightly negative from the landmark fit: -0.03 to -0.08 on the simulator); above this the rows
# are not independent, and the Helmert sigma (every row counted as independent information) is not the sigma of
# the white-noise model the estimators assume
MAX_TRACK_AUTOCORRELATION = 0.3
# the poses of the batch result held fixed while its landmarks are re-solved (the result reports landmarks under
# their original ids only): sigma of the prior holding them [rad, m]
POSE_HOLD_SIGMA = 1e-7


# ---------------------------------------------------------------------------------------------------------------
# pure functions


def helmert_sigma(sigma: float, sum_rw2: float, redundancy: float, truncation: float = 1.0) -> float:
    """One variance-component step: ``sigma * sqrt(sum r_w^2 / (redundancy * truncation))`` (r_w whitened with
    ``sigma``; ``truncation`` = the mean of the accepted rows' chi2 per degree of freedom, 1 without a gate)."""
    if redundancy <= 0.0:
        raise ValueError(f"redundancy must be positive, got {redundancy}")
    return float(sigma * np.sqrt(sum_rw2 / (redundancy * truncation)))


def gate_chi2(probability: float, dof: int = STEREO_DOF) -> float:
    """The chi2 quantile of the acceptance gate."""
    return float(chi2.ppf(probability, dof))


def truncation_factor(gate: float, dof: int = STEREO_DOF) -> float:
    """E[X | X <= gate] / dof for X ~ chi2_dof: ``F_{dof+2}(gate) / F_dof(gate)``."""
    return float(chi2.cdf(gate, dof + 2) / chi2.cdf(gate, dof))


def gated_fixed_point(r2_px2: np.ndarray, rows_per_obs: int, redundancy_per_row: float, sigma0: float,
                      probability: float = GATE_PROBABILITY) -> tuple[float, np.ndarray]:
    """The pixel sigma with the residuals fixed: accepted = ``r2_px2 / sigma^2 <= chi2(probability)``,
    ``sigma^2 = sum_accepted r2 / (n_accepted * rows_per_obs * redundancy_per_row * truncation)``, iterated
    from ``sigma0``. ``r2_px2``: squared residual norm of each observation in px^2 (rows whitened to px: each
    row divided by its relative sigma). Returns the sigma and the accepted mask."""
    g = gate_chi2(probability, rows_per_obs)
    c = truncation_factor(g, rows_per_obs)
    s = float(sigma0)
    for _ in range(INNER_MAX_ITERATIONS):
        acc = r2_px2 <= g * s * s
        if not acc.any():
            raise ValueError(f"no observation within the gate at sigma {s} px")
        s_new = float(np.sqrt(r2_px2[acc].sum() / (acc.sum() * rows_per_obs * redundancy_per_row * c)))
        if abs(s_new - s) <= INNER_RELATIVE_TOL * s:
            s = s_new
            break
        s = s_new
    return s, r2_px2 <= g * s * s


def mad_sigma(sigma: float, r_w_rows: np.ndarray, rows: int, redundancy: float) -> float:
    """Robust check: ``sigma * 1.4826 * median(|r_w|) * sqrt(rows / redundancy)``."""
    return float(sigma * MAD_TO_SIGMA * np.median(np.abs(r_w_rows)) * np.sqrt(rows / redundancy))


def track_lag1_autocorrelation(landmark_ids: np.ndarray, frames: np.ndarray, residuals: np.ndarray) -> np.ndarray:
    """Per column of ``residuals`` (n, m): the correlation of the residuals of one landmark in frames k and k+1
    over every such pair (``landmark_ids``, ``frames``: (n,) of each row); NaN without pairs."""
    a, b = track_pairs(landmark_ids, frames, residuals)
    if len(a) < 2:
        return np.full(a.shape[1], np.nan)
    return np.array([np.corrcoef(a[:, c], b[:, c])[0, 1] for c in range(a.shape[1])])


def track_pairs(landmark_ids: np.ndarray, frames: np.ndarray, residuals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows of one landmark in frames k and k+1: (a, b), each (pairs, m), over every such pair."""
    lid, fr = np.asarray(landmark_ids), np.asarray(frames)
    r = np.asarray(residuals, dtype=float).reshape(len(lid), -1)
    o = np.lexsort((fr, lid))
    lid, fr, r = lid[o], fr[o], r[o]
    pair = (lid[1:] == lid[:-1]) & (fr[1:] == fr[:-1] + 1)
    return r[:-1][pair], r[1:][pair]


def pooled_lag1_autocorrelation(landmark_ids: np.ndarray, frames: np.ndarray, residuals: np.ndarray) -> float:
    """One lag-1 autocorrelation along tracks over every column of ``residuals`` (n, m) (whitened rows on one
    scale): the correlation of the stacked (k, k+1) pairs of all columns; NaN with fewer than 2 pairs."""
    a, b = track_pairs(landmark_ids, frames, residuals)
    if len(a) < 2:
        return float("nan")
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


def ar1_information_factor(rho: float) -> float:
    """``sqrt((1 + rho) / (1 - rho))`` with rho clipped to [0, 1): the sigma inflation at which n white rows
    carry the information about a constant of n AR(1) rows of lag-1 autocorrelation rho."""
    if np.isnan(rho):
        return float("nan")  # no pairs: no correlation measured
    if not rho < 1.0:
        raise ValueError(f"lag-1 autocorrelation must be < 1, got {rho}")
    r = max(float(rho), 0.0)
    return float(np.sqrt((1.0 + r) / (1.0 - r)))


def effective_sigma_px(sigma_hat_px: float, rho: float) -> float:
    """The white-noise sigma of AR(1) rows: ``sigma_hat_px * sqrt((1 + rho) / (1 - rho))`` (rho clipped at 0)."""
    return float(sigma_hat_px * ar1_information_factor(rho))


def group_redundancies(J: sp.csr_matrix, groups: dict[str, np.ndarray], rng: np.random.Generator,
                       probes: int = HUTCHINSON_PROBES) -> dict[str, float]:
    """Each group's redundancy ``rows_g - trace(J_g N^-1 J_g^T)``, ``N = J^T J`` (J whitened, every row of the
    adjustment), the trace by Hutchinson's estimator with ``probes`` Rademacher vectors. ``groups``: name ->
    row indices of J."""
    J = sp.csr_matrix(J)
    N = (J.T @ J).tocsc()
    lu = spla.splu(N, permc_spec="COLAMD")
    out = {}
    for name, idx in groups.items():
        Jg = J[idx]
        Z = rng.choice([-1.0, 1.0], size=(len(idx), probes))
        Y = lu.solve(np.asarray(Jg.T @ Z))
        tr = float(np.mean(np.einsum("ip,ip->p", Z, np.asarray(Jg @ Y))))
        out[name] = len(idx) - tr
    return out


# ---------------------------------------------------------------------------------------------------------------
# residuals of a solved graph


@dataclass
class SolveResiduals:
    """Whitened residuals of one batch optimum (at the sigmas it was solved with)."""

    sigma_px: float
    stereo_rw: np.ndarray          # (n_obs, 3) whitened stereo rows of every usable factor
    stereo_rel_sigma: np.ndarray   # (3,) the rows' sigma / sigma_px (the 'mean' row model: 1/sqrt(2) on v)
    stereo_frame: np.ndarray       # (n_obs,) frame index k of each factor (key X(k))
    stereo_landmark: np.ndarray    # (n_obs,) landmark index j of each factor (key L(j))
    accepted: np.ndarray           # (n_obs,) bool, the gate at the estimate
    motion_rw: np.ndarray          # (n_steps, 6) whitened motion rows, GTSAM order [w; v]
    redundancy: dict[str, float] = field(default_factory=dict)


def _column_offsets(values: gtsam.Values) -> tuple[dict[int, int], int]:
    off, n = {}, 0
    for key in gtsam.KeyVector(values.keys()):
        off[int(key)] = n
        n += _key_dim(int(key))
    return off, n


def _key_dim(key: int) -> int:
    """Tangent dimension of a velocity-graph key: Pose3 X(k) 6, Point3 L(j) 3."""
    return 6 if gtsam.Symbol(key).chr() == ord("x") else 3


def _append_rows(rows, cols, data, b_list, jf: gtsam.JacobianFactor, off: dict[int, int], row0: int) -> int:
    A, b = jf.jacobian()
    keys = [int(k) for k in jf.keys()]
    colmap = np.concatenate([np.arange(off[k], off[k] + _key_dim(k)) for k in keys])
    r, cc = np.nonzero(A)
    rows.append(r + row0)
    cols.append(colmap[cc])
    data.append(A[r, cc])
    b_list.append(b)
    return row0 + A.shape[0]


def graph_residuals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, sigma_px: float,
                    stereo_sigmas_px: np.ndarray, probability: float, rng: np.random.Generator) -> SolveResiduals:
    """The whitened residuals of ``graph`` at ``values`` (its optimum) and the redundancy of each group, the
    stereo factors re-whitened with the Gaussian sigmas ``stereo_sigmas_px`` (no robust weight) and gated at
    the gate/sigma fixed point."""
    stereo, motion, other = [], [], []
    for i in range(graph.size()):
        f = graph.at(i)
        if isinstance(f, gtsam.GenericStereoFactor3D):
            stereo.append(f)
        elif _is_motion_factor(f):
            motion.append(f)
        else:
            other.append(f)
    base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(stereo_sigmas_px, dtype=float))
    rel = np.asarray(stereo_sigmas_px, dtype=float) / sigma_px
    plain = [f.cloneWithNewNoiseModel(base) for f in stereo]
    rw = np.array([base.whiten(f.unwhitenedError(values)) for f in plain]).reshape(-1, 3)
    motion_rw = np.array([f.noiseModel().whiten(f.unwhitenedError(values)) for f in motion]).reshape(-1, 6)
    # the gate with the redundancy per row of a first pass (every observation within the gate at sigma_px)
    r2_px2 = (rw**2).sum(axis=1) * sigma_px**2
    _, acc0 = gated_fixed_point(r2_px2, STEREO_DOF, 1.0, sigma_px, probability)
    red = _redundancies(values, [plain[i] for i in np.flatnonzero(acc0)], motion, other, rng)
    per_row = red["stereo"] / (STEREO_DOF * acc0.sum())
    _, acc = gated_fixed_point(r2_px2, STEREO_DOF, per_row, sigma_px, probability)
    if not np.array_equal(acc, acc0):
        red = _redundancies(values, [plain[i] for i in np.flatnonzero(acc)], motion, other, rng)
    keys = np.array([[gtsam.Symbol(int(k)).index() for k in f.keys()] for f in stereo], dtype=np.int64).reshape(-1, 2)
    return SolveResiduals(sigma_px, rw, rel, keys[:, 0], keys[:, 1], acc, motion_rw, red)


def _is_motion_factor(f) -> bool:
    """A velocity-input motion factor: BetweenFactorPose3 X(k-1) -> X(k), or (with the gyro bias model,
    ``noise.gyro_bias_prior_sigma_radps``) the 6-row CustomFactor on X(k-1), X(k) and the bias G(.)
    (:func:`app.vislam.smoothers.biased_motion_factor`); its rows are [w; v] in both."""
    if isinstance(f, gtsam.BetweenFactorPose3):
        return True
    if not isinstance(f, gtsam.CustomFactor) or f.dim() != 6:
        return False
    chars = [chr(gtsam.Symbol(int(k)).chr()) for k in f.keys()]
    return chars == ["x", "x", "g"]


def _redundancies(values, stereo, motion, other, rng) -> dict[str, float]:
    off, ncol = _column_offsets(values)
    rows, cols, data, bs = [], [], [], []
    r0 = 0
    groups: dict[str, list[np.ndarray]] = {"stereo": [], "motion_w": [], "motion_v": []}
    for f in stereo:
        start = r0
        r0 = _append_rows(rows, cols, data, bs, f.linearize(values), off, r0)
        groups["stereo"].append(np.arange(start, r0))
    for f in motion:
        start = r0
        r0 = _append_rows(rows, cols, data, bs, f.linearize(values), off, r0)
        groups["motion_w"].append(np.arange(start, start + 3))
        groups["motion_v"].append(np.arange(start + 3, start + 6))
    for f in other:
        r0 = _append_rows(rows, cols, data, bs, f.linearize(values), off, r0)
    J = sp.csr_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=(r0, ncol))
    idx = {k: np.concatenate(v) for k, v in groups.items() if v}
    return group_redundancies(J, idx, rng)


# ---------------------------------------------------------------------------------------------------------------
# the solves on a config


@dataclass
class NoiseEstimate:
    """The estimate and its history: one entry per solve (sigma_px solved with -> Helmert estimate)."""

    sigma_px: float
    sigma_px_mad: float
    motion_sigma_v_mps: float
    motion_sigma_w_radps: float
    track_autocorrelation: tuple[float, float, float] = (float("nan"),) * 3
    # pooled over the three rows, at the last solve (the fixed point); sigma_eff from it and sigma_px
    track_autocorrelation_pooled: float = float("nan")
    effective_sigma_px: float = float("nan")
    history: list[dict] = field(default_factory=list)

    @property
    def white(self) -> bool:
        """The accepted stereo residuals pass the whiteness check (every row's lag-1 autocorrelation along
        tracks <= MAX_TRACK_AUTOCORRELATION): the estimate is a white-noise sigma."""
        return bool(np.all(np.asarray(self.track_autocorrelation) <= MAX_TRACK_AUTOCORRELATION))

    def summary(self) -> dict:
        return {"sigma_px": self.sigma_px, "sigma_px_mad": self.sigma_px_mad, "white": self.white,
                "track_autocorrelation": list(self.track_autocorrelation),
                "track_autocorrelation_pooled": self.track_autocorrelation_pooled,
                "effective_sigma_px": self.effective_sigma_px,
                "motion_sigma_v_mps": self.motion_sigma_v_mps, "motion_sigma_w_radps": self.motion_sigma_w_radps,
                "solves": self.history}


def load_measurements(cfg: VislamExperimentConfig, data_root: Path) -> VISequence:
    """The measurements of the config's dataset (stereo ECE 276A file or simulator); no ground truth is read
    (the simulator's is generated with the sequence and dropped here)."""
    d = cfg.dataset
    if isinstance(d, Ece276aDatasetConfig):
        return load_ece276a_sequence(d, data_root)
    if d.kind != "vi_sim":
        raise ConfigError(f"key 'dataset.kind': noise estimation needs a stereo dataset (ece276a, vi_sim), got {d.kind!r}")
    return simulate(d, cfg.seed, data_root)[0]


def solve_batch(cfg: VislamExperimentConfig, seq: VISequence, sigmas: dict[str, float]) -> tuple[ViBatch, gtsam.Values]:
    """The batch graph of the config with the noise ``sigmas`` (noise key -> value: sigma_px and the motion
    sigmas) solved; returns the estimator (its graph) and the optimum's values (poses of the result; landmarks
    re-solved with the poses held, which is the optimum's landmarks: the result keeps only one landmark per
    original id)."""
    n = cfg.noise.model_copy(update=sigmas)
    g = cfg.gtsam.model_copy(update={"compute_marginals": False, "sigma_px": None})
    est = ViBatch("batch", n, g, cfg.max_features_per_frame, False, cfg.tracks)
    res = run_estimator(est, seq)
    values = gtsam.Values(est.values)
    for k, T in enumerate(res.poses):
        values.update(gtsam.symbol("x", k), pose3(T))
    held = gtsam.NonlinearFactorGraph(est.graph)
    hold = gtsam.noiseModel.Isotropic.Sigma(6, POSE_HOLD_SIGMA)
    for k, T in enumerate(res.poses):
        held.add(gtsam.PriorFactorPose3(gtsam.symbol("x", k), pose3(T), hold))
    values = gtsam.LevenbergMarquardtOptimizer(held, values, gtsam.LevenbergMarquardtParams()).optimize()
    return est, values


MOTION_KEYS = ("motion_sigma_v_mps", "motion_sigma_w_radps")


def estimate_noise(cfg: VislamExperimentConfig, seq: VISequence, probability: float = GATE_PROBABILITY,
                   max_solves: int = OUTER_MAX_SOLVES, joint: bool = False, sigma_px_start: float | None = None,
                   log=None) -> NoiseEstimate:
    """The variance-component fixed point, starting from the config's noise (``sigma_px_start`` instead of
    ``noise.sigma_px`` if given; the graphs' sigma is ``gtsam.sigma_px`` if that is set). ``joint=False``: the
    pixel sigma alone is iterated, the config's motion sigmas kept in every solve (their Helmert estimates at
    the last solve are reported); ``joint=True``: all three components are updated after every solve (Helmert's
    iteration), until each changes by less than ``OUTER_RELATIVE_TOL``."""
    if cfg.noise.nonholonomic_sigma_mps is not None:
        # the batch here uses the measured velocity with motion_sigma_v_mps on every axis; with the NHC the
        # estimators use fused per-axis sigmas, so a Helmert figure for motion_sigma_v_mps would be a scale on
        # those, reported under the wrong name
        raise ConfigError("key 'noise.nonholonomic_sigma_mps': noise estimation models the measured velocity "
                          "with motion_sigma_v_mps on every axis; set the key to null to estimate the noise")
    if cfg.gtsam.track_error_model != "white":
        # the residual walk reads the graph's GenericStereoFactor3D rows; the prewhitened AR(1) factors are
        # CustomFactors on two poses it would not see
        raise ConfigError(f"key 'gtsam.track_error_model': noise estimation reads white stereo factors; "
                          f"{cfg.gtsam.track_error_model!r} graphs are not supported (set it to 'white')")
    sigmas = {"sigma_px": stereo_sigma_px(cfg.noise, cfg.gtsam) if sigma_px_start is None else float(sigma_px_start),
              "motion_sigma_v_mps": cfg.noise.motion_sigma_v_mps,
              "motion_sigma_w_radps": cfg.noise.motion_sigma_w_radps}
    history = []
    for _ in range(max_solves):
        sigma = sigmas["sigma_px"]
        est, values = solve_batch(cfg, seq, sigmas)
        rng = np.random.default_rng(cfg.seed)
        sig3 = three_number_measurement(np.zeros((1, 4)), sigma, graph_stereo_row(cfg.noise))[1]
        res = graph_residuals(est.graph, values, sigma, sig3, probability, rng)
        acc = res.accepted
        g = gate_chi2(probability)
        s_hat = helmert_sigma(sigma, float((res.stereo_rw[acc] ** 2).sum()), res.redundancy["stereo"],
                              truncation_factor(g))
        rows = res.stereo_rw.size
        red_all = res.redundancy["stereo"] / (STEREO_DOF * acc.sum()) * rows
        s_mad = mad_sigma(sigma, res.stereo_rw.ravel(), rows, red_all)
        rho_pooled = pooled_lag1_autocorrelation(res.stereo_landmark[acc], res.stereo_frame[acc],
                                                 res.stereo_rw[acc])
        mr = res.motion_rw
        sw = helmert_sigma(sigmas["motion_sigma_w_radps"], float((mr[:, :3] ** 2).sum()), res.redundancy["motion_w"])
        sv = helmert_sigma(sigmas["motion_sigma_v_mps"], float((mr[:, 3:] ** 2).sum()), res.redundancy["motion_v"])
        h = {"solved_sigma_px": sigma, "solved_motion_sigma_v_mps": sigmas["motion_sigma_v_mps"],
             "solved_motion_sigma_w_radps": sigmas["motion_sigma_w_radps"],
             "sigma_px_hat": s_hat, "sigma_px_mad": s_mad,
             "observations": int(len(acc)), "accepted": int(acc.sum()),
             "stereo_rows_accepted": int(STEREO_DOF * acc.sum()), "redundancy_stereo": res.redundancy["stereo"],
             "motion_rows_each": int(3 * len(mr)), "redundancy_motion_w": res.redundancy["motion_w"],
             "redundancy_motion_v": res.redundancy["motion_v"],
             "motion_sigma_w_radps_hat": sw, "motion_sigma_v_mps_hat": sv,
             "rms_whitened_stereo_accepted": float(np.sqrt((res.stereo_rw[acc] ** 2).mean())),
             **dict(zip(("track_autocorr_uL", "track_autocorr_uR", "track_autocorr_v"),
                        track_lag1_autocorrelation(res.stereo_landmark[acc], res.stereo_frame[acc],
                                                   res.stereo_rw[acc]).tolist())),
             "track_pairs": int(len(track_pairs(res.stereo_landmark[acc], res.stereo_frame[acc],
                                                res.stereo_rw[acc])[0])),
             "track_autocorr_pooled": rho_pooled, "effective_sigma_px": effective_sigma_px(s_hat, rho_pooled),
             "rms_whitened_motion_w": float(np.sqrt((mr[:, :3] ** 2).mean())),
             "rms_whitened_motion_v": float(np.sqrt((mr[:, 3:] ** 2).mean()))}
        history.append(h)
        if log is not None:
            log(h)
        new = {"sigma_px": s_hat, "motion_sigma_v_mps": sv, "motion_sigma_w_radps": sw}
        keys = ("sigma_px",) + (MOTION_KEYS if joint else ())
        done = all(abs(new[k] - sigmas[k]) <= OUTER_RELATIVE_TOL * sigmas[k] for k in keys)
        sigmas.update({k: new[k] for k in keys})
        if done:
            break
    last = history[-1]
    ac = (last["track_autocorr_uL"], last["track_autocorr_uR"], last["track_autocorr_v"])
    return NoiseEstimate(last["sigma_px_hat"], last["sigma_px_mad"], last["motion_sigma_v_mps_hat"],
                         last["motion_sigma_w_radps_hat"], ac, last["track_autocorr_pooled"],
                         last["effective_sigma_px"], history)


def format_estimate(est: NoiseEstimate) -> list[str]:
    """The estimate as printed lines: the sigmas, the effective sigma and its rho, the whiteness check."""
    ac = " / ".join(f"{v:.3f}" for v in est.track_autocorrelation)
    lines = [f"sigma_px_hat={est.sigma_px:.4f} sigma_px_mad={est.sigma_px_mad:.4f} "
             f"motion_sigma_v_mps_hat={est.motion_sigma_v_mps:.4g} motion_sigma_w_radps_hat={est.motion_sigma_w_radps:.4g}",
             f"effective_sigma_px={est.effective_sigma_px:.4f} (sigma_px_hat * sqrt((1 + rho) / (1 - rho)), pooled "
             f"lag-1 autocorrelation along tracks rho={est.track_autocorrelation_pooled:.4f} at the last solve, "
             f"solved at {est.history[-1]['solved_sigma_px']:.4f} px)"]
    if est.white:
        lines.append(f"residuals white: yes (lag-1 autocorrelation along tracks uL / uR / v {ac} <= "
                     f"{MAX_TRACK_AUTOCORRELATION})")
    else:
        lines.append(f"residuals white: NO (lag-1 autocorrelation along tracks uL / uR / v {ac} > "
                     f"{MAX_TRACK_AUTOCORRELATION}): the rows are not independent; the white estimate is not the sigma "
                     "of a white-noise model (effective_sigma_px is)")
    return lines

