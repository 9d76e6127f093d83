"""Pose-graph back end: Jacobians, our Gauss-Newton vs GTSAM, file I/O, loop closure."""
from __future__ import annotations

import json
from dataclasses import dataclass

import gtsam
import numpy as np
import pytest

from app.rgbd.backend import gtsam_solver as gtsam_pgo, loop_closure as lc
from app.rgbd.backend.gauss_newton import GaussNewtonConfig, optimise
from app.rgbd.backend.optimise import KeyframeConstraint, PGOConfig, optimise_keyframe_graph
from app.rgbd.backend.graph import PoseGraph, error_of, read_graph, to_gtsam, write_g2o
from app.core.errors import DataError
from factors import between as pgm
from factors import se3

# Central differences with h = 1e-6: truncation O(h^2) ~ 1e-12, rounding ~ 1e-16 / h ~ 1e-10.
NUM_JAC_STEP = 1e-6
NUM_JAC_TOL = 1e-6
# The first-order J_r^-1 ~ I + ad(r)/2 drops O(|r|^2) terms: with |r| ~ 0.05 that is ~ 3e-3.
FIRST_ORDER_JAC_TOL = 5e-3
# Both optimisers converged tightly on the same convex-enough problem: errors agree to this
# relative tolerance, poses to this absolute one (m, and rotation-matrix entries).
SAME_OPTIMUM_REL_ERR = 1e-6
SAME_OPTIMUM_POSE_TOL = 1e-5
# iSAM2 with a few settling updates is not fully converged: within this of batch LM.
ISAM2_REL_ERR = 1e-3
TIGHT_GN = GaussNewtonConfig(rel_error_tol=1e-14, abs_decrease_tol=1e-12, step_tol=1e-12,
                             max_iterations=200)
TIGHT_LM = gtsam_pgo.GtsamLMConfig(rel_error_tol=1e-14, abs_error_tol=1e-12, max_iterations=200)


def _rand_pose(rng, t_scale=1.0, r_scale=1.0):
    return se3.exp_se3(np.r_[rng.normal(size=3) * t_scale, rng.normal(size=3) * r_scale])


def _noise(rng, sigma_t, sigma_r):
    return se3.exp_se3(np.r_[rng.normal(size=3) * sigma_t, rng.normal(size=3) * sigma_r])


def _info(sigma_t, sigma_r):
    return np.diag([1 / sigma_t**2] * 3 + [1 / sigma_r**2] * 3)


# ---------------------------------------------------------------------------- between factor


@pytest.mark.parametrize("mode,tol,err_scale", [("exact", NUM_JAC_TOL, 0.5),
                                                ("first_order", FIRST_ORDER_JAC_TOL, 0.05)])
def test_between_jacobians_vs_central_differences(mode, tol, err_scale):
    rng = np.random.default_rng(5)
    for _ in range(5):
        T_i, T_j = _rand_pose(rng), _rand_pose(rng)
        # measurement close to T_i^-1 T_j up to err_scale, so |r| ~ err_scale
        Z = se3.inv_se3(T_i) @ T_j @ _noise(rng, err_scale, err_scale)
        r, Ji, Jj = pgm.between_residuals_and_jacobians(T_i[None], T_j[None], Z[None], mode)
        for T_which, J in (("i", Ji[0]), ("j", Jj[0])):
            num = np.zeros((6, 6))
            for a in range(6):
                d = np.zeros(6)
                d[a] = NUM_JAC_STEP
                vals = []
                for s in (+1, -1):
                    Ti, Tj = T_i, T_j
                    if T_which == "i":
                        Ti = se3.exp_se3(s * d) @ T_i
                    else:
                        Tj = se3.exp_se3(s * d) @ T_j
                    vals.append(pgm.between_residuals(Ti[None], Tj[None], Z[None])[0])
                num[:, a] = (vals[0] - vals[1]) / (2 * NUM_JAC_STEP)
            np.testing.assert_allclose(J, num, atol=tol, err_msg=f"{mode} J_{T_which}")


@pytest.mark.parametrize("mode", ["exact", "first_order"])
def test_jacobian_of_i_is_minus_that_of_j(mode):
    # the optimiser's normal equations use Hii = Hjj = -Hij (gauss_newton._Problem.edge_blocks)
    rng = np.random.default_rng(5)
    Ti, Tj, Z = (np.stack([_rand_pose(rng) for _ in range(4)]) for _ in range(3))
    _, Ji, Jj = pgm.between_residuals_and_jacobians(Ti, Tj, Z, mode)
    np.testing.assert_array_equal(Ji, -Jj)


def test_error_matches_gtsam_graph_error():
    rng = np.random.default_rng(6)
    g = _random_graph(rng, n=8, loops=4)
    fg, values = to_gtsam(g, with_prior=False)
    assert error_of(g, g.pose_array()) == pytest.approx(fg.error(values), rel=1e-12)


# ----------------------------------------------------------------------------- optimisers


