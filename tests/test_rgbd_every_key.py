"""Every RGB-D config key does something: changing any reachable leaf key of the synthetic RGB-D configs
changes what the estimators receive, or the key is in the short allow-lists below.

Nothing is rendered or run. What the estimators receive is read where the pipeline builds it:

- each estimator from :func:`app.rgbd.pipeline.make_rgbd_estimator` (with the start pose of
  :func:`~app.rgbd.pipeline.start_pose`), then the objects its parts are given -- the direct VO's
  alignment / keyframe policy / tracking / start pose (what ``Tracker`` receives), the Open3D peer's
  config, a pose graph's back-end config (``slam_cfg``: the kind's solver, closure settings) and its
  closure alignment;
- the dataset: the render config and trajectory the renderer receives, and the loader config
  (:func:`~app.rgbd.pipeline.synthetic_tum_config`) the rendered frames are read with.

Keys the generic walk cannot vary (strings, nulls, lists of pairs) get hand-picked alternatives.
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import app.rgbd.pipeline as rgbd_pipeline
from app.experiment import load_config
from app.rgbd.frontend.tracker import DirectVO
from app.rgbd.measurements import RgbdGroundTruth
from app.rgbd.open3d_peer import Open3DOdometry
from app.rgbd.slam_estimator import PoseGraphSLAM
from _every_key import changed_configs, validate_experiment

REPO = Path(__file__).resolve().parents[1]
SYNTHETIC_CONFIGS = ("rgbd_synthetic_short.yaml", "rgbd_synthetic_pose_graph_short.yaml",
                     "rgbd_synthetic_fr2_desk.yaml")

# Keys that only affect output: their change must leave every estimator input unchanged (checked).
OUTPUT_ONLY = {
    "experiment",                 # run-folder / report name
    "estimators.*.name",          # names the result in metrics.json and trajectories/<name>.tum
    "plots.trajectories",         # which figures are written
    "dataset.cache_dir",          # where renders are cached (the render itself is keyed by its config)
    "estimators.*.export_map",    # the TSDF map export of a pose graph's result (an output file)
}
OUTPUT_ONLY_PREFIXES = ("estimators.*.map.",)  # the TSDF map export's settings
# Tags with one value in their model (changing them switches the model): never reported as changed.
TAGS = {"family", "dataset.kind", "estimators.*.kind"}
# A ground-truth first pose that differs from the identity: the start pose with initialise_from_ground_truth.
FAKE_GT = RgbdGroundTruth(np.array([0.0]), np.array([[[0.0, -1.0, 0.0, 0.5], [1.0, 0.0, 0.0, 0.2],
                                                      [0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 0.0, 1.0]]]), True)


def _generic(key: str) -> str:
    """``estimators.3.alignment.levels`` -> ``estimators.*.alignment.levels`` (allow-lists)."""
    return re.sub(r"^estimators\.\d+\.", "estimators.*.", key)


def _output_only(generic: str) -> bool:
    return generic in OUTPUT_ONLY or generic.startswith(OUTPUT_ONLY_PREFIXES)


def _dump(model) -> Any:
    return None if model is None else model.model_dump(mode="json")


def _estimator_inputs(est) -> dict[str, Any]:
    """The objects an estimator's parts are given (see the module docstring)."""
    if isinstance(est, PoseGraphSLAM):
        return {"frontend": _estimator_inputs(est.vo), "backend": _dump(est.slam_cfg),
                "loop_alignment": _dump(est.loop_alignment)}
    start = None if est.T_w_c0 is None else est.T_w_c0.tolist()
    if isinstance(est, DirectVO):
        return {"alignment": _dump(est.cfg.alignment), "keyframes": _dump(est.cfg.keyframes),
                "tracking": _dump(est.tracking), "T_w_c0": start}
    if isinstance(est, Open3DOdometry):
        cfg = _dump(est.cfg)
        cfg.pop("name")
        return {"config": cfg, "T_w_c0": start}
    raise AssertionError(f"no input recorder for {type(est).__name__}")


def observe(cfg, make=None) -> str:
    """What the estimators and the renderer/loader receive for ``cfg``, as one canonical string."""
    make = make or rgbd_pipeline.make_rgbd_estimator
    T0 = rgbd_pipeline.start_pose(cfg, FAKE_GT)
    estimators = []
    for est_cfg in cfg.estimators:
        est = make(est_cfg, cfg, T0)
        estimators.append([type(est).__name__, _estimator_inputs(est)])
    ds = cfg.dataset
    dataset = {"render": _dump(ds.render), "trajectory": ds.trajectory,
               "load": _dump(rgbd_pipeline.synthetic_tum_config(ds, Path("/render"), ds.render.camera_model().K))}
    return json.dumps([estimators, dataset], sort_keys=True)


def _hand_alternative(key: str, raw: dict[str, Any]) -> Any:
    """A different valid value for a key the generic walk cannot vary (None: none here)."""
    generic = _generic(key)
    node: Any = raw
    for p in key.split(".")[:-1]:
        node = node[int(p)] if isinstance(node, list) else node[p]
    if generic == "dataset.trajectory":
        return "tum_rgbd/rgbd_dataset_freiburg1_xyz/groundtruth.txt" if node["trajectory"] == "builtin:orbit" \
            else "builtin:orbit"
    if generic == "dataset.render.scene.up":
        return [0.0, 0.0, 1.0]
    if generic == "dataset.render.scene.centre":
        return [0.1, 0.0, 0.0]
    if generic == "estimators.*.keyframes":
        return {"max_translation_m": 0.2, "max_rotation_deg": 7.0}
    if generic == "estimators.*.loop_alignment":
        return {**node["alignment"], "max_iterations": node["alignment"]["max_iterations"] + 5}
    if generic == "estimators.*.loop_closure.manual_pairs":
        return [[0, 1]] if node["manual_pairs"] != [[0, 1]] else [[0, 2]]
    if generic == "estimators.*.loop_closure.manual_stamps_s":
        return [[0.0, 1.0]] if node["manual_stamps_s"] != [[0.0, 1.0]] else [[0.0, 2.0]]
    if generic == "estimators.*.depth_registration":
        return {"mode": "shift", "shift_px": [1, 0]}
    return None


