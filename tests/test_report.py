"""The report engine on hand-made run folders: headline table (columns, units, best marks, NEES expectation),
shortened values, autoescaping, video embedding, comparisons split by dataset with the config differences.

No estimator runs here: each test writes the metrics.json / config.yaml a run would have written, so the
expected table cells are known exactly. The rendered pages in a real browser: tests/test_report_browser.py.
"""
from __future__ import annotations

import base64
import json
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import yaml

from app.core import report
from app.core.consistency import nees_band
from app.core.report import (HeadlineRow, config_differences, estimator_type, headline_table, nees_expectation,
                             render_comparison, render_run_report, shorten)


class _Tables(HTMLParser):
    """Tables of a page: {"css": class, "rows": [[(text, class, title), ...], ...]} (header row first)."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: list[dict] = []
        self._cell: list | None = None
        self.videos: list[dict] = []

    def handle_starttag(self, tag: str, attrs: list) -> None:
        a = dict(attrs)
        if tag == "table":
            self.tables.append({"css": a.get("class", ""), "rows": []})
        elif tag == "tr" and self.tables:
            self.tables[-1]["rows"].append([])
        elif tag in ("td", "th") and self.tables:
            self._cell = ["", a.get("class", ""), a.get("title")]
        elif tag == "video":
            self.videos.append(a)

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._cell is not None:
            self.tables[-1]["rows"][-1].append(tuple(self._cell))
            self._cell = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell[0] += data


def _parse(path: Path) -> _Tables:
    p = _Tables()
    p.feed(path.read_text())
    return p


def _entry(**values: object) -> dict:
    base = {"kind": "ekf", "runtime_s": 1.0, "finish_s": 0.0, "step_unit": "step",
            "step_ms": {"median": 1.0, "p95": 2.0, "max": 3.0}}
    base.update(values)
    return base


def _run_folder(path: Path, metrics: dict, config: dict | None = None) -> Path:
    path.mkdir(parents=True)
    (path / "metrics.json").write_text(json.dumps(metrics))
    if config is not None:
        (path / "config.yaml").write_text(yaml.safe_dump(config))
    return path


def _column(table: dict, header_start: str) -> list[tuple[str, str, str | None]]:
    header = [c[0] for c in table["rows"][0]]
    idx = next(i for i, h in enumerate(header) if h.startswith(header_start))
    return [row[idx] for row in table["rows"][1:]]


PLANAR_DS = {"name": "planar_sim", "kind": "planar_sim", "seed": 0, "monte_carlo_runs": 5, "seeds": [0, 1, 2, 3, 4]}


def _planar_metrics() -> dict:
    band = list(nees_band(3, 5))
    return {"experiment": "demo", "family": "planar", "dataset": PLANAR_DS, "notes": ["a note"], "plots": [],
            "estimators": {
                "ekf": _entry(ate_rmse_m=0.30, nees_mean=3.6, nees_band_95=band, nees_fraction_in_band=0.9,
                              step_ms={"median": 0.5, "p95": 4.0, "max": 9.0}, final_landmarks={"1": [1.0, 2.0]}),
                "gtsam_batch": _entry(kind="gtsam_batch", ate_rmse_m=0.20, nees_mean=2.0, nees_band_95=band,
                                      nees_fraction_in_band=0.95, iteration_ms={"median": 7.0, "p95": 8.0, "max": 9.0},
                                      finish_s=0.4, final_landmarks={"1": [1.1, 2.1]}),
                "gtsam_isam2": _entry(kind="gtsam_isam2", ate_rmse_m=0.25, nees_mean=None, nees_band_95=band,
                                      step_ms={"median": 0.3, "p95": 5.0, "max": 6.0}, finish_s=0.1),
            }}


def test_headline_columns_units_and_best_marks(tmp_path: Path) -> None:
    run = _run_folder(tmp_path / "run", _planar_metrics())
    render_run_report(run, _planar_metrics())
    page = _parse(run / "report.html")
    headline = page.tables[0]
    assert headline["css"] == "headline"  # the first table on the page
    header = [c[0] for c in headline["rows"][0]]
    # only the columns with a value, units in the headers, iteration time in its own column; the band is
    # chi2.ppf([0.025, 0.975], 5 runs * 3 dof) / 5 = [1.252, 5.498]
    assert header == ["estimator", "type", "ATE RMSE [m]", "NEES meanexpected 3 (dof)95 % band 1.25–5.5",
                      "NEES in χ² band [% of steps]", "step median [ms per step]", "step p95 [ms per step]",
                      "solver iteration median [ms]", "finish [s]", "runtime [s]"]
    assert [c[0] for c in _column(headline, "type")] == ["filter", "smoother", "smoother"]
    ate = _column(headline, "ATE")
    assert [c[0] for c in ate] == ["0.3", "0.2", "0.25"] and [("best" in c[1]) for c in ate] == [False, True, False]
    # NEES expected 3: 3.6 (ratio 1.2) is closer than 2.0 (ratio 1.5); the missing value is "–" and unmarked
    nees = _column(headline, "NEES mean")
    assert [c[0] for c in nees] == ["3.6", "2", "–"] and [("best" in c[1]) for c in nees] == [True, False, False]
    assert [c[0] for c in _column(headline, "NEES in")] == ["90", "95", "–"]
    step = _column(headline, "step median")
    assert [("best" in c[1]) for c in step] == [False, False, True]  # 0.3 ms lowest
    iteration = _column(headline, "solver iteration")
    assert [c[0] for c in iteration] == ["–", "7", "–"] and "best" not in iteration[1][1]  # one value: nothing to compare
    runtime = _column(headline, "runtime")
    assert all("best" in c[1] for c in runtime)  # a three-way tie marks all three
    md = (run / "report.md").read_text()
    assert "| ekf | filter | 0.3 | **3.6** |" in md


def test_headline_nees_block_columns_use_the_block_dof_and_band(tmp_path: Path) -> None:
    """The position / attitude blocks of a pose NEES (3 dof each) get their own headline columns, compared with
    the block dof (not the pose's 6) and labelled with the block band; an estimator without blocks shows "–"."""
    pose_band, block_band = list(nees_band(6, 1)), list(nees_band(3, 1))
    blocks = {"nees_dof": 6, "nees_band_95": pose_band, "nees_block_dof": 3, "nees_block_band_95": block_band}
    metrics = {"experiment": "vio", "family": "vislam", "dataset": {"name": "euroc"}, "plots": [],
               "estimators": {
                   # position 3.3 is nearer 3 (ratio 1.1) than 5.5 (1.83); nearer 6 it would be the other way
                   "msckf": _entry(kind="msckf", nees_mean=7.0, nees_position_mean=3.3, nees_attitude_mean=1.2,
                                   **blocks),
                   "vio_isam2": _entry(kind="gtsam_isam2", nees_mean=9.0, nees_position_mean=5.5,
                                       nees_attitude_mean=2.5, **blocks),
                   "imu_only": _entry(kind="imu_dead_reckoning", nees_mean=None),
               }}
    run = _run_folder(tmp_path / "run", metrics)
    render_run_report(run, metrics)
    headline = _parse(run / "report.html").tables[0]
    header = [c[0] for c in headline["rows"][0]]
    band = f"95 % band {block_band[0]:.3g}–{block_band[1]:.3g}"
    assert f"NEES position meanexpected 3 (dof){band}" in header, header
    assert f"NEES attitude meanexpected 3 (dof){band}" in header, header
    position, attitude = _column(headline, "NEES position mean"), _column(headline, "NEES attitude mean")
    assert [c[0] for c in position] == ["3.3", "5.5", "–"]
    assert [("best" in c[1]) for c in position] == [True, False, False]
    assert [c[0] for c in attitude] == ["1.2", "2.5", "–"] and [("best" in c[1]) for c in attitude] == [False, True, False]
    assert position[0][2].startswith("expected 3, 95 % band")  # the tooltip: the block's expectation


def test_headline_leaves_out_the_optional_columns_only_beyond_its_width() -> None:
    """With every headline column filled (more than HEADLINE_MAX_COLUMNS), the optional NEES block columns are
    left out and the caption names them; with one column fewer than the budget they are shown."""
    from app.core.report import HEADLINE_COLUMNS, HEADLINE_MAX_COLUMNS

    keys = [c.key for c in HEADLINE_COLUMNS if "." not in c.key]
    full = _entry(**{k: 0.5 for k in keys}, iteration_ms={"median": 1.0})
    table = headline_table([HeadlineRow(None, None, "ekf", full, {})], "d")
    labels = [c.text for c in table.header]
    optional = [c for c in HEADLINE_COLUMNS if c.optional]
    assert {c.key for c in optional} == {"nees_position_mean", "nees_attitude_mean"}
    assert len(labels) - 2 == HEADLINE_MAX_COLUMNS and not any(c.label in labels for c in optional), labels
    assert "Left out for width" in table.caption and all(c.key in table.caption for c in optional)
    fewer = {k: v for k, v in full.items() if k not in ("landmark_rmse_m", "ate_rmse_aligned_m", "finish_s")}
    table = headline_table([HeadlineRow(None, None, "ekf", fewer, {})], "d")
    labels = [c.text for c in table.header]
    assert all(c.label in labels for c in optional) and len(labels) - 2 <= HEADLINE_MAX_COLUMNS, labels
    assert "Left out" not in table.caption


def test_nees_expectation_from_dof_or_the_stored_band() -> None:
    ds = {"monte_carlo_runs": 4}
    assert nees_expectation({"nees_dof": 6}, ds) == (6, None)
    band = list(nees_band(3, 4))
    assert nees_expectation({"nees_band_95": band}, ds) == (3, band)
    # a band that belongs to no dof for this run count (here: 3 dof over 5 runs) gives no expectation
    other = list(nees_band(3, 5))
    assert nees_expectation({"nees_band_95": other}, ds) == (None, other)


@pytest.mark.parametrize(("kind", "expected"), [
    ("ekf", "filter"), ("ekf_vislam", "filter"), ("ekf_dead_reckoning", "odometry"), ("ekf_visual_mapping", "filter"),
    ("gtsam_batch", "smoother"), ("gtsam_fixed_lag_preint", "smoother"), ("pose_graph_gtsam_lm", "smoother"),
    ("direct_vo", "odometry"), ("open3d_rgbd_odometry", "odometry"), ("something_else", "other")])
def test_estimator_type(kind: str, expected: str) -> None:
    assert estimator_type(kind) == expected


def test_step_times_per_frame_and_per_step_are_not_ranked_together() -> None:
    rows = [HeadlineRow("a", None, "x", _entry(step_unit="frame", step_ms={"median": 1.0, "p95": 1.0}), {}),
            HeadlineRow("b", None, "y", _entry(step_unit="step", step_ms={"median": 2.0, "p95": 2.0}), {})]
    t = headline_table(rows, "mixed")
    labels = [h.text for h in t.header]
    assert "step median [ms per frame/step]" in labels
    col = labels.index("step median [ms per frame/step]")
    assert [r[col].css for r in t.rows] == ["num", "num"]


def test_long_values_are_shortened_with_the_full_text_on_hover(tmp_path: Path) -> None:
    long_path = "/very/long/folder/" + "x" * 80 + "/sensor_data.dat"
    m = _planar_metrics()
    m["dataset"] = {**PLANAR_DS, "sensor_file": long_path, "details": [{"where": "line 1541", "range_m": -0.035}] * 5}
    run = _run_folder(tmp_path / "run", m)
    render_run_report(run, m)
    cells = [c for t in _parse(run / "report.html").tables for row in t["rows"] for c in row]
    path_cell = next(c for c in cells if c[2] == long_path)
    assert path_cell[0].startswith("…") and path_cell[0].endswith("/sensor_data.dat")
    assert len(path_cell[0]) == report.VALUE_CHARS
    json_cell = next(c for c in cells if c[2] and c[2].startswith('[{"where"'))
    assert json_cell[0].endswith("…") and len(json_cell[0]) == report.VALUE_CHARS
    assert json.loads(json_cell[2]) == m["dataset"]["details"]
    assert long_path in (run / "report.md").read_text()  # Markdown has no hover: the full text
    assert shorten("short").title is None


def test_pages_are_autoescaped(tmp_path: Path) -> None:
    m = _planar_metrics()
    m["estimators"] = {"<script>alert(1)</script>": m["estimators"]["ekf"]}
    m["notes"] = ["<img src=x onerror=alert(2)>"]
    run = _run_folder(tmp_path / "run", m)
    render_run_report(run, m)
    html = (run / "report.html").read_text()
    assert "<script>alert(1)" not in html and "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert "<img src=x" not in html and "&lt;img src=x onerror=alert(2)&gt;" in html


def test_video_embedded_as_data_uri_or_linked_when_large(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    video = b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 4  # the bytes only travel, nothing decodes them here
    m = _planar_metrics()
    m["plots"] = [{"file": "plots/video_ekf.mp4", "caption": "ekf video", "kind": "link"}]
    run = _run_folder(tmp_path / "run", m)
    (run / "plots").mkdir()
    (run / "plots" / "video_ekf.mp4").write_bytes(video)
    render_run_report(run, m)
    (tag,) = _parse(run / "report.html").videos
    prefix = "data:video/mp4;base64,"
    assert tag["src"].startswith(prefix) and base64.b64decode(tag["src"][len(prefix):]) == video
    monkeypatch.setattr(report, "VIDEO_EMBED_MAX_BYTES", len(video) - 1)
    render_run_report(run, m)
    (tag,) = _parse(run / "report.html").videos
    assert tag["src"] == "plots/video_ekf.mp4"


def test_config_differences_dotted_keys() -> None:
    a = {"seed": 0, "noise": {"meas_var": [0.1, 0.1]}, "estimators": [{"name": "ekf", "kind": "ekf"},
                                                                          {"name": "gb", "kind": "gtsam_batch"}]}
    b = {"seed": 0, "noise": {"meas_var": [0.2, 0.1]}, "estimators": [{"name": "ekf", "kind": "ekf"}],
         "output": {"video": False}}
    diff = config_differences([a, b])
    assert list(diff) == ["noise.meas_var", "estimators[gb].kind", "output.video"]
    assert diff["noise.meas_var"] == [[0.1, 0.1], [0.2, 0.1]]
    assert diff["estimators[gb].kind"][0] == "gtsam_batch" and diff["estimators[gb].kind"][1] is report.ABSENT
    assert config_differences([a, a]) == {}


def _vp_metrics() -> dict:
    return {"experiment": "vp", "family": "planar", "dataset": {"name": "victoria_park", "kind": "victoria_park",
                                                                  "seeds": [0]},
            "estimators": {"ekf": _entry(landmark_rmse_m=None, final_landmarks={"1": [50.0, 60.0]})}, "plots": []}


def test_comparison_splits_datasets_and_lists_config_differences(tmp_path: Path) -> None:
    cfg = {"family": "planar", "seed": 0, "dataset": {"kind": "planar_sim"}, "noise": {"meas_var": [0.1, 0.1]}}
    sim_a = _run_folder(tmp_path / "sim_a", _planar_metrics(), cfg)
    sim_b = _run_folder(tmp_path / "sim_b", _planar_metrics(),
                        {**cfg, "output": {"video": False}})  # same data, another output setting
    vp = _run_folder(tmp_path / "vp", _vp_metrics(), {"family": "planar", "seed": 0, "dataset": {"kind": "victoria_park"}})
    out = tmp_path / "cmp"
    out.mkdir()
    _, html_path = render_comparison([sim_a, vp, sim_b], out)
    summary = json.loads((out / "metrics.json").read_text())
    assert [s["runs"] for s in summary["sections"]] == [["sim_a", "sim_b"], ["vp"]]
    assert "sim_a / ekf" in summary["estimators"] and "vp / ekf" in summary["estimators"]
    page = _parse(html_path)
    headlines = [t for t in page.tables if t["css"] == "headline"]
    assert len(headlines) == 2
    assert [c[0] for c in _column(headlines[0], "run")] == ["sim_a"] * 3 + ["sim_b"] * 3
    assert [c[0] for c in headlines[1]["rows"][0]][:2] == ["estimator", "type"]  # one run: no run column
    # landmark id 1 of the simulator and of Victoria Park are different landmarks: never in one table
    lm_tables = [t for t in page.tables if t["rows"][0][0][0] == "landmark"]
    assert [[c[0] for c in t["rows"][0][1:]] for t in lm_tables] == [["sim_a / ekf", "sim_a / gtsam_batch",
                                                                      "sim_b / ekf", "sim_b / gtsam_batch"],
                                                                     ["vp / ekf"]]
    diff = next(t for t in page.tables if t["rows"][0][0][0] == "config key")
    assert [r[0][0] for r in diff["rows"][1:]] == ["dataset.kind", "noise.meas_var", "output.video"]
    assert [c[0] for c in diff["rows"][1]] == ["dataset.kind", "planar_sim", "victoria_park", "planar_sim"]
    assert [c[0] for c in diff["rows"][3]] == ["output.video", "(absent)", "(absent)", "no"]


def test_comparison_separates_simulator_runs_on_different_data(tmp_path: Path) -> None:
    a, b = _planar_metrics(), _planar_metrics()
    b["dataset"] = {**PLANAR_DS, "true_meas_var": [0.04, 0.0016]}
    a["dataset"] = {**PLANAR_DS, "true_meas_var": [0.01, 0.0004]}
    runs = [_run_folder(tmp_path / "a", a), _run_folder(tmp_path / "b", b)]
    out = tmp_path / "cmp"
    out.mkdir()
    _, html_path = render_comparison(runs, out)
    sections = json.loads((out / "metrics.json").read_text())["sections"]
    assert [s["runs"] for s in sections] == [["a"], ["b"]]
    assert sections[0]["dataset"].endswith("data 1 of 2") and sections[1]["dataset"].endswith("data 2 of 2")
    assert "true_meas_var = [0.04, 0.0016]" in html_path.read_text()


def test_all_metrics_table_holds_every_numeric_metric(tmp_path: Path) -> None:
    m = _planar_metrics()
    m["estimators"]["ekf"]["graph_error"] = 123.456
    run = _run_folder(tmp_path / "run", m)
    render_run_report(run, m)
    tables = _parse(run / "report.html").tables
    all_metrics = next(t for t in tables if t["rows"][0][0][0] == "metric")
    rows = {r[0][0]: [c[0] for c in r[1:]] for r in all_metrics["rows"][1:]}
    assert rows["graph_error"] == ["123.5", "", ""]
    assert rows["iteration_ms.p95"] == ["", "8", ""]
    assert np.isclose(float(rows["nees_band_95"][0].strip("[").split(",")[0]), nees_band(3, 5)[0])


def test_comparison_joins_runs_on_one_render_cached_in_each_run_folder(tmp_path: Path) -> None:
    """A synthetic sequence rendered into each run's own cache: same data, different absolute paths."""
    runs = []
    for name in ("a", "b"):
        m = _planar_metrics()
        m["family"] = "rgbd"
        m["dataset"] = {"kind": "tum_rgbd", "name": "render_3c60", "frames": 11,
                        "path": str(tmp_path / f"{name}.incomplete-1" / "cache" / "render_3c60"),
                        "render": {"config_hash": "3c60", "timing": {"total_s": 0.5 if name == "a" else 0.7}}}
        runs.append(_run_folder(tmp_path / name, m))
    out = tmp_path / "cmp"
    out.mkdir()
    render_comparison(runs, out)
    assert [s["runs"] for s in json.loads((out / "metrics.json").read_text())["sections"]] == [["a", "b"]]


def _badges(html: str) -> list[tuple[str, str, str | None]]:
    """(css, text, title) of every badge span of a page."""
    import re

    out = []
    for m in re.finditer(r'<span class="badge ([a-z]+)"(?: title="([^"]*)")?>([^<]*)</span>', html):
        out.append((m.group(1), m.group(3), m.group(2)))
    return out


def test_failed_estimators_and_flags_are_badges_in_the_headline(tmp_path: Path) -> None:
    """A failed estimator shows FAILED (its error on hover), a <metric>_flag and each item of a flags list a
    warning badge beside the estimator's name in the headline table; Markdown has them in brackets."""
    m = _planar_metrics()
    m["estimators"]["gtsam_batch"] = {"kind": "gtsam_batch", "status": "failed",
                                      "error": "RuntimeError: Indeterminant linear system"}
    m["estimators"]["ekf"].update(ate_flag="tracking_lost", ate_flag_reason="estimated positions not finite",
                                  flags=["no_measurements_used", "gt_coverage_low"])
    run = _run_folder(tmp_path / "run", m)
    render_run_report(run, m)
    html = (run / "report.html").read_text()
    headline_html = html[html.index('<table class="headline"'):html.index("</table>", html.index('<table class="headline"'))]
    assert _badges(headline_html) == [
        ("warn", "ate: tracking_lost", "estimated positions not finite"),
        ("warn", "no_measurements_used", None), ("warn", "gt_coverage_low", None),
        ("bad", "FAILED", "RuntimeError: Indeterminant linear system")]
    headline = _parse(run / "report.html").tables[0]
    names = [c[0] for c in _column(headline, "estimator")]
    assert names[1].startswith("gtsam_batch") and "FAILED" in names[1]
    assert "Badges beside a name" in html
    md = (run / "report.md").read_text()
    assert "| gtsam_batch [FAILED] |" in md and "ekf [ate: tracking_lost] [no_measurements_used] [gt_coverage_low]" in md
    # an estimator without status / flags has none
    clean = _planar_metrics()
    render_run_report(run, clean)
    assert _badges((run / "report.html").read_text()) == []


def test_nees_figure_has_every_estimator_named_with_the_band() -> None:
    from app.core.figures import nees_figure

    x = np.arange(1, 51)
    curves = {"ekf": (x, np.full(50, 3.0)), "gtsam_batch": (x, np.full(50, 30.0)), "isam2": (x, np.full(50, 0.1))}
    fig = nees_figure(curves, 3, 5, "step", "t")
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    lo, hi = nees_band(3, 5)
    assert labels[0] == f"χ² 95% band, 5 run(s): [{lo:.2f}, {hi:.2f}]"
    # 3.0 inside [1.25, 5.50], 30 and 0.1 outside: the legend says which share of each curve is in the band
    assert labels[2:] == ["ekf (mean 3, 100% inside)", "gtsam_batch (mean 30, 0% inside)",
                          "isam2 (mean 0.1, 0% inside)"]
    assert ax.get_yscale() == "log" and ax.get_xlabel() == "step" and "NEES" in ax.get_ylabel()


def test_error_coloured_trajectories_share_one_colour_scale() -> None:
    from matplotlib.collections import LineCollection

    from app.core.figures import error_coloured_trajectories

    t = np.linspace(0, 1, 11)
    pos = np.column_stack([t, t ** 2])
    small, large = 0.1 * t, 2.0 * t  # per-pose errors [m]
    fig = error_coloured_trajectories([("a", pos, small), ("b", pos, large)], pos, "x [m]", "y [m]", "t")
    panels, colourbar = fig.axes[:2], fig.axes[-1]
    assert len(fig.axes) == 3  # two panels and the one colour bar
    lines = [c for ax in panels for c in ax.collections if isinstance(c, LineCollection)]
    assert len(lines) == 2
    for line, err in zip(lines, (small, large)):
        np.testing.assert_allclose(line.get_array(), 0.5 * (err[:-1] + err[1:]))  # segment = mean of its ends
        assert (line.norm.vmin, line.norm.vmax) == (0.0, 2.0)  # one scale: the largest error of all
    assert colourbar.get_ylabel() == "position error [m]"


@pytest.mark.parametrize("frames_png", [False, True])
def test_planar_video_embedded_and_png_frames_opt_in(tmp_path: Path, frames_png: bool) -> None:
    """The planar run's MP4 is embedded in report.html as a <video>; its frames are PNG files only with
    output.video_frames_png (default off), one per rendered frame."""
    from app.cli import main
    from app.planar.plots import video_frame_indices

    steps, stride = 12, 4
    args = ["run", str(Path(__file__).resolve().parent.parent / "configs" / "planar_sim.yaml"), "--out",
            str(tmp_path / "run"), "--set", f"dataset.num_steps={steps}", "--set", "monte_carlo.runs=1",
            "--set", "output.video=true", "--set", f"output.video_stride={stride}",
            "--set", "estimators=[{name: ekf, kind: ekf}]"]
    if frames_png:
        args += ["--set", "output.video_frames_png=true"]
    assert main(args) == 0
    run = tmp_path / "run"
    assert (run / "plots" / "video_ekf.mp4").stat().st_size > 0
    videos = _parse(run / "report.html").videos
    assert len(videos) == 1 and videos[0]["src"].startswith("data:video/mp4;base64,")
    frames = sorted((run / "plots").glob("frames_ekf/frame_*.png"))
    assert len(frames) == (len(video_frame_indices(steps + 1, stride, None)) if frames_png else 0)
    assert (run / "plots" / "frames_ekf").exists() == frames_png


# --- the filter-vs-smoother sentence under each headline ---------------------------------------------
def _rows(entries: dict[str, dict], run: str | None = None) -> list[HeadlineRow]:
    return [HeadlineRow(run, None, name, e, {}) for name, e in entries.items()]


def test_verdict_filter_lower_with_the_aligned_ate_and_odometry() -> None:
    rows = _rows({"ekf_vislam": _entry(kind="ekf_vislam", ate_rmse_m=3.0, ate_rmse_aligned_m=2.392),
                  "ekf_second": _entry(kind="ekf", ate_rmse_m=2.0, ate_rmse_aligned_m=2.5),
                  "isam2": _entry(kind="gtsam_isam2_preint", ate_rmse_m=5.0, ate_rmse_aligned_m=4.3056),
                  "gtsam_batch": _entry(kind="gtsam_batch", ate_rmse_m=6.0, ate_rmse_aligned_m=4.9),
                  "dead_reckoning": _entry(kind="dead_reckoning", ate_rmse_m=20.0, ate_rmse_aligned_m=15.756)})
    # 4.3056 / 2.392 = 1.8000; the aligned ATE decides although ekf_second has the lower unaligned one
    assert report.verdict_sentence(rows) == (
        "Filter vs smoother (ATE RMSE, SE(3)-aligned): best smoother isam2 4.306 m, best filter ekf_vislam 2.392 m; "
        "the smoother's error is 1.80x the filter's (the filter's is lower). Odometry: dead_reckoning 15.756 m.")


def test_verdict_smoother_lower_without_odometry() -> None:
    rows = _rows({"ekf": _entry(ate_rmse_m=0.5), "gtsam_batch": _entry(kind="gtsam_batch", ate_rmse_m=0.28)})
    assert report.verdict_sentence(rows) == (
        "Filter vs smoother (ATE RMSE): best smoother gtsam_batch 0.280 m, best filter ekf 0.500 m; "
        "the smoother's error is 0.56x the filter's (the smoother's is lower).")


@pytest.mark.parametrize("smoother_m, equal", [(1.004, True), (0.9951, True), (1.006, False), (0.994, False)])
def test_verdict_equal_within_the_tolerance(smoother_m: float, equal: bool) -> None:
    assert report.VERDICT_EQUAL_REL == 0.005
    rows = _rows({"ekf": _entry(ate_rmse_m=1.0), "isam2": _entry(kind="gtsam_isam2", ate_rmse_m=smoother_m)})
    text = report.verdict_sentence(rows)
    assert ("the two are within 0.5 % of each other" in text) == equal
    assert ("the smoother's error is" in text) == (not equal)
    if not equal:
        assert f"is {smoother_m:.2f}x the filter's" in text and ("1.01x" in text or "0.99x" in text)


def test_verdict_skips_and_names_failed_and_flagged_estimators() -> None:
    rows = _rows({"ekf": _entry(ate_rmse_m=2.0),
                  "ekf_blind": _entry(kind="ekf", ate_rmse_m=1.0, flags=["no_measurements_used"]),
                  "isam2": {"kind": "gtsam_isam2", "status": "failed", "error": "IndeterminantLinearSystem"},
                  "pose_graph": _entry(kind="pose_graph_gn", ate_rmse_m=0.5, ate_flag="tracking_lost"),
                  "gtsam_batch": _entry(kind="gtsam_batch", ate_rmse_m=3.0,
                                        flags=["low_ground_truth_coverage"])})  # a warning only: it competes
    assert report.verdict_sentence(rows) == (
        "Filter vs smoother (ATE RMSE): best smoother gtsam_batch 3.000 m, best filter ekf 2.000 m; "
        "the smoother's error is 1.50x the filter's (the filter's is lower); not compared: "
        "ekf_blind (no_measurements_used), isam2 (failed), pose_graph (ate: tracking_lost).")


def test_verdict_needs_a_filter_and_a_smoother() -> None:
    no_smoother = _rows({"ekf": _entry(ate_rmse_m=1.0),
                         "dead_reckoning": _entry(kind="dead_reckoning", ate_rmse_m=9.0)})
    assert report.verdict_sentence(no_smoother) == ""
    no_filter = _rows({"isam2": _entry(kind="gtsam_isam2", ate_rmse_m=1.0)})
    assert report.verdict_sentence(no_filter) == ""
    # both present, but no smoother can compete: said so, with the reason (no odometry clause without a metric)
    all_failed = _rows({"ekf": _entry(ate_rmse_m=1.0), "isam2": {"kind": "gtsam_isam2", "status": "failed"},
                        "dead_reckoning": _entry(kind="dead_reckoning", ate_rmse_m=9.0)})
    assert report.verdict_sentence(all_failed) == (
        "Filter vs smoother: no ATE RMSE that both a filter and a smoother have; "
        "not compared: isam2 (failed).")
    # no ground truth (planar victoria_park: every ATE null): no list of estimators without a value
    no_truth = _rows({"ekf": _entry(ate_rmse_m=None, ate_rmse_aligned_m=None),
                      "gtsam_batch": _entry(kind="gtsam_batch", ate_rmse_m=None, ate_rmse_aligned_m=None)})
    assert report.verdict_sentence(no_truth) == (
        "Filter vs smoother: no ATE RMSE that both a filter and a smoother have.")


def test_verdict_falls_back_to_the_ate_rmse_when_one_side_lacks_the_aligned_one() -> None:
    rows = _rows({"ekf": _entry(ate_rmse_m=2.0, ate_rmse_aligned_m=1.0),
                  "gtsam_batch": _entry(kind="gtsam_batch", ate_rmse_m=1.5),
                  "dead_reckoning": _entry(kind="dead_reckoning", ate_rmse_m=8.0, ate_rmse_aligned_m=7.0)})
    assert report.verdict_sentence(rows) == (
        "Filter vs smoother (ATE RMSE): best smoother gtsam_batch 1.500 m, best filter ekf 2.000 m; "
        "the smoother's error is 0.75x the filter's (the smoother's is lower). Odometry: dead_reckoning 8.000 m.")


def test_verdict_names_the_run_when_a_section_holds_several() -> None:
    rows = (_rows({"ekf": _entry(ate_rmse_m=1.0), "isam2": _entry(kind="gtsam_isam2", ate_rmse_m=0.9)}, run="A")
            + _rows({"ekf": _entry(ate_rmse_m=0.8), "isam2": _entry(kind="gtsam_isam2", ate_rmse_m=1.2)}, run="B"))
    assert report.verdict_sentence(rows) == (
        "Filter vs smoother (ATE RMSE): best smoother isam2 (run A) 0.900 m, best filter ekf (run B) 0.800 m; "
        "the smoother's error is 1.12x the filter's (the filter's is lower).")


def test_verdict_excluding_flags_are_the_names_the_pipelines_write() -> None:
    from app.core import ground_truth, trajectory_metrics

    written = {trajectory_metrics.NO_MEASUREMENTS_USED, trajectory_metrics.TRACKING_LOST,
               trajectory_metrics.ALIGNMENT_FAILED, ground_truth.NO_GROUND_TRUTH_MATCHED}
    assert written <= report.VERDICT_EXCLUDING_FLAGS
    assert ground_truth.LOW_GROUND_TRUTH_COVERAGE not in report.VERDICT_EXCLUDING_FLAGS


def test_run_report_has_the_verdict_under_the_headline(tmp_path: Path) -> None:
    m = _planar_metrics()  # ekf 0.30 m, gtsam_batch 0.20 m, gtsam_isam2 0.25 m
    run = _run_folder(tmp_path / "run", m)
    render_run_report(run, m)
    sentence = ("Filter vs smoother (ATE RMSE): best smoother gtsam_batch 0.200 m, best filter ekf 0.300 m; "
                "the smoother's error is 0.67x the filter's (the smoother's is lower).")
    md = (run / "report.md").read_text()
    assert sentence in md and md.index("| gtsam_isam2 |") < md.index(sentence) < md.index("## Notes")
    html = (run / "report.html").read_text()
    headline_end = html.index("</table>", html.index('<table class="headline"'))
    assert html.index(f'<p class="verdict">{sentence.replace(chr(39), "&#39;")}</p>') > headline_end


def test_comparison_and_index_have_one_verdict_per_dataset(tmp_path: Path) -> None:
    a = _run_folder(tmp_path / "a", _planar_metrics())
    other = _planar_metrics()
    other["dataset"] = dict(PLANAR_DS, seed=7, seeds=[7])
    other["estimators"]["ekf"]["ate_rmse_m"] = 0.1  # 0.20 / 0.10 = 2.00
    b = _run_folder(tmp_path / "b", other)
    out = tmp_path / "cmp"
    out.mkdir()
    render_comparison([a, b], out)
    md = (out / "report.md").read_text()
    assert md.count("Filter vs smoother (ATE RMSE)") == 2
    assert "the smoother's error is 0.67x the filter's" in md and "the smoother's error is 2.00x the filter's" in md
    html = (out / "report.html").read_text()
    assert html.count('<p class="verdict">') == 2
    summary = json.loads((out / "metrics.json").read_text())
    assert [s["verdict"].split("; ")[1] for s in summary["sections"]] == [
        "the smoother's error is 0.67x the filter's (the smoother's is lower).",
        "the smoother's error is 2.00x the filter's (the filter's is lower)."]
    index_dir = tmp_path / "job"
    index_dir.mkdir()
    report.render_index([report.IndexPart("a", "demo.yaml", 1.0, folder=a),
                         report.IndexPart("b", "demo.yaml", 1.0, folder=b)], index_dir)
    assert (index_dir / "index.md").read_text().count("Filter vs smoother (ATE RMSE)") == 2
    assert (index_dir / "index.html").read_text().count('<p class="verdict">') == 2
