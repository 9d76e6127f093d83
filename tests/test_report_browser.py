"""Every report kind in a real browser: headless Chromium (selenium + chromedriver) renders the planar, RGB-D and
visual-inertial run reports, a comparison report and a sweep report at a 1280 px window, takes a full-page
screenshot, and the test fails on a clipped headline table (wider than its box or the window), a page that
scrolls sideways, console (script) errors, broken or linked images, videos that do not load, or a blank page.
The run folders come from short runs of the shipped configs (a few seconds each).

Also the sweep report's numbers: the per-run export round-trips, and the filter - smoother differences
equal a direct paired computation from the exported table.
"""
from __future__ import annotations

import base64
import io
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import unavailable

from app.sweep.report import CONFIDENCE, render_sweep_report
from app.sweep.runner import run_sweep

REPO = Path(__file__).resolve().parent.parent
WINDOW_W, WINDOW_H = 1280, 800          # the window the headline table must fit without horizontal scrolling
PAGE_LOAD_S = 60                        # generous: a 2-core machine running other tests is slow
VIDEO_LOAD_S = 20                       # time for an embedded video's metadata to load
MIN_PIXEL_STD = 10.0                    # grey-level std of a blank/solid page is ~0
# Student-t 97.5 % point with 2 degrees of freedom (3 seeds), from the t table: the 95 % interval's half-width
# is T_975_DF2 * s / sqrt(3)
T_975_DF2 = 4.302652729911275
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-dev-shm-usage"]


@pytest.fixture(scope="module")
def sweep_report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A real 2 noise levels x 3 seeds sweep (EKF and batch GTSAM on a short simulated run)."""
    root = tmp_path_factory.mktemp("sweep")
    base = yaml.safe_load((REPO / "configs" / "planar_sim.yaml").read_text())
    base["dataset"]["num_steps"] = 20
    (root / "base.yaml").write_text(yaml.safe_dump(base))
    (root / "s.yaml").write_text(yaml.safe_dump({
        "name": "browser_check", "base": "base.yaml",
        "set": {"monte_carlo.runs": 1, "output.video": False},
        "matrix": {"estimators": [[{"name": "ekf", "kind": "ekf"}, {"name": "gtsam_batch", "kind": "gtsam_batch"}]],
                   "grid": {"noise.meas_var": [[0.01, 0.0004], [0.04, 0.0016]]},
                   "seeds": {"start": 0, "count": 3}},
        "retries": 0,
    }))
    result = run_sweep(root / "s.yaml", root / "out", workers=2)
    assert result.count("ok") == 6
    html_path = render_sweep_report(root / "out", root / "report")
    return root / "out", html_path


def _run(out: Path, config: str, *sets: str) -> Path:
    """``slamlab run configs/<config> --out <out> --set ...``; the run folder."""
    from app.cli import main

    args = ["run", str(REPO / "configs" / config), "--out", str(out)]
    for assignment in sets:
        args += ["--set", assignment]
    assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def planar_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Planar simulator, 25 steps x 2 Monte Carlo runs, EKF + batch + iSAM2, with the EKF video."""
    return _run(tmp_path_factory.mktemp("planar") / "run", "planar_sim.yaml", "dataset.num_steps=25",
                "monte_carlo.runs=2", "output.video=true", "output.video_stride=5")