def _random_graph(rng, n=12, loops=5, sigma_t=0.05, sigma_r=0.02, init_t=0.3, init_r=0.1):
    truth = [np.eye(4)]
    for _ in range(n - 1):
        truth.append(truth[-1] @ se3.exp_se3(np.r_[1.0, 0.2 * rng.normal(size=2),
                                                   0.3 * rng.normal(size=3)]))
    g = PoseGraph(gauge_id=0)
    full = np.array([[1, 0.1, 0, 0.02, 0, 0], [0.1, 2, 0, 0, 0, 0], [0, 0, 1, 0, 0.01, 0],
                     [0.02, 0, 0, 1, 0, 0], [0, 0, 0.01, 0, 1, 0], [0, 0, 0, 0, 0, 1.0]])
    info = _info(sigma_t, sigma_r) * 0.5 + np.diag(np.sqrt(np.diag(_info(sigma_t, sigma_r)))) \
        @ (full - np.eye(6)) @ np.diag(np.sqrt(np.diag(_info(sigma_t, sigma_r)))) * 0.2
    pairs = [(k, k + 1) for k in range(n - 1)]
    while len(pairs) < n - 1 + loops:
        a, b = sorted(rng.choice(n, size=2, replace=False))
        if b - a > 1 and (a, b) not in pairs:
            pairs.append((int(a), int(b)))
    for a, b in pairs:
        Z = se3.inv_se3(truth[a]) @ truth[b] @ _noise(rng, sigma_t, sigma_r)
        g.add_edge(a, b, Z, info)
    for k, T in enumerate(truth):
        g.add_pose(k, T if k == 0 else _noise(rng, init_t, init_r) @ T)
    return g


def _assert_same_poses(pa, pb, tol):
    for k in pa:
        np.testing.assert_allclose(pa[k], pb[k], atol=tol, err_msg=f"pose {k}")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gauss_newton_matches_gtsam_lm_on_random_graphs(seed):
    g = _random_graph(np.random.default_rng(seed))
    ours = optimise(g, TIGHT_GN)
    ref = gtsam_pgo.optimise_lm(g, TIGHT_LM)
    assert ours.converged
    assert ours.initial_error == pytest.approx(ref.initial_error, rel=1e-12)
    assert ours.final_error < 0.1 * ours.initial_error  # it actually optimised something
    assert ours.final_error == pytest.approx(ref.final_error, rel=SAME_OPTIMUM_REL_ERR)
    _assert_same_poses(ours.poses, ref.poses, SAME_OPTIMUM_POSE_TOL)
    np.testing.assert_array_equal(ours.poses[0], g.poses[0])  # gauge exactly fixed


def test_first_order_jacobians_reach_the_same_optimum():
    g = _random_graph(np.random.default_rng(7))
    exact = optimise(g, TIGHT_GN)
    approx = optimise(g, TIGHT_GN.model_copy(update={"jacobian_mode": "first_order"}))
    assert approx.final_error == pytest.approx(exact.final_error, rel=SAME_OPTIMUM_REL_ERR)


def test_gauss_newton_matches_gtsam_on_pose3example():
    g = read_graph(gtsam.findExampleDataFile("pose3example.txt"))
    ours = optimise(g, TIGHT_GN)
    ref = gtsam_pgo.optimise_lm(g, TIGHT_LM)
    fg, _ = gtsam.readG2o(gtsam.findExampleDataFile("pose3example.txt"), True)
    vals = gtsam.Values()
    for k, T in ours.poses.items():
        vals.insert(k, gtsam.Pose3(T))
    assert fg.error(vals) == pytest.approx(ours.final_error, rel=1e-10)  # gtsam's own reader
    assert ours.final_error == pytest.approx(ref.final_error, rel=SAME_OPTIMUM_REL_ERR)
    _assert_same_poses(ours.poses, ref.poses, SAME_OPTIMUM_POSE_TOL)


def test_isam2_close_to_batch():
    g = _random_graph(np.random.default_rng(8))
    inc = gtsam_pgo.optimise_isam2(g)
    ref = gtsam_pgo.optimise_lm(g, TIGHT_LM)
    assert inc.final_error == pytest.approx(ref.final_error, rel=ISAM2_REL_ERR)


# Block Cholesky vs a dense solve of the same 60x60 system: condition number ~1e3, so the two
# agree to ~1e-16 * 1e3; 1e-10 relative leaves room for summation order.
BLOCK_CHOLESKY_REL_TOL = 1e-10


def _random_block_system(rng, n, edges, fixed=0):
    """Random SPD normal equations of a block graph: per edge random Jacobians J_i, J_j and an SPD
    information matrix; returns (fi, fj, Hii, Hij, Hjj, dense H over the free blocks)."""
    ii = rng.integers(0, n, size=edges)
    jj = (ii + rng.integers(1, n, size=edges)) % n
    ii, jj = np.r_[np.arange(n - 1), ii], np.r_[np.arange(1, n), jj]  # a chain keeps H positive definite
    Ji, Jj = rng.normal(size=(len(ii), 6, 6)), rng.normal(size=(len(ii), 6, 6))
    A = rng.normal(size=(len(ii), 6, 6))
    Om = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(6)
    Hii = np.swapaxes(Ji, 1, 2) @ Om @ Ji
    Hij = np.swapaxes(Ji, 1, 2) @ Om @ Jj
    Hjj = np.swapaxes(Jj, 1, 2) @ Om @ Jj
    order = rng.permutation(n - 1)  # an arbitrary elimination order of the free blocks
    pos = np.full(n, -1)
    pos[np.arange(n) != fixed] = order
    fi, fj = pos[ii], pos[jj]
    H = np.zeros((6 * (n - 1), 6 * (n - 1)))
    for e in range(len(ii)):  # dense assembly entry by entry: a different path from the block storage
        for a, b, blk in ((fi[e], fi[e], Hii[e]), (fi[e], fj[e], Hij[e]), (fj[e], fi[e], Hij[e].T),
                          (fj[e], fj[e], Hjj[e])):
            if a >= 0 and b >= 0:
                H[6 * a:6 * a + 6, 6 * b:6 * b + 6] += blk
    return fi, fj, Hii, Hij, Hjj, H


