"""The vislam run report (both pipelines: EuRoC monocular VIO and the stereo simulator): one headline table with a
row per estimator comparing filter and smoothers (ATE SE(3)- and yaw-aligned, RPE, NEES, ms per frame, final
bias errors in sigma), the figures it lists (trajectory top view + altitude, NEES with its chi-square band, IMU
biases against the ground truth, per-frame step times), and "–" where an estimator has no such number."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.patches import Polygon, Rectangle

from app.core.consistency import nees_band
from app.core.run_folder import RunFolder
from app.experiment import load_config
from app.vislam.pipeline import VislamPipeline
from conftest import data_root_path, require_data

ROOT = Path(__file__).resolve().parents[1]
EUROC = (ROOT / "configs" / "vio_euroc_v1_01.yaml",
         ["dataset.max_frames=40", "dataset.still_s=1.5", "estimators=[imu_only,msckf,vio_isam2]"])
# fixed_lag has no pose marginals (docs/vislam.md): its NEES must show as "–"
STEREO = (ROOT / "configs" / "vislam_sim_short.yaml",
          ["dataset.duration_s=2.0", "estimators=[dead_reckoning,ekf_vislam,isam2,fixed_lag]"])
HEADLINE_DIGITS_REL = 5e-4  # the headline prints 4 significant digits: rounding of the stored value
LEGEND_DIGITS_REL = 5e-3  # the NEES legend prints 3 significant digits
DOF = 6
BLOCK_DOF = 3  # the position and attitude blocks of the EuRoC pose NEES


class _KeepFigures(RunFolder):
    """A run folder that also keeps each Figure it saves (by plot name), for the checks of what they draw."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.figures: dict[str, object] = {}

    def add_plot(self, fig_or_path, name: str, caption: str) -> Path:
        self.figures[name] = fig_or_path
        return super().add_plot(fig_or_path, name, caption)


def _run(path: Path, config: Path, sets: list[str], data_root: Path) -> tuple[dict, _KeepFigures]:
    folder = _KeepFigures(path)
    VislamPipeline(load_config(config, sets), data_root, folder).run()
    return json.loads((path / "metrics.json").read_text()), folder


@pytest.fixture(scope="module")
def euroc_run(tmp_path_factory):
    require_data(data_root_path() / "euroc_mav/V1_01_easy/groundtruth_20hz.csv", "EuRoC V1_01 ground truth")
    return _run(tmp_path_factory.mktemp("euroc") / "run", *EUROC, data_root_path())


@pytest.fixture(scope="module")
def stereo_run(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("stereo") / "run", *STEREO, ROOT)


def _headline(md: str) -> tuple[list[str], dict[str, list[str]]]:
    """(column headers, estimator -> cells) of the first table of report.md (the headline)."""
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    rows = [[c.strip().strip("*") for c in ln.strip().strip("|").split(" | ")] for ln in lines]
    header, body = rows[0], rows[2:]
    end = next((i for i, r in enumerate(body) if len(r) != len(header)), len(body))
    return header, {r[0]: r for r in body[:end]}


def _cell(header: list[str], row: list[str], starts: str) -> str:
    return row[next(i for i, h in enumerate(header) if h.startswith(starts))]


def _band_spans(ax) -> list[tuple[float, float]]:
    """y extents of the horizontal spans (axhspan) on an axes."""
    spans = []
    for p in ax.patches:
        if isinstance(p, Rectangle):
            y0, h = p.get_y(), p.get_height()
            spans.append((y0, y0 + h))
        elif isinstance(p, Polygon):
            y = p.get_xy()[:, 1]
            spans.append((float(y.min()), float(y.max())))
    return spans


def _assert_number_matches(cell: str, value: float) -> None:
    assert cell != "–", value
    assert math.isclose(float(cell), value, rel_tol=HEADLINE_DIGITS_REL), (cell, value)


