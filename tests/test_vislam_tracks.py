"""The track gate's split policy (``tracks.split_after_rejections``, app/vislam/outliers.py): the motion composed
over a gap and its covariance, a single bad observation dropped with the track kept, a track that moved to another
point split at its n-th consecutive rejection, and the EKF keeping a held track's landmark in its state (as the
graphs do), so filter and graphs apply one policy."""
import numpy as np
import pytest
from pydantic import ValidationError

from app.vislam.config import ViSimDatasetConfig, VislamEkfConfig, VislamNoiseConfig, VislamTracksConfig
from app.vislam.data.simulator import simulate
from app.vislam.ekf import ViSlamEkf
from app.vislam.outliers import TrackGate, compose_motion
from factors.se3 import exp_se3, inv_se3, log_se3

# central differences of log(E^-1 E1 exp(d1) E2 exp(d2)) at 1e-6: second-order terms ~1e-12, round-off ~1e-10
JAC_STEP = 1e-6
JAC_ATOL = 1e-7
# a wrong match on the image row: 40 px in uL and uR, far beyond the gate (sigma 1 px, chi2_3(0.999) = 16.3)
OUTLIER_PX = 40.0
NOISE = VislamNoiseConfig(sigma_px=1.0, motion_sigma_v_mps=0.3, motion_sigma_w_radps=0.01)
BAD_FRAME = 5


def test_composed_motion_covariance_is_the_linearised_product():
    rng = np.random.default_rng(3)
    steps = [(exp_se3(rng.normal(0, 0.3, 6)), np.diag(rng.uniform(0.01, 0.1, 6))) for _ in range(3)]
    E, W = compose_motion(steps)
    np.testing.assert_allclose(E, steps[0][0] @ steps[1][0] @ steps[2][0], atol=1e-12)
    # d delta / d d_i of E exp(delta) = E_1 exp(d_1) E_2 exp(d_2) E_3 exp(d_3), numerically
    J = []
    for i in range(3):
        Ji = np.zeros((6, 6))
        for a in range(6):
            def delta(h):
                P = np.eye(4)
                for s, (E_s, _) in enumerate(steps):
                    d = np.zeros(6)
                    if s == i:
                        d[a] = h
                    P = P @ E_s @ exp_se3(d)
                return log_se3(inv_se3(E) @ P)
            Ji[:, a] = (delta(JAC_STEP) - delta(-JAC_STEP)) / (2 * JAC_STEP)
        J.append(Ji)
    W_num = sum(Ji @ W_i @ Ji.T for Ji, (_, W_i) in zip(J, steps))
    np.testing.assert_allclose(W, W_num, atol=JAC_ATOL)
    # one step: itself
    E1, W1 = compose_motion(steps[:1])
    np.testing.assert_allclose(W1, steps[0][1])


def _run_gate(split_after: int, offset_from: int, offset_to: int):
    """A clean simulated drive where track ``j`` (the first of frame 4) has +OUTLIER_PX on its row in frames
    [offset_from, offset_to). Returns the gate, j, and per frame the id j's observation got (None: dropped)."""
    seq, _ = simulate(ViSimDatasetConfig(duration_s=2.0, num_landmarks=200, outlier_prob=0.0), 1)
    gate = TrackGate(seq, NOISE, VislamTracksConfig(frame_gate=True, split_after_rejections=split_after))
    j, got, held = None, {}, {}
    for f in seq:
        ids, z = f.obs_ids, f.obs_z.copy()
        if f.k == BAD_FRAME - 1:
            j = int(ids[0])
        if j is not None and j in ids.tolist() and offset_from <= f.k < offset_to:
            z[ids.tolist().index(j), [0, 2]] += OUTLIER_PX
        out, _ = gate.frame(f.k, f.stamp_s, f.twist, ids, z)
        if j is not None and j in ids.tolist():
            kept = [int(o) for o in out if gate.original_id(int(o)) == j]
            got[f.k] = kept[0] if kept else None
            held[f.k] = gate.held()
    return gate, j, got, held


def test_a_single_bad_observation_is_dropped_and_the_track_kept():
    gate, j, got, held = _run_gate(2, BAD_FRAME, BAD_FRAME + 1)
    assert got[BAD_FRAME - 1] == j
    assert got[BAD_FRAME] is None and j in held[BAD_FRAME]            # dropped, the track held
    assert got[BAD_FRAME + 1] == j and j not in held[BAD_FRAME + 1]  # gated over two steps: accepted
    assert all(v == j for k, v in got.items() if k != BAD_FRAME)
    assert gate.stats["frame_gate_new_tracks"] == 0 and gate.stats["frame_gate_dropped"] >= 1
    # the former policy (1): the bad observation starts a new track, the next true one another
    gate1, _, got1, _ = _run_gate(1, BAD_FRAME, BAD_FRAME + 1)
    assert got1[BAD_FRAME] not in (None, j) and got1[BAD_FRAME + 1] not in (None, j, got1[BAD_FRAME])