def test_block_cholesky_solves_like_a_dense_solver():
    from app.rgbd.backend.block_cholesky import BlockCholesky

    rng = np.random.default_rng(31)
    fi, fj, Hii, Hij, Hjj, H = _random_block_system(rng, n=11, edges=12)
    chol = BlockCholesky(10, fi, fj)
    widths = np.diff(chol.sn_start)
    assert (widths == 1).any() and (widths > 1).any()  # both kernels: single columns and dense panels
    V = chol.assemble(Hii, Hij, Hjj)
    np.testing.assert_allclose(chol.diagonal(V), np.diag(H), rtol=1e-12)
    rhs = rng.normal(size=60)
    chol.factorise(V)
    x = chol.solve(rhs)
    expected = np.linalg.solve(H, rhs)
    np.testing.assert_allclose(x, expected, rtol=0, atol=BLOCK_CHOLESKY_REL_TOL * np.abs(expected).max())
    damp = np.full(60, 2.5)  # Levenberg-Marquardt damping added to the diagonal at factorisation
    chol.factorise(V, damp)
    expected = np.linalg.solve(H + np.diag(damp), rhs)
    np.testing.assert_allclose(chol.solve(rhs), expected, rtol=0,
                               atol=BLOCK_CHOLESKY_REL_TOL * np.abs(expected).max())


def test_block_cholesky_reports_a_singular_matrix():
    from app.rgbd.backend.block_cholesky import BlockCholesky, NotPositiveDefinite

    rng = np.random.default_rng(32)
    fi, fj, Hii, Hij, Hjj, _ = _random_block_system(rng, n=6, edges=3)
    touches = (fi == 2) | (fj == 2)  # block 2 gets no information, as a pose without edges
    for Hb in (Hii, Hij, Hjj):
        Hb[touches] = 0.0
    chol = BlockCholesky(5, fi, fj)
    V = chol.assemble(Hii, Hij, Hjj)
    with pytest.raises(NotPositiveDefinite):
        chol.factorise(V)
    with pytest.raises(RuntimeError):
        chol.solve(np.zeros(30))  # no factor to solve with
    chol.factorise(V, np.full(30, 1e-3))  # damping makes it positive definite
    assert np.isfinite(chol.solve(np.ones(30))).all()


def test_block_cholesky_dense_panel_reports_a_singular_matrix():
    from app.rgbd.backend.block_cholesky import BlockCholesky, NotPositiveDefinite

    # three mutually connected blocks: one supernode of width 3, factorised by LAPACK potrf
    fi, fj = np.array([0, 1, 0]), np.array([1, 2, 2])
    chol = BlockCholesky(3, fi, fj)
    assert chol.n_supernodes == 1 and chol.sn_start[1] == 3
    J = np.broadcast_to(np.eye(6), (3, 6, 6))
    V0, _ = chol.assemble_opposite(J, np.zeros((3, 6, 6)), np.zeros((3, 6)))
    with pytest.raises(NotPositiveDefinite):  # edges without information: the first pivot is 0
        chol.factorise(V0)
    V, _ = chol.assemble_opposite(J, np.broadcast_to(np.eye(6), (3, 6, 6)), np.zeros((3, 6)))
    chol.factorise(V, np.full(18, 1e-3))  # a triangle alone leaves the gauge free: damped
    x = chol.solve(np.ones(18))
    H = np.kron(np.array([[2.0, -1, -1], [-1, 2, -1], [-1, -1, 2]]), np.eye(6)) + 1e-3 * np.eye(18)
    np.testing.assert_allclose(x, np.linalg.solve(H, np.ones(18)), rtol=BLOCK_CHOLESKY_REL_TOL)


# The fused pass and the numpy products sum the same 6-term dot products in a different order (and
# the fused kernel may reassociate): ~1e-16 relative measured on sphere2500's blocks.
FUSED_ASSEMBLY_REL_TOL = 1e-12