@pytest.mark.parametrize("run", ["euroc_run", "stereo_run"])
def test_one_headline_row_per_estimator_with_the_comparison_columns(run, request):
    metrics, folder = request.getfixturevalue(run)
    header, rows = _headline((folder.path / "report.md").read_text())
    est = metrics["estimators"]
    assert list(rows) == list(est)
    for col in ("ATE RMSE [m]", "ATE RMSE, yaw-aligned [m]", "RPE trans.", "NEES mean", "step median", "step p95"):
        assert any(h.startswith(col) for h in header), col
    for name, e in est.items():
        # the table shows the metrics.json numbers, not numbers of its own
        _assert_number_matches(_cell(header, rows[name], "ATE RMSE [m]"), e["ate_rmse_m"])
        _assert_number_matches(_cell(header, rows[name], "ATE RMSE, yaw-aligned"), e["ate_yaw_aligned_rmse_m"])
        _assert_number_matches(_cell(header, rows[name], "step p95"), e["step_ms"]["p95"])
        if e["nees_mean"] is None:
            assert _cell(header, rows[name], "NEES mean") == "–", name
        else:
            _assert_number_matches(_cell(header, rows[name], "NEES mean"), e["nees_mean"])
        assert e["frame_period_ms"] > 0 and e["step_p95_over_period"] == pytest.approx(
            e["step_ms"]["p95"] / e["frame_period_ms"])


def test_euroc_headline_has_the_bias_errors_in_sigma_and_dashes_where_none(euroc_run):
    metrics, folder = euroc_run
    header, rows = _headline((folder.path / "report.md").read_text())
    est = metrics["estimators"]
    for part in ("accel", "gyro"):
        col = f"final {part} bias error"
        for name in ("msckf", "vio_isam2"):
            worst = max(est[name][f"{part}_bias_error_sigmas"])
            _assert_number_matches(_cell(header, rows[name], col), worst)
        # imu_only keeps the static-start bias with no sigma, and has no pose covariance: no number to show
        assert _cell(header, rows["imu_only"], col) == "–"
    assert est["imu_only"]["nees_mean"] is None and _cell(header, rows["imu_only"], "NEES mean") == "–"
    assert "nees_position_mean" not in est["imu_only"]
    assert _cell(header, rows["imu_only"], "NEES in χ² band") == "–"


def test_euroc_headline_has_the_nees_blocks_with_their_band(euroc_run):
    """The position and attitude blocks of the pose NEES (nees_position_mean / nees_attitude_mean, 3 dof) are
    headline columns with the block's chi-square band in the header; imu_only (no covariance) shows "–"."""
    metrics, folder = euroc_run
    header, rows = _headline((folder.path / "report.md").read_text())
    est = metrics["estimators"]
    lo, hi = nees_band(BLOCK_DOF, 1)
    for block in ("position", "attitude"):
        col = next(h for h in header if h.startswith(f"NEES {block} mean"))
        assert f"expected {BLOCK_DOF} (dof)" in col and f"95 % band {lo:.3g}–{hi:.3g}" in col, col
        for name in ("msckf", "vio_isam2"):
            assert est[name]["nees_block_dof"] == BLOCK_DOF
            _assert_number_matches(_cell(header, rows[name], f"NEES {block} mean"), est[name][f"nees_{block}_mean"])
        assert _cell(header, rows["imu_only"], f"NEES {block} mean") == "–"


def test_stereo_fixed_lag_without_marginals_shows_a_dash(stereo_run):
    metrics, folder = stereo_run
    header, rows = _headline((folder.path / "report.md").read_text())
    assert metrics["estimators"]["fixed_lag"]["nees_mean"] is None
    assert _cell(header, rows["fixed_lag"], "NEES mean") == "–"
    assert _cell(header, rows["isam2"], "NEES mean") != "–"


@pytest.mark.parametrize("run, names", [
    ("euroc_run", {"vio_trajectories", "vio_nees", "vio_nees_position", "vio_nees_attitude", "vio_bias_time",
                   "vio_biases", "vio_step_times"}),
    ("stereo_run", {"trajectories_altitude", "trajectories_superimposed", "nees", "step_times"})])
def test_the_figures_exist_and_are_embedded(run, names, request):
    metrics, folder = request.getfixturevalue(run)
    listed = {Path(p["file"]).stem for p in metrics["plots"]}
    assert names <= listed
    for p in metrics["plots"]:
        assert (folder.path / p["file"]).stat().st_size > 0, p
    html = (folder.path / "report.html").read_text()
    assert html.count('src="data:image/png;base64,') == sum(p["file"].endswith(".png") for p in metrics["plots"])


@pytest.mark.parametrize("run, plot, dof", [("euroc_run", "vio_nees", DOF), ("stereo_run", "nees", DOF),
                                            ("euroc_run", "vio_nees_position", BLOCK_DOF),
                                            ("euroc_run", "vio_nees_attitude", BLOCK_DOF)])
