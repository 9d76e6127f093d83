"""SE(3) pose graph: data structure, g2o / GTSAM-text I/O, conversion to and from GTSAM.

Conventions:
- ``poses[id]`` is ``T_w_i`` (4x4), ``PoseEdge.Z_ij`` is ``T_i_j`` measured (pose of j in i's frame).
- ``PoseEdge.information`` is 6x6 in OUR tangent order ``[v; w]`` (translation first) for the residual
  ``r = log(Z_ij^-1 T_i^-1 T_j)``. GTSAM's Pose3 tangent order is ``[w; v]``: :func:`to_gtsam`
  reorders (``P^T Omega P``), :func:`from_gtsam` reorders back.
- File formats (as ``gtsam.readG2o(file, is3D=True)`` reads them, so errors compare with GTSAM's):
  ``VERTEX_SE3:QUAT id x y z qx qy qz qw`` and ``EDGE_SE3:QUAT i j x y z qx qy qz qw`` + 21 upper-
  triangular information entries in g2o order ``[t; r]`` (= our ``[v; w]``, used as is);
  ``VERTEX3 id x y z roll pitch yaw`` / ``EDGE3 i j x y z roll pitch yaw`` + 21 entries, rotation
  ``Rz(yaw) Ry(pitch) Rx(roll)``, information in GTSAM order ``[w; v]`` (gtsam uses it unchanged;
  checked against gtsam 4.3 on sphere2500.txt in tests). ``FIX id`` sets the gauge pose.
  g2o's own rotation error is the quaternion's vector part (~theta/2); like GTSAM we use the
  information unscaled on the rotation log.
- A file without vertices (sphere2500.txt) is initialised by chaining odometry edges (j = i + 1), then
  any remaining pose by a breadth-first walk over the other edges.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field

from app.core.config import StrictModel
from app.core.errors import DataError
from app.core.parsing import parse_float, parse_int, read_text
from factors.between import between_residuals
from factors.gtsam_adapters import between_factor, pose3, pose_matrix, prior_factor, reorder_vw_wv
from factors.se3 import inv_se3, quaternion_to_rotation, rotation_to_quaternion

# Quaternions in files are normalised; a norm this far from 1 means a malformed line, not rounding.
QUAT_NORM_TOL = 1e-2
# Information matrices must be symmetric positive definite; smallest eigenvalue relative to largest.
INFO_MIN_REL_EIG = 1e-14


@dataclass
class PoseEdge:
    i: int
    j: int
    Z_ij: np.ndarray  # 4x4, T_i_j
    information: np.ndarray  # 6x6, [v; w] order
    kind: str = "odometry"  # "odometry" | "loop" (informational)
    line: int | None = None  # line in the file it was read from


@dataclass
class PoseGraph:
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    edges: list[PoseEdge] = field(default_factory=list)
    gauge_id: int | None = None  # the fixed pose; None -> the smallest id

    @property
    def fixed_id(self) -> int:
        if self.gauge_id is not None:
            return self.gauge_id
        return min(self.poses)

    def add_pose(self, pose_id: int, T_w_i: np.ndarray) -> None:
        self.poses[int(pose_id)] = np.asarray(T_w_i, dtype=float).copy()

    def add_edge(self, i: int, j: int, Z_ij: np.ndarray, information: np.ndarray,
                 kind: str = "odometry") -> None:
        self.edges.append(PoseEdge(int(i), int(j), np.asarray(Z_ij, float).copy(),
                                   np.asarray(information, float).copy(), kind))

    def copy(self) -> "PoseGraph":
        return PoseGraph({k: v.copy() for k, v in self.poses.items()},
                         [PoseEdge(e.i, e.j, e.Z_ij.copy(), e.information.copy(), e.kind)
                          for e in self.edges], self.gauge_id)

    def ids(self) -> list[int]:
        return sorted(self.poses)

    def pose_array(self, ids: list[int] | None = None) -> np.ndarray:
        ids = self.ids() if ids is None else ids
        return np.stack([self.poses[k] for k in ids])

    def edge_arrays(self, ids: list[int] | None = None):
        """(idx_i, idx_j, Z (E,4,4), Omega (E,6,6)) with indices into ``ids`` (default sorted ids)."""
        ids = self.ids() if ids is None else ids
        index = {k: n for n, k in enumerate(ids)}
        ii = np.array([index[e.i] for e in self.edges], dtype=np.int64)
        jj = np.array([index[e.j] for e in self.edges], dtype=np.int64)
        Z = np.stack([e.Z_ij for e in self.edges]) if self.edges else np.zeros((0, 4, 4))
        Om = np.stack([e.information for e in self.edges]) if self.edges else np.zeros((0, 6, 6))
        return ii, jj, Z, Om

    def error(self) -> float:
        """0.5 * sum r^T Omega r over all edges (GTSAM's ``graph.error`` without the gauge prior)."""
        return error_of(self, self.pose_array())

    def initialise_by_chaining(self) -> None:
        """Give every pose without an estimate one, by composing edges from the poses that have one."""
        if not self.edges:
            return
        ids_all = sorted({e.i for e in self.edges} | {e.j for e in self.edges} | set(self.poses))
        if not self.poses:
            root = self.gauge_id if self.gauge_id is not None else ids_all[0]
            self.poses[root] = np.eye(4)
        # odometry first (file order of i), as the GTSAM examples do
        for e in sorted((e for e in self.edges if e.j == e.i + 1), key=lambda e: e.i):
            if e.i in self.poses and e.j not in self.poses:
                self.poses[e.j] = self.poses[e.i] @ e.Z_ij
        if all(k in self.poses for k in ids_all):  # the odometry chain reached every pose
            return
        inv = inv_se3(np.stack([e.Z_ij for e in self.edges]))  # batched: one call, not one per edge
        adj: dict[int, list[tuple[int, np.ndarray]]] = {}
        for e, Z_inv in zip(self.edges, inv):
            adj.setdefault(e.i, []).append((e.j, e.Z_ij))
            adj.setdefault(e.j, []).append((e.i, Z_inv))
        queue = deque(self.poses)
        while queue:
            a = queue.popleft()
            for b, T_ab in adj.get(a, []):
                if b not in self.poses:
                    self.poses[b] = self.poses[a] @ T_ab
                    queue.append(b)
        missing = [k for k in ids_all if k not in self.poses]
        if missing:
            raise DataError("<pose graph>", f"poses {missing[:5]} are not connected to pose {ids_all[0]}")


def error_of(graph: PoseGraph, poses: np.ndarray, ids: list[int] | None = None) -> float:
    ii, jj, Z, Om = graph.edge_arrays(ids)
    if len(ii) == 0:
        return 0.0
    r = between_residuals(poses[ii], poses[jj], Z)
    return 0.5 * float(np.einsum("ni,nij,nj->", r, Om, r))


# ----------------------------------------------------------------------------------------- files

_UPPER = [(a, b) for a in range(6) for b in range(a, 6)]


def _info_from_upper(vals: list[float]) -> np.ndarray:
    M = np.zeros((6, 6))
    for (a, b), x in zip(_UPPER, vals):
        M[a, b] = x
        M[b, a] = x
    return M


def _rpy_to_rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                              np.cos(yaw), np.sin(yaw))
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def _pose(t, R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


_TOKENS = {"VERTEX_SE3:QUAT": 9, "EDGE_SE3:QUAT": 31, "VERTEX3": 8, "EDGE3": 30, "FIX": 2}


# characters of the numbers the line reader accepts (app.core.parsing): no letters but e/E, so no nan/inf,
# no '_' digit grouping, no non-ASCII digits; a malformed token over these (``1.2.3``, ``1e``) is
# rejected by float() / int() and sends the file to the line reader
_NOT_FLOAT_CHARS = str.maketrans("", "", "0123456789+-.eE ")
_NOT_INT_CHARS = str.maketrans("", "", "0123456789+- ")


class _SlowPath(Exception):
    """The vectorised reader found something to report: the line-by-line reader names file and line."""


def _rotation_rpy_batched(rpy: np.ndarray) -> np.ndarray:
    cr, sr = np.cos(rpy[:, 0]), np.sin(rpy[:, 0])
    cp, sp = np.cos(rpy[:, 1]), np.sin(rpy[:, 1])
    cy, sy = np.cos(rpy[:, 2]), np.sin(rpy[:, 2])
    R = np.empty((len(rpy), 3, 3))  # Rz(yaw) Ry(pitch) Rx(roll), as _rpy_to_rotation
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = -sp, cp * sr, cp * cr
    return R


def _read_graph_vectorised(path: Path, lines: list[str]) -> PoseGraph:
    """All records of one kind parsed at once (numpy); raises _SlowPath on anything to report."""
    by_tag: dict[str, list[tuple[int, list[str]]]] = {}
    for lineno, line in enumerate(lines, start=1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        if tok[0] not in _TOKENS or len(tok) != _TOKENS[tok[0]]:
            raise _SlowPath
        by_tag.setdefault(tok[0], []).append((lineno, tok))
    graph = PoseGraph()
    vertices: list[tuple[int, int, np.ndarray]] = []  # (line, id, T)
    edges: list[tuple[int, int, int, np.ndarray, np.ndarray]] = []  # (line, i, j, Z, information)
    for tag, recs in by_tag.items():
        n_ids = 2 if tag.startswith("EDGE") else 1
        id_text = " ".join(" ".join(t[1:1 + n_ids]) for _, t in recs)
        if id_text.translate(_NOT_INT_CHARS):
            raise _SlowPath
        try:
            ids = np.array([int(x) for x in id_text.split()], dtype=np.int64).reshape(len(recs), n_ids)
        except (ValueError, OverflowError):
            raise _SlowPath from None
        if tag == "FIX":
            graph.gauge_id = int(ids[-1, 0])
            continue
        num_text = " ".join(" ".join(t[1 + n_ids:]) for _, t in recs)
        if num_text.translate(_NOT_FLOAT_CHARS):
            raise _SlowPath
        try:
            nums = np.array(num_text.split(), dtype=float).reshape(len(recs), -1)
        except ValueError:
            raise _SlowPath from None
        if not np.isfinite(nums).all():
            raise _SlowPath
        T = np.tile(np.eye(4), (len(recs), 1, 1))
        T[:, :3, 3] = nums[:, :3]
        if tag.endswith(":QUAT"):
            q = nums[:, 3:7]
            if (np.abs(np.linalg.norm(q, axis=1) - 1.0) > QUAT_NORM_TOL).any():
                raise _SlowPath
            T[:, :3, :3] = quaternion_to_rotation(q)
            info_vals = nums[:, 7:]
        else:
            T[:, :3, :3] = _rotation_rpy_batched(nums[:, 3:6])
            info_vals = nums[:, 6:]
        lineno = [ln for ln, _ in recs]
        if tag.startswith("VERTEX"):
            vertices += [(ln, int(k), T[n]) for n, (ln, k) in enumerate(zip(lineno, ids[:, 0]))]
            continue
        info = np.zeros((len(recs), 6, 6))
        a, b = np.array(_UPPER).T
        info[:, a, b] = info_vals
        info[:, b, a] = info_vals
        if tag == "EDGE3":
            info = reorder_vw_wv(info)  # file holds GTSAM order [w; v]
        eig = np.linalg.eigvalsh(info)
        if (not np.isfinite(eig).all() or (eig[:, 0] <= INFO_MIN_REL_EIG * np.maximum(eig[:, -1], 0.0)).any()
                or (eig[:, -1] <= 0).any() or (ids[:, 0] == ids[:, 1]).any()):
            raise _SlowPath
        edges += [(ln, int(i), int(j), T[n], info[n]) for n, (ln, (i, j)) in enumerate(zip(lineno, ids))]
    vertices.sort(key=lambda v: v[0])  # file order, as the line reader adds them
    for _, k, T in vertices:
        if k in graph.poses:
            raise _SlowPath  # duplicate vertex
        graph.add_pose(k, T)
    edges.sort(key=lambda e: e[0])
    for ln, i, j, Z, info in edges:
        graph.edges.append(PoseEdge(i, j, Z, info, "odometry" if abs(j - i) == 1 else "loop"))
        graph.edges[-1].line = ln
    return graph


def read_graph(path: str | Path) -> PoseGraph:
    """Read a g2o / GTSAM-text 3-D pose graph; DataError(path, msg, line) on any malformed line.

    All records of a kind are parsed at once (numpy: sphere2500.txt in ~0.1 s instead of ~0.9 s);
    anything that file would be reported for sends it through the line-by-line reader, which
    raises the same file:line error as always."""
    path = Path(path)
    lines = read_text(path, "pose graph file").splitlines()
    try:
        graph = _read_graph_vectorised(path, lines)
    except _SlowPath:
        graph = _read_graph_lines(path, lines)
    return _finish(graph, path)


def _read_graph_lines(path: Path, lines: list[str]) -> PoseGraph:
    """The line-by-line reader: every check with the file:line of the first bad record."""
    graph = PoseGraph()
    for lineno, line in enumerate(lines, start=1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        tag = tok[0]
        if tag not in _TOKENS:
            raise DataError(path, f"unsupported record {tag!r} (expected one of "
                                  f"{', '.join(_TOKENS)})", lineno)
        if len(tok) != _TOKENS[tag]:
            raise DataError(path, f"{tag} needs {_TOKENS[tag] - 1} fields, got {len(tok) - 1}",
                            lineno)
        n_ids = 2 if tag.startswith("EDGE") else 1
        ids = [parse_int(t, path, lineno, f"{tag} id") for t in tok[1:1 + n_ids]]
        nums = [parse_float(t, path, lineno, f"{tag} field {n}") for n, t in enumerate(tok[1 + n_ids:],
                                                                                     start=1 + n_ids)]
        if tag == "FIX":
            graph.gauge_id = ids[0]
            continue
        if tag.endswith(":QUAT"):
            q = np.array(nums[3:7])
            if abs(np.linalg.norm(q) - 1.0) > QUAT_NORM_TOL:
                raise DataError(path, f"quaternion norm {np.linalg.norm(q):.4f} is not 1", lineno)
            T = _pose(nums[:3], quaternion_to_rotation(q))
            info_vals = nums[7:]
        else:
            T = _pose(nums[:3], _rpy_to_rotation(*nums[3:6]))
            info_vals = nums[6:]
        if tag.startswith("VERTEX"):
            if ids[0] in graph.poses:
                raise DataError(path, f"duplicate vertex {ids[0]}", lineno)
            graph.add_pose(ids[0], T)
            continue
        info = _info_from_upper(info_vals)
        if tag == "EDGE3":
            info = reorder_vw_wv(info)  # file holds GTSAM order [w; v]
        eig = np.linalg.eigvalsh(info)
        if not np.all(np.isfinite(eig)):  # finite entries whose products overflow (1e300)
            raise DataError(path, f"information matrix of edge {ids[0]}-{ids[1]} overflows (entries up to "
                                  f"{np.max(np.abs(info)):.3g})", lineno)
        if eig[0] <= INFO_MIN_REL_EIG * max(eig[-1], 0.0) or eig[-1] <= 0:
            raise DataError(path, f"information matrix of edge {ids[0]}-{ids[1]} is not "
                                  f"positive definite (eigenvalues {eig.min():.3g}..{eig.max():.3g})",
                            lineno)
        if ids[0] == ids[1]:
            raise DataError(path, f"edge from pose {ids[0]} to itself", lineno)
        kind = "odometry" if abs(ids[1] - ids[0]) == 1 else "loop"
        graph.add_edge(ids[0], ids[1], T, info, kind)
        graph.edges[-1].line = lineno
    return graph


def _finish(graph: PoseGraph, path: Path) -> PoseGraph:
    """Checks across records, then initial poses for the vertices the file does not give."""
    if not graph.edges and not graph.poses:
        raise DataError(path, "no VERTEX/EDGE records")
    if graph.poses:
        for e in graph.edges:
            for k in (e.i, e.j):
                if k not in graph.poses:
                    raise DataError(path, f"edge {e.i}-{e.j} refers to undefined vertex {k}",
                                    e.line)
    graph.initialise_by_chaining()
    if graph.gauge_id is not None and graph.gauge_id not in graph.poses:
        raise DataError(path, f"FIX refers to undefined vertex {graph.gauge_id}")
    return graph


def write_g2o(graph: PoseGraph, path: str | Path) -> Path:
    """Write VERTEX_SE3:QUAT / EDGE_SE3:QUAT (information in g2o order [t; r] = ours), readable by
    :func:`read_graph` and by ``gtsam.readG2o(path, True)``."""
    path = Path(path)
    ids = graph.ids()
    lines = []
    q_all = rotation_to_quaternion(graph.pose_array(ids)[:, :3, :3]) if ids else []
    for k, q in zip(ids, q_all):
        t = graph.poses[k][:3, 3]
        lines.append("VERTEX_SE3:QUAT %d %s" % (k, " ".join("%.12g" % x for x in (*t, *q))))
    if graph.edges:
        qe = rotation_to_quaternion(np.stack([e.Z_ij[:3, :3] for e in graph.edges]))
        for e, q in zip(graph.edges, qe):
            vals = [*e.Z_ij[:3, 3], *q] + [e.information[a, b] for a, b in _UPPER]
            lines.append("EDGE_SE3:QUAT %d %d %s" % (e.i, e.j, " ".join("%.12g" % x for x in vals)))
    if graph.gauge_id is not None:
        lines.append(f"FIX {graph.gauge_id}")
    path.write_text("\n".join(lines) + "\n")
    return path


def resolve_graph_path(spec: str) -> Path:
    """``gtsam:NAME`` -> gtsam.findExampleDataFile(NAME); otherwise a path."""
    if spec.startswith("gtsam:"):
        import gtsam

        name = spec[len("gtsam:"):]
        try:
            return Path(gtsam.findExampleDataFile(name))
        except (FileNotFoundError, RuntimeError, IndexError, ValueError) as exc:
            raise DataError(spec, f"gtsam example data file not found ({exc})") from None
    return Path(spec)


# ----------------------------------------------------------------------------------------- GTSAM

# Sigma of the gauge prior GTSAM gets (ours removes the pose from the unknowns instead); with this
# the prior's error contribution is < 1e-10 at any optimum we compare.
GAUGE_PRIOR_SIGMA = 1e-6


# The robust-kernel settings, defined once: `pgo.robust_*` (PGOConfig, the live keys) and the solver sections'
# own robust_* (SolverRobustKeys, replaced by pgo.robust_* inside a `pgo` section) share types, defaults, bounds.
RobustKernelName = Literal["none", "huber", "cauchy"]
RobustEdges = Literal["loops", "all"]
RobustThreshold = Annotated[float, Field(gt=0.0)]
ROBUST_KERNEL_DEFAULT: RobustKernelName = "none"
# Huber's constant for 95 % efficiency on Gaussian residuals, in units of the Mahalanobis distance d
ROBUST_THRESHOLD_DEFAULT = 1.345
ROBUST_ON_DEFAULT: RobustEdges = "loops"
ROBUST_KEYS = ("robust_kernel", "robust_threshold", "robust_on")


class SolverRobustKeys(StrictModel):
    """The robust_* keys of a solver section (Gauss-Newton, GTSAM LM, iSAM2), for a solver called on its own;
    inside a `pgo` section `pgo.robust_*` replaces them (:func:`robust_settings`)."""

    robust_kernel: RobustKernelName = Field(
        ROBUST_KERNEL_DEFAULT, description="Robust loss: 'none', 'huber' or 'cauchy' (GTSAM's mEstimator losses; our "
        "Gauss-Newton applies them by IRLS). Inside a `pgo` section this is replaced by `pgo.robust_kernel`.")
    robust_threshold: RobustThreshold = Field(
        ROBUST_THRESHOLD_DEFAULT, description="Kernel parameter k in units of the Mahalanobis distance d "
        "(dimensionless), the same for every solver; replaced by `pgo.robust_threshold` inside a `pgo` section.")
    robust_on: RobustEdges = Field(
        ROBUST_ON_DEFAULT, description="Edges the kernel applies to: 'loops' = loop closures only (odometry stays "
        "Gaussian, so a wrong closure cannot drag consistent odometry along), 'all' = every edge; replaced by "
        "`pgo.robust_on` inside a `pgo` section.")


def robust_settings(cfg: Any) -> dict[str, Any]:
    """``cfg``'s robust_* values (a PGOConfig or a solver section), as a ``model_copy(update=...)`` for a solver
    section."""
    return {k: getattr(cfg, k) for k in ROBUST_KEYS}


def robust_applies(kind: str, robust_on: str) -> bool:
    """Whether a robust kernel set for ``robust_on`` ("all" | "loops") applies to an edge of ``kind``."""
    return robust_on == "all" or kind == "loop"


def edge_factor(e: PoseEdge, robust=None, robust_on: str = "all"):
    """``BetweenFactorPose3`` of one edge (information reordered to GTSAM's [w; v]); ``robust`` (an
    ``mEstimator``) wraps it if :func:`robust_applies` to the edge."""
    use = robust if robust is not None and robust_applies(e.kind, robust_on) else None
    return between_factor(e.i, e.j, e.Z_ij, e.information, use)


def gauge_prior(k: int, T: np.ndarray):
    """The tight ``PriorFactorPose3`` that fixes the gauge pose for GTSAM."""
    return prior_factor(k, T, GAUGE_PRIOR_SIGMA)


def to_gtsam(graph: PoseGraph, with_prior: bool = True, robust=None, robust_on: str = "all"):
    """(NonlinearFactorGraph, Values) with BetweenFactorPose3 per edge (+ PriorFactorPose3 gauge).

    ``robust``: an optional ``gtsam.noiseModel.mEstimator`` base applied to the between factors of
    ``robust_on`` ("all" edges, or only "loops": edges of kind "loop").
    """
    import gtsam

    fg = gtsam.NonlinearFactorGraph()
    for e in graph.edges:
        fg.add(edge_factor(e, robust, robust_on))
    if with_prior:
        k = graph.fixed_id
        fg.add(gauge_prior(k, graph.poses[k]))
    values = gtsam.Values()
    for k, T in graph.poses.items():
        values.insert(k, pose3(T))
    return fg, values


def values_to_poses(values, ids) -> dict[int, np.ndarray]:
    return {k: pose_matrix(values.atPose3(k)) for k in ids}


def from_gtsam(fg, values) -> PoseGraph:
    """PoseGraph from BetweenFactorPose3 factors (Gaussian noise) and Pose3 values."""
    import gtsam

    graph = PoseGraph()
    for k in values.keys():
        graph.add_pose(int(k), pose_matrix(values.atPose3(k)))
    for n in range(fg.size()):
        f = fg.at(n)
        if not isinstance(f, gtsam.BetweenFactorPose3):
            continue
        a, b = f.keys()
        R = f.noiseModel().R()
        graph.add_edge(int(a), int(b), pose_matrix(f.measured()), reorder_vw_wv(R.T @ R),
                       "odometry" if abs(int(b) - int(a)) == 1 else "loop")
    return graph