def test_fused_assembly_equals_the_block_products():
    """assemble_opposite (edges with Jacobians -J, J, one pass) gives the same H and b as the explicit
    products J^T Om J assembled block by block, including a fixed end and a self-edge."""
    from app.rgbd.backend.block_cholesky import BlockCholesky

    rng = np.random.default_rng(34)
    n, E = 9, 20
    ii = np.r_[np.arange(n - 1), rng.integers(0, n, size=E - n), 4]
    jj = np.r_[np.arange(1, n), (ii[n - 1:-1] + rng.integers(1, n, size=E - n)) % n, 4]  # last: a self-edge
    pos = np.full(n, -1)
    pos[np.arange(1, n)] = rng.permutation(n - 1)  # pose 0 fixed
    fi, fj = pos[ii], pos[jj]
    J = rng.normal(size=(len(ii), 6, 6))
    A = rng.normal(size=(len(ii), 6, 6))
    Om = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(6)
    r = rng.normal(size=(len(ii), 6))
    chol = BlockCholesky(n - 1, fi, fj)
    V, b = chol.assemble_opposite(J, Om, r)
    Hjj = np.swapaxes(J, 1, 2) @ Om @ J
    V_ref = chol.assemble(Hjj, -Hjj, Hjj)
    np.testing.assert_allclose(V, V_ref, rtol=0, atol=FUSED_ASSEMBLY_REL_TOL * np.abs(V_ref).max())
    g = np.einsum("nji,njk,nk->ni", J, Om, r)
    b_ref = np.zeros((n - 1, 6))
    for e in range(len(ii)):
        if fi[e] >= 0:
            b_ref[fi[e]] -= g[e]
        if fj[e] >= 0:
            b_ref[fj[e]] += g[e]
    np.testing.assert_allclose(b, b_ref.ravel(), rtol=0, atol=FUSED_ASSEMBLY_REL_TOL * np.abs(b_ref).max())


@pytest.mark.parametrize("solver", ["block_cholesky", "splu"])
def test_linear_solvers_reach_the_same_optimum(solver):
    g = _random_graph(np.random.default_rng(33))
    ref = gtsam_pgo.optimise_lm(g, TIGHT_LM)
    ours = optimise(g, TIGHT_GN.model_copy(update={"linear_solver": solver}))
    assert ours.final_error == pytest.approx(ref.final_error, rel=SAME_OPTIMUM_REL_ERR)
    _assert_same_poses(ours.poses, ref.poses, SAME_OPTIMUM_POSE_TOL)


def test_divergence_handling_never_increases_the_error():
    # rotations initialised up to ~1 rad off: plain GN steps overshoot, damping must catch them
    g = _random_graph(np.random.default_rng(9), n=15, loops=8, init_t=2.0, init_r=1.0)
    res = optimise(g, GaussNewtonConfig(max_iterations=50))
    assert all(it.error_after <= it.error_before for it in res.log)
    assert res.final_error < res.initial_error
    for div in ("lm", "halving"):
        r = optimise(g, GaussNewtonConfig(max_iterations=50, divergence=div))
        assert r.final_error <= r.initial_error


def test_marginal_covariance_convention():
    """Two poses, a tight prior on 0, one edge: Sigma_1 (right, [v; w]) = Omega^-1, so ours (left)
    is Ad(T_1) Omega^-1 Ad(T_1)^T."""
    rng = np.random.default_rng(10)
    Z = _rand_pose(rng)
    A = rng.normal(size=(6, 6))
    info = A @ A.T + 6 * np.eye(6)
    g = PoseGraph(gauge_id=0)
    g.add_pose(0, np.eye(4))
    g.add_pose(1, Z)
    g.add_edge(0, 1, Z, info)
    cov = gtsam_pgo.marginal_covariances(g, g.poses, [1])[1]
    Ad = se3.adjoint(Z)
    np.testing.assert_allclose(cov, Ad @ np.linalg.inv(info) @ Ad.T, rtol=1e-6, atol=1e-9)


# ------------------------------------------------------------------------------------- files


def test_g2o_round_trip(tmp_path):
    g = _random_graph(np.random.default_rng(11))
    p = write_g2o(g, tmp_path / "g.g2o")
    h = read_graph(p)
    assert h.gauge_id == 0 and sorted(h.poses) == sorted(g.poses) and len(h.edges) == len(g.edges)
    _assert_same_poses(h.poses, g.poses, 1e-10)
    for a, b in zip(g.edges, h.edges):
        assert (a.i, a.j) == (b.i, b.j)
        np.testing.assert_allclose(b.Z_ij, a.Z_ij, atol=1e-10)
        np.testing.assert_allclose(b.information, a.information, rtol=1e-10)
    # and gtsam reads our file to the same error
    fg, vals = gtsam.readG2o(str(p), True)
    assert fg.error(vals) == pytest.approx(g.error(), rel=1e-9)


def test_edge3_format_matches_gtsam_reader(tmp_path):
    upper = [10, 1, 0, 0, 0.5, 0, 20, 0, 0, 0, 0, 30, 0, 0, 0, 100, 2, 0, 200, 0, 300]
    lines = ["EDGE3 0 1 0.3 -0.1 0.2 0.1 -0.2 0.3 " + " ".join(map(str, upper)),
             "EDGE3 1 2 0.1 0.4 -0.2 -0.3 0.1 0.2 " + " ".join(map(str, upper))]
    p = tmp_path / "e3.txt"
    p.write_text("\n".join(lines) + "\n")
    ours = read_graph(p)
    fg, _ = gtsam.readG2o(str(p), True)
    fg_ours, vals = to_gtsam(ours, with_prior=False)
    for k in range(fg.size()):
        R1, R2 = fg.at(k).noiseModel().R(), fg_ours.at(k).noiseModel().R()
        np.testing.assert_allclose(R2.T @ R2, R1.T @ R1, rtol=1e-12)
        np.testing.assert_allclose(fg_ours.at(k).measured().matrix(), fg.at(k).measured().matrix(),
                                   atol=1e-12)
    # no vertices: initialised by chaining odometry
    np.testing.assert_allclose(ours.poses[2], ours.edges[0].Z_ij @ ours.edges[1].Z_ij, atol=1e-12)
    assert fg.error(vals) == pytest.approx(0.0, abs=1e-20)