def test_a_track_moved_to_another_point_splits_at_the_nth_consecutive_rejection():
    # from BAD_FRAME on the track follows a point 40 px to the right (consistent from frame to frame)
    for n in (2, 3):
        gate, j, got, _ = _run_gate(n, BAD_FRAME, 10**6)
        for k in range(BAD_FRAME, BAD_FRAME + n - 1):
            assert got[k] is None, (n, k)                                  # dropped while held
        new = got[BAD_FRAME + n - 1]
        assert new not in (None, j) and gate.original_id(new) == j        # the n-th: a new landmark
        later = [v for k, v in got.items() if k >= BAD_FRAME + n - 1]
        assert later and all(v == new for v in later)                     # which then continues
        assert gate.stats["frame_gate_new_tracks"] == 1


def test_the_ekf_keeps_a_held_track_landmark_in_its_state():
    """With split_after_rejections 2 a dropped observation does not marginalise (and later re-initialise) the
    landmark: the filter treats a held track as the graphs do (one landmark across the gap)."""
    seq, _ = simulate(ViSimDatasetConfig(duration_s=3.0, num_landmarks=300, outlier_prob=0.05), 2)
    stats = {}
    for n in (1, 2):
        tracks = VislamTracksConfig(frame_gate=True, split_after_rejections=n)
        stats[n] = ViSlamEkf("ekf", NOISE, VislamEkfConfig(), None, tracks).run(seq).extra
    assert stats[2]["frame_gate_dropped"] > 0
    assert stats[2]["reinitialised"] == 0
    assert stats[2]["frame_gate_new_tracks"] < stats[1]["frame_gate_new_tracks"]


@pytest.mark.parametrize("kw", [{"split_after_rejections": 2},
                                {"frame_gate": True, "on_reject": "drop", "split_after_rejections": 2}])
def test_split_after_rejections_only_where_it_applies(kw):
    with pytest.raises(ValidationError, match="split_after_rejections"):
        VislamTracksConfig(**kw)


# measured (seed 1, 8 s, every 8th frame repeats the previous pixels and the track then continues on the SAME point,
# the premise of the policy; ATE m): EKF 0.112 with n = 1 (573 splits) vs 0.064 with n = 2 (7 splits, 316 dropped);
# iSAM2 0.138 vs 0.120. On the ECE 276A files the premise fails (docs/vislam_real_drives.md, section 9).
HELD_VS_SPLIT_EKF = 0.8   # n = 2 at most 0.8x the n = 1 ATE (0.57x measured)


@pytest.mark.slow
def test_dropping_a_repeated_observation_beats_splitting_when_the_track_stays_on_its_point():
    from test_vislam_outliers import REPEAT_EVERY, _with_repeated_frames

    from app.core.trajectory_metrics import ate
    from app.vislam.config import VislamGtsamConfig
    from app.vislam.pipeline import ground_truth_in_estimate_world
    from app.vislam.smoothers import ViIsam2

    seq, gt = simulate(ViSimDatasetConfig(duration_s=8.0, num_landmarks=400, max_features_per_frame=60,
                                          velocity_noise_mps=0.3, velocity_noise_radps=0.01, outlier_prob=0.0), 1)
    rep = _with_repeated_frames(seq, REPEAT_EVERY)
    T_gt = ground_truth_in_estimate_world(seq, gt)[0]
    rmse = {}
    for n in (1, 2):
        tracks = VislamTracksConfig(frame_gate=True, split_after_rejections=n)
        for name, est in (("ekf", ViSlamEkf("ekf", NOISE, VislamEkfConfig(), None, tracks)),
                          ("isam2", ViIsam2("isam2", NOISE, VislamGtsamConfig(), None, False, tracks))):
            r = est.run(rep)
            rmse[name, n] = ate(r.stamps_s, r.poses, gt.stamps_s, T_gt)["rmse_m"]
    assert rmse["ekf", 2] < HELD_VS_SPLIT_EKF * rmse["ekf", 1], rmse
    assert rmse["isam2", 2] < rmse["isam2", 1], rmse