def _set(raw: dict[str, Any], key: str, value: Any) -> None:
    node: Any = raw
    parts = key.split(".")
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node[p]
    node[parts[-1]] = value


def _changes(cfg):
    """(key, changed config or None): the generic walk, with hand-picked values where it finds none."""
    for key, new in changed_configs(cfg, validate_experiment):
        if new is None:
            raw = cfg.model_dump(mode="json")
            alt = _hand_alternative(key, raw)
            if alt is not None:
                _set(raw, key, alt)
                new = validate_experiment(raw)
        yield key, new


def _walk(names, make=None) -> dict[str, list[tuple[str, str, str, str | None]]]:
    out = {}
    for name in names:
        cfg = load_config(REPO / "configs" / name)
        base = observe(cfg, make)
        out[name] = [(key, _generic(key), base, None if new is None else observe(new, make))
                     for key, new in _changes(cfg)]
    return out


@pytest.fixture(scope="module")
def walked():
    return _walk(SYNTHETIC_CONFIGS)


def _problems(walked) -> dict[str, list[str]]:
    vacuous, not_output_only, unvaried = [], [], []
    for name, rows in walked.items():
        for key, generic, base, changed in rows:
            if changed is None:
                if generic not in TAGS and not _output_only(generic):
                    unvaried.append(f"{name}: {key}")
            elif _output_only(generic):
                if changed != base:
                    not_output_only.append(f"{name}: {key}")
            elif changed == base:
                vacuous.append(f"{name}: {key}")
    return {"keys whose change reaches no estimator": vacuous,
            "allow-listed output keys that change estimator inputs": not_output_only,
            "keys without a different valid value": unvaried}


def test_the_walk_covers_every_section(walked):
    """The walk is not vacuous: every section of each config is walked, and the pose-graph configs reach
    the back end's keys."""
    for name, rows in walked.items():
        sections = {r[0].split(".")[0] for r in rows}
        assert {"experiment", "dataset", "keyframes", "estimators", "initialise_from_ground_truth",
                "plots"} <= sections, name
    pg_keys = {r[1] for r in walked["rgbd_synthetic_pose_graph_short.yaml"]}
    for k in ("estimators.*.pgo.robust_kernel", "estimators.*.pgo.gauss_newton.max_iterations",
              "estimators.*.pgo.isam2.relinearize_threshold", "estimators.*.pgo.gtsam_lm.max_iterations",
              "estimators.*.loop_closure.odometry_cov_scale", "estimators.*.lost_edge_var",
              "estimators.*.loop_alignment", "dataset.render.sensor.depth_noise_k_per_m"):
        assert k in pg_keys, k
    assert len(walked["rgbd_synthetic_fr2_desk.yaml"]) > 500


def test_every_key_changes_what_the_estimators_receive(walked):
    problems = _problems(walked)
    assert not any(problems.values()), problems


def test_control_a_key_the_pipeline_drops_is_caught():
    """The same walk with a pipeline that builds every pose graph with a fixed lost-edge variance (the
    key accepted and ignored) reports exactly that key, once per pose-graph estimator."""
    real = rgbd_pipeline.make_rgbd_estimator

    def dropping(est_cfg, exp, T_w_c0=None):
        if est_cfg.kind.startswith("pose_graph"):
            est_cfg = est_cfg.model_copy(update={"lost_edge_var": 1.0})
        return real(est_cfg, exp, T_w_c0)

    problems = _problems(_walk(["rgbd_synthetic_pose_graph_short.yaml"], dropping))
    n_pose_graphs = 5  # the pose-graph estimators of configs/rgbd_synthetic_pose_graph_short.yaml
    assert problems["keys whose change reaches no estimator"] == [
        f"rgbd_synthetic_pose_graph_short.yaml: estimators.{i}.lost_edge_var" for i in range(1, 1 + n_pose_graphs)]
    assert not problems["allow-listed output keys that change estimator inputs"]


def test_pgo_solver_is_the_kind():
    """What used to be overwritten is not a key: each pose-graph kind's back end runs its own solver with
    its own section, whatever the other kinds' defaults."""
    cfg = load_config(REPO / "configs" / "rgbd_synthetic_pose_graph_short.yaml")
    solvers = {}
    for est_cfg in cfg.estimators[1:]:
        est = rgbd_pipeline.make_rgbd_estimator(est_cfg, cfg)
        solvers[est_cfg.kind] = est.slam_cfg.pgo.solver
        assert not hasattr(est_cfg.pgo, "solver")
    assert solvers == {"pose_graph_gn": "gauss-newton", "pose_graph_gtsam_lm": "gtsam-lm",
                       "pose_graph_isam2": "gtsam-isam2"}
    isam = next(c for c in cfg.estimators if c.kind == "pose_graph_isam2")
    tuned = isam.model_copy(update={"pgo": isam.pgo.model_copy(update={"isam2": isam.pgo.isam2.model_copy(
        update={"relinearize_threshold": 0.001})})})
    assert rgbd_pipeline.make_rgbd_estimator(tuned, cfg).slam_cfg.pgo.isam2.relinearize_threshold == 0.001