GOOD_V = "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
INFO_I = "1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1"


@pytest.mark.parametrize("text,line,fragment", [
    (GOOD_V + "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 " + INFO_I.replace("1 0 0 0 0 0 1", "1 0 0 0 0 0 x", 1) + "\n",
     3, "is not a number"),
    (GOOD_V + "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 1 0 0\n", 3, "needs 30 fields"),
    (GOOD_V + "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 2 " + INFO_I + "\n", 3, "quaternion norm"),
    (GOOD_V + "EDGE_SE3:QUAT 0 7 1 0 0 0 0 0 1 " + INFO_I + "\n", 3, "undefined vertex 7"),
    (GOOD_V + "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 " + INFO_I.replace("1", "-1", 1) + "\n", 3,
     "not positive definite"),
    ("# comment\nVERTEX_SE2 0 0 0 0\n", 2, "unsupported record"),
    (GOOD_V + "VERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n", 3, "duplicate vertex"),
])
def test_malformed_graph_file_names_file_and_line(tmp_path, text, line, fragment):
    p = tmp_path / "bad.g2o"
    p.write_text(text)
    with pytest.raises(DataError) as exc:
        read_graph(p)
    assert f"{p}:{line}:" in str(exc.value) and fragment in str(exc.value)


# the vectorised reader composes roll-pitch-yaw in closed form, the line reader as Rz @ Ry @ Rx: rounding
# differs by ~1e-16 per edge, chained over 2500 odometry edges to ~3e-13 m
READER_POSE_TOL = 1e-11


@pytest.mark.parametrize("name", ["sphere2500.txt", "pose3example.txt"])
def test_vectorised_reader_equals_the_line_reader(name):
    from app.core.parsing import read_text
    from app.rgbd.backend import graph as graph_io

    path = gtsam.findExampleDataFile(name)
    lines = read_text(path).splitlines()
    fast = graph_io._finish(graph_io._read_graph_vectorised(path, lines), path)
    slow = graph_io._finish(graph_io._read_graph_lines(path, lines), path)
    assert fast.ids() == slow.ids() and fast.gauge_id == slow.gauge_id
    assert [(e.i, e.j, e.kind, e.line) for e in fast.edges] == [(e.i, e.j, e.kind, e.line) for e in slow.edges]
    _assert_same_poses(fast.poses, slow.poses, READER_POSE_TOL)
    for a, b in zip(fast.edges, slow.edges):
        np.testing.assert_allclose(a.Z_ij, b.Z_ij, atol=1e-15)
        np.testing.assert_array_equal(a.information, b.information)


# sphere2500, default settings: the block Cholesky path (LAPACK/BLAS panels, fused normal equations)
# and SciPy's SuperLU on the same block-ordered matrix (the solver the block path replaced) differ only
# in the rounding of the linear solves (~1e-11 relative per step on this graph, measured); over the 16
# iterations the final errors agree to ~1e-13 relative (measured 1.1e-14, docs/pose_graph.md).
SPHERE_SOLVERS_REL_ERR = 1e-10
# GTSAM LM stops by the same relative-decrease rule at a slightly higher point of the flat valley
# (1133.018 vs our 1133.003): ours may not be worse than LM's by more than this relative amount.
SPHERE_VS_LM_REL_ERR = 1e-5


@pytest.mark.slow
def test_sphere2500_block_cholesky_reaches_the_superlu_and_lm_error():
    path = gtsam.findExampleDataFile("sphere2500.txt")
    g = read_graph(path)
    ours = optimise(g, GaussNewtonConfig())
    superlu = optimise(g, GaussNewtonConfig(linear_solver="splu"))
    assert ours.converged and ours.iterations == superlu.iterations
    assert ours.final_error == pytest.approx(superlu.final_error, rel=SPHERE_SOLVERS_REL_ERR)
    lm = gtsam_pgo.optimise_lm(g)
    assert ours.final_error <= lm.final_error * (1 + SPHERE_VS_LM_REL_ERR)


def test_pgo_cli_writes_metrics_and_graph(tmp_path):
    from app.cli import main

    errors = {}
    for solver in ("gauss-newton", "gtsam-lm", "gtsam-isam2"):
        out = tmp_path / solver
        assert main(["pgo", "gtsam:pose3example.txt", "--solver", solver, "--out", str(out)]) == 0
        m = json.loads((out / "metrics.json").read_text())
        assert {"initial_error", "final_error", "iterations", "runtime_s", "solver"} <= set(m)
        assert m["solver"] == solver and m["final_error"] < m["initial_error"]
        errors[solver] = m["final_error"]
        assert len(read_graph(out / "optimised.g2o").poses) == 5
    assert errors["gauss-newton"] == pytest.approx(errors["gtsam-lm"], rel=1e-4)
    assert main(["pgo", str(tmp_path / "missing.g2o"), "--out", str(tmp_path / "x")]) == 2


