"""The main job (`slamlab main`, run by `make run`): a shortened job (--quick) over every part of configs/jobs/main.yaml
with an EMPTY data root (nothing from ../shared), its index page linking every part's report with headline tables
that never join different data; job-file errors; the batch smoother reusing the iSAM2 pass of the same run."""
from __future__ import annotations

import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import yaml

from app.cli import main
from conftest import REPO_ROOT

JOB = REPO_ROOT / "configs" / "jobs" / "main.yaml"


class _Links(HTMLParser):
    """Links and headline tables of a page."""

    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []
        self.headlines = 0
        self.h2: list[str] = []
        self._in_h2 = False

    def handle_starttag(self, tag: str, attrs: list) -> None:
        a = dict(attrs)
        if tag == "a" and a.get("href"):
            self.links.append(a["href"])
        if tag == "table" and "headline" in (a.get("class") or "").split() and a.get("id") != "parts-table":
            self.headlines += 1
        if tag == "h2":
            self._in_h2 = True
            self.h2.append("")

    def handle_endtag(self, tag: str) -> None:
        if tag == "h2":
            self._in_h2 = False

    def handle_data(self, data: str) -> None:
        if self._in_h2:
            self.h2[-1] += data


@pytest.fixture(scope="module")
def quick_job(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    root = tmp_path_factory.mktemp("main")
    empty = root / "empty_data_root"
    empty.mkdir()
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["main", str(JOB), "--quick", "--out", str(root / "job"), "--data-root", str(empty)])
    assert rc == 0, buf.getvalue()
    assert not any(empty.iterdir())  # nothing was read from or written to the data root
    return root / "job", buf.getvalue()


@pytest.mark.slow
def test_quick_main_job_index_links_every_report(quick_job: tuple[Path, str]) -> None:
    out, stdout = quick_job
    job = yaml.safe_load(JOB.read_text())
    parts = [p["name"] for p in job["parts"]]
    families = {yaml.safe_load((JOB.parent / p["config"]).read_text())["family"] for p in job["parts"]
                if p["kind"] == "run"}
    assert families == {"planar", "rgbd", "vislam"}  # every family is in the job
    page = _Links()
    page.feed((out / "index.html").read_text())
    runs = [p["name"] for p in job["parts"] if p["kind"] == "run"]
    for name in runs:  # every run part's report is linked, relative to the index, and exists
        assert f"{name}/report.html" in page.links, (name, page.links)
        assert (out / name / "report.html").is_file()
    for p in job["parts"]:
        if p["kind"] == "pgo":
            assert f"{p['name']}" in page.links
            assert sorted(d.name for d in (out / p["name"]).iterdir()) == sorted(p["solvers"])
    # the time of every part on the console and the total against the budget
    for name in parts:
        assert re.search(rf"^main: {name}: \d+\.\d s \(ok\)$", stdout, re.M), stdout
    assert re.search(r"^main: total \d+\.\d s \(budget 300 s\); index: ", stdout, re.M), stdout
    # one headline table per dataset: the two RGB-D parts render different durations (different data: never
    # one table), plus one per pose graph; every headline follows its heading
    pgo_parts = sum(p["kind"] == "pgo" for p in job["parts"])
    assert page.headlines == len(runs) + pgo_parts
    assert sum(h.startswith("Headline") for h in page.h2) == page.headlines


@pytest.mark.slow
def test_quick_main_job_pose_graph_our_gauss_newton_vs_gtsam(quick_job: tuple[Path, str]) -> None:
    import json

    out, _ = quick_job
    docs = {s: json.loads((out / "sphere2500" / s / "metrics.json").read_text()) for s in ("gauss-newton", "gtsam-lm")}
    for solver, d in docs.items():
        assert d["solver"] == solver and d["poses"] == 2500
        assert d["final_error"] < d["initial_error"]  # two iterations (quick) already reduce the error
    # the same graph for both
    assert docs["gauss-newton"]["initial_error"] == pytest.approx(docs["gtsam-lm"]["initial_error"], rel=1e-9)


def test_unknown_part_and_bad_job_file_are_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["main", str(JOB), "--only", "nope", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no part 'nope'" in err and "planar_sim" in err
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"parts": [{"kind": "run", "name": "x", "config": "c.yaml", "sett": []}]}))
    assert main(["main", str(bad), "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "sett" in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()  # nothing created


def test_part_config_is_validated_before_anything_runs(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    job = tmp_path / "job.yaml"
    (tmp_path / "ok.yaml").write_text((REPO_ROOT / "configs" / "planar_sim.yaml").read_text())
    job.write_text(yaml.safe_dump({"parts": [
        {"kind": "run", "name": "first", "config": "ok.yaml"},
        {"kind": "run", "name": "second", "config": "ok.yaml", "set": ["dataset.num_stepz=3"]}]}))
    assert main(["main", str(job), "--out", str(tmp_path / "out")]) == 2
    assert "num_stepz" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # the first part did not run


def test_batch_smoother_reuses_the_isam2_pass_of_the_run() -> None:
    """A batch smoother with init: isam2 started from the gtsam_isam2 estimator's result (same measurements,
    same relinearisation threshold) gives bit-identical poses and landmarks to running its own pass; with a
    different threshold the pass is not reused."""
    from app.core.estimator import run_estimator
    from app.planar.config import GtsamBatchEstimatorConfig, GtsamIsam2EstimatorConfig, PlanarSimDatasetConfig
    from app.planar.config import PlanarNoiseConfig
    from app.planar.data import load_planar_dataset
    from app.planar.smoothers import PlanarGtsamBatch, PlanarGtsamISAM2, reusable_init_pass

    noise = PlanarNoiseConfig()
    seq, _ = load_planar_dataset(PlanarSimDatasetConfig(num_steps=60), Path("."), noise, 3)
    isam_cfg = GtsamIsam2EstimatorConfig(name="isam2", kind="gtsam_isam2", marginals="final")
    isam = run_estimator(PlanarGtsamISAM2("isam2", isam_cfg, noise), seq)
    cfg = GtsamBatchEstimatorConfig(name="b", kind="gtsam_batch", init="isam2", marginals="none")
    assert reusable_init_pass(cfg, [isam]) is isam
    reused = run_estimator(PlanarGtsamBatch("b", cfg, noise, init_pass=isam), seq)
    own = run_estimator(PlanarGtsamBatch("b", cfg, noise), seq)
    np.testing.assert_array_equal(reused.poses, own.poses)
    assert reused.landmarks.keys() == own.landmarks.keys()
    for i in own.landmarks:
        np.testing.assert_array_equal(reused.landmarks[i], own.landmarks[i])
    assert reused.extra["init_reused_from"] == "isam2" and own.extra["init_reused_from"] is None
    other = GtsamBatchEstimatorConfig(name="b", kind="gtsam_batch", init="isam2", init_relinearize_threshold=0.2)
    assert reusable_init_pass(other, [isam]) is None
    dead_reckoning = GtsamBatchEstimatorConfig(name="b", kind="gtsam_batch")
    assert reusable_init_pass(dead_reckoning, [isam]) is None


def test_missing_pose_graph_file_is_one_line_before_anything_runs(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    job = tmp_path / "job.yaml"
    job.write_text(yaml.safe_dump({"parts": [{"kind": "pgo", "name": "g", "graph": "nowhere.g2o"}]}))
    assert main(["main", str(job), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "nowhere.g2o" in err and "part 'g'" in err
    assert not (tmp_path / "out").exists()