@pytest.fixture(scope="module")
def planar_run_b(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same simulated data as ``planar_run`` with two of its estimators and no video."""
    return _run(tmp_path_factory.mktemp("planar_b") / "run_b", "planar_sim.yaml", "dataset.num_steps=25",
                "monte_carlo.runs=2", "output.video=false",
                "estimators=[{name: ekf, kind: ekf}, {name: gtsam_isam2, kind: gtsam_isam2}]")


@pytest.fixture(scope="module")
def rgbd_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """1 s of the synthetic RGB-D orbit (11 frames at 160x120): direct VO and the Open3D peer."""
    return _run(tmp_path_factory.mktemp("rgbd") / "run", "rgbd_synthetic_short.yaml", "dataset.render.duration_s=1.0")


@pytest.fixture(scope="module")
def vislam_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 s of the visual-inertial simulator: dead reckoning, the EKF, iSAM2 and the batch smoother."""
    return _run(tmp_path_factory.mktemp("vislam") / "run", "vislam_sim_short.yaml", "dataset.duration_s=2.0",
                "estimators=[dead_reckoning, ekf_vislam, isam2, batch]")


@pytest.fixture(scope="module")
def comparison_report(tmp_path_factory: pytest.TempPathFactory, planar_run: Path, planar_run_b: Path,
                      vislam_run: Path) -> Path:
    """``slamlab report`` over two planar runs on the same data and a visual-inertial run: two dataset sections."""
    from app.cli import main

    out = tmp_path_factory.mktemp("cmp") / "report"
    assert main(["report", str(planar_run), str(planar_run_b), str(vislam_run), "--out", str(out)]) == 0
    return out / "report.html"


@pytest.fixture(scope="module")
def index_page(tmp_path_factory: pytest.TempPathFactory, planar_run: Path, planar_run_b: Path, rgbd_run: Path,
               vislam_run: Path) -> Path:
    """The main job's index page over runs of every family (two planar runs on the same data share a table)."""
    from app.core.report import IndexPart, render_index

    out = tmp_path_factory.mktemp("index")
    parts = [IndexPart(name, f"{name}.yaml", 1.5, folder) for name, folder in
             (("planar", planar_run), ("planar_b", planar_run_b), ("rgbd", rgbd_run), ("vislam", vislam_run))]
    parts.append(IndexPart("broken", "missing.yaml", 0.1, None, status="failed", error="ConfigError: x " * 40))
    return render_index(parts, out)[1]


def test_export_round_trips_and_differences_match_direct_computation(sweep_report: tuple[Path, Path]) -> None:
    _, html_path = sweep_report
    report_dir = html_path.parent
    csv = pd.read_csv(report_dir / "runs.csv")
    parquet = pd.read_parquet(report_dir / "runs.parquet")
    assert len(csv) == len(parquet) == 6 * 2
    pd.testing.assert_series_equal(csv["ate_rmse_m"], parquet["ate_rmse_m"], check_exact=False)
    diff = pd.read_csv(report_dir / "differences.csv")
    assert len(diff) == 2
    assert CONFIDENCE == 0.95  # T_975_DF2 is the 95 % two-sided point
    for _, row in diff.iterrows():
        cell = parquet[parquet["noise.meas_var"] == row["noise.meas_var"]]
        f = cell[cell["estimator"] == "ekf"].set_index("seed")["ate_rmse_m"]
        s = cell[cell["estimator"] == "gtsam_batch"].set_index("seed")["ate_rmse_m"]
        d = (f - s.loc[f.index]).to_numpy()
        half = T_975_DF2 * np.sqrt(np.sum((d - d.mean()) ** 2) / (len(d) - 1)) / np.sqrt(len(d))
        assert row["n"] == 3
        assert row["mean_diff"] == pytest.approx(d.mean(), rel=1e-9)
        assert (row["ci_low"], row["ci_high"]) == pytest.approx((d.mean() - half, d.mean() + half), rel=1e-9)
        assert row["filter_better"] == int(np.sum(d < 0))
    summary = pd.read_csv(report_dir / "summary.csv")
    got = summary[summary["estimator"] == "ekf"].set_index("noise.meas_var")
    for key in got.index:
        vals = np.sort(parquet[(parquet["estimator"] == "ekf") & (parquet["noise.meas_var"] == key)]["ate_rmse_m"])
        assert len(vals) == 3 and got.loc[key, "ate_rmse_m.count"] == 3
        assert got.loc[key, "ate_rmse_m.median"] == pytest.approx(vals[1])  # the middle of three
        assert got.loc[key, "ate_rmse_m.std"] == pytest.approx(np.sqrt(np.sum((vals - vals.mean()) ** 2) / 2))


def _chromium() -> tuple[str, str]:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not browser or not driver:
        unavailable("chromium / chromedriver not installed (Debian: apt-get install chromium chromium-driver; "
                    "`make browserdeps` does this as root)")
    return browser, driver


_INSPECT_JS = """
    const imgs = [...document.images];
    const order = [...document.querySelectorAll('h2, table, figure')].map(e => e.tagName + ':' + (e.id || e.textContent.slice(0, 30)));
    return {
      images: imgs.length,
      broken: imgs.filter(i => !i.complete || i.naturalWidth === 0).map(i => i.alt),
      external: imgs.filter(i => !i.src.startsWith('data:image/')).map(i => i.src),
      uncaptioned: [...document.querySelectorAll('figure')].filter(f => !(f.querySelector('figcaption')?.textContent.trim())).length,
      overflowX: document.documentElement.scrollWidth - window.innerWidth,
      firstH2: document.querySelector('h2')?.textContent,
      height: document.documentElement.scrollHeight,
      clientWidth: document.documentElement.clientWidth,
      innerWidth: window.innerWidth,
      order: order,
      tables: document.querySelectorAll('table').length,
      firstTableIsHeadline: document.querySelector('table')?.classList.contains('headline') ?? false,
      headlines: [...document.querySelectorAll('table.headline')].map(t => ({
        scroll: t.scrollWidth, client: t.clientWidth,
        boxScroll: t.parentElement.scrollWidth, boxClient: t.parentElement.clientWidth,
        right: Math.ceil(t.getBoundingClientRect().right), window: document.documentElement.clientWidth})),
      videos: [...document.querySelectorAll('video')].map(v => ({error: v.error ? v.error.code : null,
                                                              ready: v.readyState, width: v.videoWidth})),
    };"""
_VIDEOS_SETTLED_JS = """return [...document.querySelectorAll('video')].every(v => v.error || v.readyState >= 1);"""


def _inspect(html_path: Path, tmp_path: Path) -> tuple[dict, list[dict], bytes]:
    """Render ``html_path`` in headless Chromium at laptop size: (page state, console errors, screenshot)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    browser, driver_path = _chromium()
    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for flag in CHROMIUM_FLAGS + [f"--user-data-dir={tmp_path / 'profile'}", f"--window-size={WINDOW_W},{WINDOW_H}"]:
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=driver_path), options=opts)
    try:
        driver.set_page_load_timeout(PAGE_LOAD_S)
        driver.get(html_path.as_uri())
        from selenium.common.exceptions import TimeoutException
        from selenium.webdriver.support.ui import WebDriverWait

        try:  # embedded videos load their metadata after the page's load event
            WebDriverWait(driver, VIDEO_LOAD_S).until(lambda d: d.execute_script(_VIDEOS_SETTLED_JS))
        except TimeoutException:
            pass  # reported below as a video that did not load
        state = driver.execute_script(_INSPECT_JS)
        console = [e for e in driver.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
        shot = driver.execute_cdp_cmd("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True})
    finally:
        driver.quit()
    return state, console, base64.b64decode(shot["data"])


def _clipped(h: dict) -> bool:
    """A headline table wider than itself, than its box or than the window (it would need scrolling)."""
    return h["scroll"] > h["client"] or h["boxScroll"] > h["boxClient"] or h["right"] > h["window"]


def _render_problems(state: dict, console: list[dict], png: bytes, min_images: int, min_headlines: int = 0,
                     min_videos: int = 0) -> set[str]:
    """What is wrong with a rendered page, by name (empty: it renders well)."""
    from PIL import Image

    problems = set()
    if len(state["headlines"]) < min_headlines:
        problems.add("too_few_headlines")
    if any(_clipped(h) for h in state["headlines"]):
        problems.add("headline_clipped")
    if min_headlines and state["tables"] and not state["firstTableIsHeadline"]:
        problems.add("headline_not_first")
    if len(state["videos"]) < min_videos or any(v["error"] is not None or v["ready"] < 1 for v in state["videos"]):
        problems.add("video")
    if console:
        problems.add("console")
    if state["images"] < min_images:
        problems.add("too_few_images")
    if state["broken"]:
        problems.add("broken")
    if state["external"]:
        problems.add("external")
    if state["uncaptioned"]:
        problems.add("uncaptioned")
    if state["overflowX"] > 0:  # the page scrolls sideways on a laptop screen
        problems.add("overflow")
    img = Image.open(io.BytesIO(png)).convert("L")
    if not state["clientWidth"] <= img.size[0] <= state["innerWidth"]:  # the viewport, less any scrollbar
        problems.add("screenshot_width")
    if img.size[1] < min(state["height"], WINDOW_H):
        problems.add("screenshot_height")
    if float(np.asarray(img, dtype=float).std()) <= MIN_PIXEL_STD:
        problems.add("blank")
    return problems


# report kind -> (fixture giving report.html or its run folder, min images, min headline tables, min videos)
REPORT_KINDS = {
    "planar": ("planar_run", 3, 1, 1),          # overlay, errors, NEES plots; the EKF video
    "rgbd": ("rgbd_run", 2, 1, 0),              # top view, position vs time
    "vislam": ("vislam_run", 2, 1, 0),          # trajectories + landmarks, superimposed
    "comparison": ("comparison_report", 6, 2, 0),  # ATE, landmark RMSE, runtime per dataset section
    "sweep": ("sweep_report", 3, 1, 0),         # box plot, error vs parameter, difference plot
    "index": ("index_page", 0, 4, 0),           # the parts table; planar (2 runs on one data set), RGB-D, vislam
}


@pytest.mark.parametrize("kind", list(REPORT_KINDS))
def test_report_renders_in_headless_chromium(kind: str, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    """Each report kind: headline table(s) first and within a 1280 px window, no sideways scrolling, every image
    embedded and loading, every video loading, no script errors."""
    fixture, min_images, min_headlines, min_videos = REPORT_KINDS[kind]
    value = request.getfixturevalue(fixture)
    html_path = value[1] if isinstance(value, tuple) else value
    html_path = html_path / "report.html" if html_path.is_dir() else html_path
    state, console, png = _inspect(html_path, tmp_path)
    assert _render_problems(state, console, png, min_images=min_images, min_headlines=min_headlines,
                            min_videos=min_videos) == set(), (state, console)
    if kind == "index":  # the parts table (time, status, links) first, then the headlines
        assert state["firstH2"] == "Parts"
    else:
        assert state["firstH2"].startswith("Headline")  # the headline before any plot or other table


def test_browser_checks_catch_a_clipped_headline_of_a_real_report(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """The clipping check on a page of the real templates: long estimator names wrap and the headline fits; with
    three times the headline columns (numbers never wrap) the same page's headline is wider than the window."""
    import json
    from dataclasses import replace

    from app.core import report

    entry = {"kind": "ekf", "runtime_s": 1.0, "finish_s": 0.5, "step_unit": "step",
             "step_ms": {"median": 1.0, "p95": 2.0}, "iteration_ms": {"median": 3.0},
             **{c.key: 0.123456 for c in report.HEADLINE_COLUMNS if "." not in c.key}}
    metrics = {"experiment": "wide", "family": "planar", "dataset": {"name": "d"}, "plots": [],
               "estimators": {f"estimator_{i}_" + "x" * 150: entry for i in range(3)}}
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_text(json.dumps(metrics))
    report.render_run_report(run, metrics)
    state, console, png = _inspect(run / "report.html", tmp_path)
    assert _render_problems(state, console, png, min_images=0, min_headlines=1) == set(), state
    tripled = tuple(replace(c, label=f"{c.label} #{k}") for k in range(3) for c in report.HEADLINE_COLUMNS)
    monkeypatch.setattr(report, "HEADLINE_COLUMNS", tripled)
    report.render_run_report(run, metrics)
    state, console, png = _inspect(run / "report.html", tmp_path)
    assert "headline_clipped" in _render_problems(state, console, png, min_images=0, min_headlines=1), state


def test_browser_checks_catch_a_broken_page(tmp_path: Path) -> None:
    """The checks can fail: a page with a corrupt embedded image, a linked (not embedded) image, an
    uncaptioned figure, a table wider than the screen before the headline, a headline table wider than its
    scrolling box, a video that cannot load and a script error is flagged on every count."""
    tiny_png = base64.b64encode(_png_bytes()).decode()
    page = tmp_path / "broken.html"
    page.write_text(f"""<!doctype html><html><head><meta charset="utf-8"><title>broken</title></head><body>
<h2>Headline</h2><table><tr>{'<td>wide_cell_without_breaks_xxxxxxxxxxxxxxxx</td>' * 60}</tr></table>
<div style="overflow-x:auto"><table class="headline"><tr>{'<td>headline_cell_xxxxxxxxxxxxxxxx</td>' * 50}</tr></table></div>
<video src="data:video/mp4;base64,AAAAGGZ0eXBtcDQy"></video>
<figure><img alt="ok" src="data:image/png;base64,{tiny_png}"><figcaption>fine</figcaption></figure>
<figure><img alt="corrupt" src="data:image/png;base64,iVBORw0KGgoAAAANSUhEUgAAAAEAAAAB"></figure>
<img alt="linked" src="plots/missing.png">
<script>undefinedFunctionCall();</script></body></html>""")
    state, console, png = _inspect(page, tmp_path)
    assert any("undefinedFunctionCall" in e["message"] for e in console), console
    assert set(state["broken"]) == {"corrupt", "linked"}
    assert len(state["external"]) == 1 and state["external"][0].endswith("plots/missing.png")
    assert state["uncaptioned"] == 1
    # three images where four are asked for; the full-page screenshot is as wide as the overflowing table
    assert state["videos"][0]["error"] is not None
    assert _render_problems(state, console, png, min_images=4, min_headlines=2, min_videos=1) == {
        "console", "too_few_images", "broken", "external", "uncaptioned", "overflow", "screenshot_width",
        "too_few_headlines", "headline_clipped", "headline_not_first", "video"}


def test_browser_checks_catch_a_blank_page(tmp_path: Path) -> None:
    """An empty page passes every structural check and is caught by the screenshot's pixel contrast alone."""
    page = tmp_path / "blank.html"
    page.write_text('<!doctype html><html><head><meta charset="utf-8"><title>blank</title></head><body></body></html>')
    state, console, png = _inspect(page, tmp_path)
    assert _render_problems(state, console, png, min_images=0) == {"blank"}


def _png_bytes() -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.full((8, 8, 3), 128, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()