# ------------------------------------------------------------------------------- loop closure

LOOP_N = 40  # keyframes on a circle of radius 1 m
ODO_SIGMA_T, ODO_SIGMA_R = 0.01, 0.005  # m, rad: stated odometry noise
YAW_BIAS_RAD = 0.01  # per step: systematic drift (0.4 rad over the loop)
ATE_IMPROVEMENT = 3.0  # loop closure must cut the position RMSE by at least this factor
WRONG_LOOP_TOL_M = 0.05
# The yaw bias (2x the stated sigma per step) accumulates linearly, the stated covariance only with
# sqrt(n): the consistency test gets the odometry covariance inflated by this (sigma x5), as a
# pipeline with an optimistic frontend would configure it.
ODO_COV_SCALE = 25.0
ROBUST_K = 3.0  # Cauchy width in Mahalanobis units: consistent 6-dof residuals have d ~ 2.4  # a rejected / down-weighted wrong closure leaves positions within this


@dataclass
class FakeKeyframe:
    index: int
    stamp_s: float


@dataclass
class FakeAlignment:
    T_t_r: np.ndarray
    information: np.ndarray
    success: bool = True


def _circle_truth(n=LOOP_N, radius=1.0):
    out = []
    for k in range(n + 1):  # last one back at the start
        a = 2 * np.pi * k / n
        T = np.eye(4)
        T[:3, :3] = se3.exp_so3([0, 0, a])
        T[:3, 3] = [radius * np.cos(a), radius * np.sin(a), 0.0]
        out.append(T)
    return np.array(out)


def _drifting_odometry(truth, rng, yaw_bias_rad=YAW_BIAS_RAD):
    info = _info(ODO_SIGMA_T, ODO_SIGMA_R)
    Zs, infos = [None], [None]
    for k in range(1, len(truth)):
        Z = se3.inv_se3(truth[k - 1]) @ truth[k] @ se3.exp_se3([0, 0, 0, 0, 0, yaw_bias_rad]) \
            @ _noise(rng, ODO_SIGMA_T, ODO_SIGMA_R)
        Zs.append(Z)
        infos.append(info)
    poses = [truth[0]]
    for Z in Zs[1:]:
        poses.append(poses[-1] @ Z)
    return np.array(poses), Zs, infos


def _ate(poses, truth):
    return float(np.sqrt(np.mean(np.sum((poses[:, :3, 3] - truth[:, :3, 3]) ** 2, axis=1))))


def _make_align(truth, wrong=None, sigma_t=0.005, sigma_r=0.002, rng=None):
    rng = rng or np.random.default_rng(0)

    def align(ref, tgt, T_init):
        T_t_r = se3.inv_se3(truth[tgt.index]) @ truth[ref.index]
        if wrong is not None and (ref.index, tgt.index) == wrong[0]:
            T_t_r = wrong[1] @ T_t_r
        T_t_r = _noise(rng, sigma_t * 0.1, sigma_r * 0.1) @ T_t_r
        return FakeAlignment(T_t_r, _info(sigma_t, sigma_r))
    return align


def _graph_constraints(Zs, infos, loops):
    cons = [KeyframeConstraint(k - 1, k, Zs[k], infos[k]) for k in range(1, len(Zs))]
    cons += [KeyframeConstraint(c.i, c.j, c.T_i_j, c.information, "loop") for c in loops]
    return cons


def test_loop_closure_corrects_known_drift():
    truth = _circle_truth()
    poses, Zs, infos = _drifting_odometry(truth, np.random.default_rng(12))
    kfs = [FakeKeyframe(k, 0.5 * k) for k in range(len(truth))]
    cfg = lc.LoopClosureConfig(mode="auto", max_distance_m=0.5, max_angle_deg=45.0, skip_recent=10,
                               max_candidates=1, odometry_cov_scale=ODO_COV_SCALE)
    loops, stats = lc.find_loop_closures(kfs, poses, infos, _make_align(truth), cfg)
    assert stats.accepted >= 1 and stats.found == stats.accepted + stats.rejected
    assert all(c.j - c.i > cfg.skip_recent for c in loops)
    res = optimise_keyframe_graph(poses, _graph_constraints(Zs, infos, loops))
    after = np.stack([res.poses[k] for k in range(len(poses))])
    ate_before, ate_after = _ate(poses, truth), _ate(after, truth)
    assert ate_after * ATE_IMPROVEMENT < ate_before, (ate_before, ate_after)
    # GTSAM on the same keyframe graph: same optimum
    ref = optimise_keyframe_graph(poses, _graph_constraints(Zs, infos, loops),
                                  PGOConfig(solver="gtsam-lm"))
    assert ref.final_error == pytest.approx(res.final_error, rel=1e-4)


