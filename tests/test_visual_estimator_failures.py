"""The visual families record an estimator that raises on its input as failed and keep the others' results
(the mechanism of app.core.pipeline.Pipeline.guarded, exit code 3 from the command line)."""
from __future__ import annotations

import json
from pathlib import Path


from app.core.errors import EXIT_ESTIMATOR_FAILED

ROOT = Path(__file__).resolve().parents[1]


def _raise_on_step(monkeypatch, module, factory_name: str, victim: str) -> None:
    """Wrap the family's estimator factory so the estimator named ``victim`` raises a numerical error
    (as gtsam does on a singular system) in its third step."""
    original = getattr(module, factory_name)

    def factory(*args, **kwargs):
        est = original(*args, **kwargs)
        if est.name == victim:
            step = est.step

            def failing_step(k, frame):
                if k == 2:
                    raise RuntimeError("Indeterminant linear system detected")
                return step(k, frame)

            est.step = failing_step
        return est

    monkeypatch.setattr(module, factory_name, factory)


def test_vislam_keeps_the_other_estimators_when_one_fails(tmp_path, monkeypatch, capsys):
    from app import cli
    from app.vislam import pipeline as vp

    _raise_on_step(monkeypatch, vp, "make_estimator", "isam2")
    out = tmp_path / "run"
    code = cli.main(["run", str(ROOT / "configs" / "vislam_sim_short.yaml"), "--out", str(out),
                     "--set", "estimators=[dead_reckoning, isam2]", "--set", "dataset.duration_s=2.0"])
    m = json.loads((out / "metrics.json").read_text())
    assert code == EXIT_ESTIMATOR_FAILED
    assert m["failed_estimators"] == ["isam2"]
    assert m["estimators"]["isam2"]["status"] == "failed"
    assert "Indeterminant" in m["estimators"]["isam2"]["error"]
    assert m["estimators"]["dead_reckoning"].get("ate_rmse_m") is not None
    assert (out / "trajectories" / "dead_reckoning.tum").is_file()


def test_rgbd_keeps_the_other_estimators_when_one_fails(tmp_path, monkeypatch):
    from app import cli
    from app.rgbd import pipeline as rp

    original = rp.make_rgbd_estimator

    def factory(*args, **kwargs):
        est = original(*args, **kwargs)
        if est.kind != "direct_vo":
            return est
        step = est.step

        def failing_step(k, frame):
            if k == 2:
                raise ValueError("matrix is singular")
            return step(k, frame)

        est.step = failing_step
        return est

    monkeypatch.setattr(rp, "make_rgbd_estimator", factory)
    out = tmp_path / "run"
    code = cli.main(["run", str(ROOT / "configs" / "rgbd_synthetic_short.yaml"), "--out", str(out),
                     "--data-root", str(tmp_path / "data")])
    m = json.loads((out / "metrics.json").read_text())
    assert code == EXIT_ESTIMATOR_FAILED
    failed = m["failed_estimators"]
    assert failed and all(m["estimators"][n]["status"] == "failed" for n in failed)
    kept = [n for n, e in m["estimators"].items() if n not in failed]
    assert kept and all(m["estimators"][n].get("ate_rmse_m") is not None for n in kept)
