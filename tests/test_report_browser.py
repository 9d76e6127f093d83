"""The sweep report in a real browser: headless Chromium (selenium + chromedriver) renders it, takes a
full-page screenshot, and the test fails on console errors, broken images or a blank page.

Also the report's numbers: the per-run export round-trips, and the filter - smoother differences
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
LAPTOP_W, LAPTOP_H = 1366, 768          # a common laptop screen
PAGE_LOAD_S = 60                        # generous: a 2-core machine running other tests is slow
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
      firstIsTable: document.querySelector('h2 ~ .wrap table, h2 ~ figure')?.tagName,
      height: document.documentElement.scrollHeight,
      clientWidth: document.documentElement.clientWidth,
      innerWidth: window.innerWidth,
      order: order,
    };"""


def _inspect(html_path: Path, tmp_path: Path) -> tuple[dict, list[dict], bytes]:
    """Render ``html_path`` in headless Chromium at laptop size: (page state, console errors, screenshot)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    browser, driver_path = _chromium()
    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for flag in CHROMIUM_FLAGS + [f"--user-data-dir={tmp_path / 'profile'}", f"--window-size={LAPTOP_W},{LAPTOP_H}"]:
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=driver_path), options=opts)
    try:
        driver.set_page_load_timeout(PAGE_LOAD_S)
        driver.get(html_path.as_uri())
        state = driver.execute_script(_INSPECT_JS)
        console = [e for e in driver.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
        shot = driver.execute_cdp_cmd("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True})
    finally:
        driver.quit()
    return state, console, base64.b64decode(shot["data"])


def _render_problems(state: dict, console: list[dict], png: bytes, min_images: int) -> set[str]:
    """What is wrong with a rendered page, by name (empty: it renders well)."""
    from PIL import Image

    problems = set()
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
    if img.size[1] < min(state["height"], LAPTOP_H):
        problems.add("screenshot_height")
    if float(np.asarray(img, dtype=float).std()) <= MIN_PIXEL_STD:
        problems.add("blank")
    return problems


def test_report_renders_in_headless_chromium(sweep_report: tuple[Path, Path], tmp_path: Path) -> None:
    _, html_path = sweep_report
    state, console, png = _inspect(html_path, tmp_path)
    assert _render_problems(state, console, png, min_images=3) == set(), (state, console)
    assert state["firstH2"] == "Headline" and state["firstIsTable"] == "TABLE"  # headline table before any plot


def test_run_report_renders_in_headless_chromium(tmp_path: Path) -> None:
    """The per-run report of `slamlab run` (planar simulator, with plots) passes the same checks."""
    from app.cli import main

    cfg = yaml.safe_load((REPO / "configs" / "planar_sim.yaml").read_text())
    cfg["dataset"]["num_steps"] = 25
    cfg["monte_carlo"] = {"runs": 2}
    cfg.setdefault("output", {})["video"] = False
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    assert main(["run", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "run")]) == 0
    state, console, png = _inspect(tmp_path / "run" / "report.html", tmp_path)
    assert _render_problems(state, console, png, min_images=2) == set(), (state, console)


def test_browser_checks_catch_a_broken_page(tmp_path: Path) -> None:
    """The checks can fail: a page with a corrupt embedded image, a linked (not embedded) image, an
    uncaptioned figure, a table wider than the screen and a script error is flagged on every count."""
    tiny_png = base64.b64encode(_png_bytes()).decode()
    page = tmp_path / "broken.html"
    page.write_text(f"""<!doctype html><html><head><meta charset="utf-8"><title>broken</title></head><body>
<h2>Headline</h2><table><tr>{'<td>wide_cell_without_breaks_xxxxxxxxxxxxxxxx</td>' * 60}</tr></table>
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
    assert _render_problems(state, console, png, min_images=4) == {
        "console", "too_few_images", "broken", "external", "uncaptioned", "overflow", "screenshot_width"}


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