def test_manual_loop_closure_by_timestamp():
    truth = _circle_truth()
    poses, Zs, infos = _drifting_odometry(truth, np.random.default_rng(13))
    kfs = [FakeKeyframe(k, 0.5 * k) for k in range(len(truth))]
    cfg = lc.LoopClosureConfig(mode="manual", manual_stamps_s=[(0.0, 0.5 * LOOP_N)])
    loops, stats = lc.find_loop_closures(kfs, poses, infos, _make_align(truth), cfg)
    assert [(c.i, c.j) for c in loops] == [(0, LOOP_N)] and stats.accepted == 1
    with pytest.raises(Exception, match="no keyframe within"):
        lc.manual_pairs(kfs, lc.LoopClosureConfig(mode="manual", manual_stamps_s=[(0.0, 999.0)]))


def test_wrong_loop_closure_rejected_by_consistency():
    truth = _circle_truth()
    poses, Zs, infos = _drifting_odometry(truth, np.random.default_rng(14))
    kfs = [FakeKeyframe(k, 0.5 * k) for k in range(len(truth))]
    bad = ((0, LOOP_N), se3.exp_se3([0.6, 0.3, 0, 0, 0, 0.8]))  # a confident, wrong alignment
    cfg = lc.LoopClosureConfig(mode="manual", manual_pairs=[(0, LOOP_N), (1, LOOP_N - 1)],
                               verify_manual=True, odometry_cov_scale=ODO_COV_SCALE)
    loops, stats = lc.find_loop_closures(kfs, poses, infos, _make_align(truth, wrong=bad), cfg)
    assert stats.rejected_by.get("consistency") == 1 and stats.accepted == 1
    assert [(c.i, c.j) for c in loops] == [(1, LOOP_N - 1)]


def test_low_quality_closure_rejected_by_entropy_ratio():
    truth = _circle_truth()
    poses, Zs, infos = _drifting_odometry(truth, np.random.default_rng(15))
    kfs = [FakeKeyframe(k, 0.5 * k) for k in range(len(truth))]
    # 30x the odometry sigma on every axis: far less certain than the keyframe's own odometry
    align = _make_align(truth, sigma_t=30 * ODO_SIGMA_T, sigma_r=30 * ODO_SIGMA_R)
    cfg = lc.LoopClosureConfig(mode="manual", manual_pairs=[(0, LOOP_N)], verify_manual=True)
    loops, stats = lc.find_loop_closures(kfs, poses, infos, align, cfg)
    assert loops == [] and stats.rejected_by == {"quality": 1}
    assert stats.records[0]["entropy_ratio"] < cfg.entropy_ratio_min


def test_wrong_loop_closure_down_weighted_by_robust_kernel():
    """A wrong closure arriving after the good ones were integrated (the online order: each accepted
    closure is optimised in) is down-weighted by a Cauchy kernel on the loop edges; without the kernel
    it bends the trajectory. (From the raw drifted odometry the GOOD closures are outliers too: there
    the consistency test, not the kernel, has to do the work -- see docs/pose_graph.md.)"""
    truth = _circle_truth()
    rng = np.random.default_rng(16)
    # unbiased odometry: the good closures agree with it within its stated noise
    poses, Zs, infos = _drifting_odometry(truth, rng, yaw_bias_rad=0.0)
    align = _make_align(truth)
    kfs = [FakeKeyframe(k, 0.5 * k) for k in range(len(truth))]
    good = [lc.verify(i, j, kfs, poses, infos, align, lc.LoopClosureConfig(), tests=False)[0]
            for i, j in [(0, LOOP_N), (1, LOOP_N - 1), (2, LOOP_N - 2)]]
    wrong = lc.LoopConstraint(5, 30, se3.exp_se3([0.8, -0.5, 0.1, 0, 0, 1.0]), good[0].information,
                              1.0, 0.0)
    ref = optimise_keyframe_graph(poses, _graph_constraints(Zs, infos, good))
    ref_poses = np.stack([ref.poses[k] for k in range(len(poses))])
    assert _ate(ref_poses, truth) < _ate(poses, truth)
    cons_bad = _graph_constraints(Zs, infos, good + [wrong])
    for solver in ("gauss-newton", "gtsam-lm"):
        cfg = PGOConfig(solver=solver, robust_kernel="cauchy", robust_threshold=ROBUST_K)
        res = optimise_keyframe_graph(ref_poses, cons_bad, cfg)
        got = np.stack([res.poses[k] for k in range(len(poses))])
        dev = np.max(np.linalg.norm(got[:, :3, 3] - ref_poses[:, :3, 3], axis=1))
        assert dev < WRONG_LOOP_TOL_M, (solver, dev)
    res = optimise_keyframe_graph(ref_poses, cons_bad, PGOConfig(robust_kernel="cauchy",
                                                                 robust_threshold=ROBUST_K))
    assert res.edge_weights[-1] < 1e-2 < min(res.edge_weights[-4:-1])  # the wrong one, not the good
    plain = optimise_keyframe_graph(ref_poses, cons_bad)  # without the kernel the wrong loop bends it
    plain_poses = np.stack([plain.poses[k] for k in range(len(poses))])
    assert np.max(np.linalg.norm(plain_poses[:, :3, 3] - ref_poses[:, :3, 3], axis=1)) > WRONG_LOOP_TOL_M


# ------------------------------------------------------------------- keyframe SLAM (VO adapter)


@dataclass
class FakeVOKeyframe:
    id: int
    frame_index: int
    stamp_s: float
    T_w_c: np.ndarray