def test_nees_figure_draws_the_chi2_band_and_only_estimators_with_covariances(run, plot, dof, request):
    metrics, folder = request.getfixturevalue(run)
    ax = folder.figures[plot].axes[0]
    lo, hi = nees_band(dof, 1)
    assert any(np.allclose(s, (lo, hi)) for s in _band_spans(ax)), _band_spans(ax)
    drawn = {t.get_text().split(" (")[0] for t in ax.get_legend().get_texts()}
    with_nees = {n for n, e in metrics["estimators"].items() if e["nees_mean"] is not None}
    without = set(metrics["estimators"]) - with_nees
    assert with_nees <= drawn and not (without & drawn)


def test_euroc_altitude_and_bias_figures_draw_the_ground_truth(euroc_run):
    metrics, folder = euroc_run
    traj = folder.figures["vio_trajectories"]
    ax_z = traj.axes[1]
    assert ax_z.get_ylabel() == "z [m]"
    labels = [ln.get_label() for ln in ax_z.get_lines()]
    assert labels[0] == "ground truth" and set(metrics["estimators"]) <= set(labels)
    bias = folder.figures["vio_bias_time"]
    assert len(bias.axes) == 6
    gt_accel_x = next(ln for ln in bias.axes[0].get_lines() if ln.get_label() == "ground truth")
    # the ground-truth line ends at the bias the evaluation compares with
    assert gt_accel_x.get_ydata()[-1] == pytest.approx(metrics["estimators"]["msckf"]["gt_accel_bias_mps2"][0])


def test_bias_figure_draws_a_history_band_and_single_values_with_their_bars():
    """A recorded bias history is a line inside a ±2 σ band; a final value alone a marker with ±2 σ bars."""
    from matplotlib.collections import PolyCollection

    from app.core.figures import imu_bias_figure

    t = np.linspace(0.0, 10.0, 11)
    hist = np.c_[0.01 * t, -0.02 * t, 0.03 + 0 * t]
    sig = np.full((11, 3), 0.005)
    fig = imu_bias_figure({"accel": (t, hist)}, {
        "history": {"accel": (t, hist + 0.001, sig)},
        "final": {"accel": (np.array([10.0]), hist[-1:] - 0.002, sig[-1:] * 2)}}, "t", sigmas=2.0)
    ax = fig.axes[1]  # accel y
    band = next(c for c in ax.collections if isinstance(c, PolyCollection))
    y = band.get_paths()[0].vertices[:, 1]
    np.testing.assert_allclose([y.min(), y.max()], [hist[-1, 1] + 0.001 - 0.01, 0.001 + 0.01], atol=1e-12)
    # the final value's marker and its two caps (single points, no legend label)
    points = sorted(float(ln.get_ydata()[0]) for ln in ax.get_lines()
                    if ln.get_label().startswith("_") and len(ln.get_ydata()) == 1)
    final = hist[-1, 1] - 0.002
    np.testing.assert_allclose(points, [final - 0.02, final, final + 0.02], atol=1e-12)


def test_step_time_figure_names_median_and_p95():
    from app.core.figures import step_time_figure

    rng = np.random.default_rng(0)
    step_s = rng.uniform(1e-3, 5e-2, 200)
    ax = step_time_figure({"msckf": step_s}, "frame", "t", budget_ms=50.0).axes[0]
    med, p95 = np.percentile(1e3 * step_s, [50, 95])
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == [f"msckf (median {med:.3g}, p95 {p95:.3g} ms)", "real time: 50 ms per frame"]
    assert ax.get_yscale() == "log"


def test_euroc_nees_block_figures_show_the_metrics_json_means(euroc_run):
    """Each block figure's legend carries the mean of the block's curve: the metrics.json nees_<block>_mean."""
    metrics, folder = euroc_run
    for block in ("position", "attitude"):
        texts = [t.get_text() for t in folder.figures[f"vio_nees_{block}"].axes[0].get_legend().get_texts()]
        for name in ("msckf", "vio_isam2"):
            label = next(t for t in texts if t.startswith(name + " ("))
            mean = float(label.split("mean ")[1].split(",")[0])
            assert math.isclose(mean, metrics["estimators"][name][f"nees_{block}_mean"], rel_tol=LEGEND_DIGITS_REL)