@dataclass
class FakeVOEdge:
    from_kf: int
    to_kf: int
    T_to_from: np.ndarray
    information: np.ndarray
    success: bool = True


@dataclass
class FakeVOResult:
    T_w_c: np.ndarray
    keyframes: list
    edges: list
    frame_kf: np.ndarray


def _fake_vo(truth, rng):
    """Two frames per keyframe: the keyframe itself and one tracked frame half-way to the next."""
    poses, Zs, infos = _drifting_odometry(truth, rng)
    kfs = [FakeVOKeyframe(10 + k, 2 * k, 1.0 * k, poses[k]) for k in range(len(poses))]
    edges = [FakeVOEdge(10 + k - 1, 10 + k, se3.inv_se3(Zs[k]), infos[k]) for k in range(1, len(poses))]
    frames, frame_kf = [], []
    for k in range(len(poses)):
        frames.append(poses[k])
        frame_kf.append(10 + k - 1 if k else -1)
        half = poses[k] @ se3.exp_se3(np.r_[0.05, 0, 0, 0, 0, 0.02])
        frames.append(half)
        frame_kf.append(10 + k)
    return FakeVOResult(np.array(frames), kfs, edges, np.array(frame_kf))


@pytest.mark.parametrize("solver", ["gauss-newton", "gtsam-lm", "gtsam-isam2"])
def test_keyframe_slam_auto_closure_per_solver(solver):
    from app.rgbd.backend.keyframe_slam import KeyframeSLAMConfig, run_keyframe_slam

    truth = _circle_truth()
    vo = _fake_vo(truth, np.random.default_rng(20))
    lcfg = lc.LoopClosureConfig(mode="auto", max_distance_m=0.5, max_angle_deg=45.0, skip_recent=10,
                                max_candidates=1, odometry_cov_scale=ODO_COV_SCALE)
    cfg = KeyframeSLAMConfig(pgo=PGOConfig(solver=solver), loop_closure=lcfg)

    def align(ref, tgt, T_init):  # keyframes carry frame_index = 2 * index
        return _make_align(truth)(FakeKeyframe(ref.frame_index // 2, 0), FakeKeyframe(tgt.frame_index // 2, 0), T_init)

    res = run_keyframe_slam(vo, align, cfg)
    assert res.loop_stats.accepted >= 1 and res.optimisations == res.loop_stats.accepted
    kf_before = np.stack([k.T_w_c for k in vo.keyframes])
    assert _ate(res.keyframe_T_w_c, truth) * ATE_IMPROVEMENT < _ate(kf_before, truth)
    np.testing.assert_allclose(res.frame_T_w_c[0::2], res.keyframe_T_w_c, atol=1e-12)
    # tracked frames move rigidly with their keyframe
    rel_before = se3.inv_se3(vo.T_w_c[2]) @ vo.T_w_c[3]
    rel_after = se3.inv_se3(res.frame_T_w_c[2]) @ res.frame_T_w_c[3]
    np.testing.assert_allclose(rel_after, rel_before, atol=1e-9)
    m = res.metrics()
    assert m["loop_closures"]["accepted"] == res.loop_stats.accepted and m["keyframes"] == len(truth)


def test_keyframe_slam_survives_diverged_vo():
    from app.rgbd.backend.keyframe_slam import KeyframeSLAMConfig, run_keyframe_slam

    truth = _circle_truth()
    vo = _fake_vo(truth, np.random.default_rng(21))
    for kf in vo.keyframes[30:]:
        kf.T_w_c = np.full((4, 4), np.nan)
    vo.T_w_c[60:] = np.nan
    res = run_keyframe_slam(vo, None, KeyframeSLAMConfig())
    assert res.extra == {"keyframes_in_graph": 30, "non_finite_vo_keyframes": len(truth) - 30}
    assert np.isfinite(res.keyframe_T_w_c[:30]).all() and np.isfinite(res.frame_T_w_c[:60]).all()


def test_singular_system_is_damped_not_fatal():
    g = _random_graph(np.random.default_rng(22))
    g.add_pose(99, _rand_pose(np.random.default_rng(23)))  # no edges: its block of H is zero
    res = optimise(g, GaussNewtonConfig())
    ref = optimise(_random_graph(np.random.default_rng(22)), GaussNewtonConfig())
    assert res.final_error == pytest.approx(ref.final_error, rel=1e-6)
    np.testing.assert_allclose(res.poses[99], g.poses[99], atol=1e-9)


def test_marginals_agree_between_solvers():
    g = _random_graph(np.random.default_rng(24), n=8, loops=3)
    covs = {s: optimise_keyframe_graph(g.pose_array(), [KeyframeConstraint(e.i, e.j, e.Z_ij, e.information)
                                                        for e in g.edges],
                                       PGOConfig(solver=s, marginals=True)).covariances
            for s in ("gauss-newton", "gtsam-lm")}
    for k in range(1, 8):
        np.testing.assert_allclose(covs["gauss-newton"][k], covs["gtsam-lm"][k], rtol=1e-3, atol=1e-10)
    assert np.all(np.linalg.eigvalsh(covs["gtsam-lm"][7]) > 0)
