# The main job (`slamlab main`, run by `make run`): every family on data that needs nothing from a data root,
# each part timed, ending with one index page (results/main/index.html) linking every report.
# Paths are relative to this file's folder (configs/jobs/: the experiment configs are one up; a job file is
# no experiment config, so it lives apart from them). `slamlab main --quick` applies each part's quick_set (a test of the
# whole job: tests/test_main_job.py); `--only NAME` runs one part.
time_budget_s: 300
parts:
  # planar: EKF-SLAM vs GTSAM batch / iSAM2 on the simulator, Monte Carlo over 20 seeds (NEES consistency)
  - kind: run
    name: planar_sim
    config: ../planar_sim.yaml
    quick_set: [dataset.num_steps=20, monte_carlo.runs=2, output.video_stride=5]
  # planar: Victoria Park (shipped with gtsam), ~7000 steps, no ground truth
  - kind: run
    name: planar_victoria_park
    config: ../planar_victoria_park.yaml
    quick_set: [dataset.max_steps=150, output.video_stride=10]
  # RGB-D: a short sequence rendered with the built-in procedural textures; direct VO vs the Open3D peer
  - kind: run
    name: rgbd_synthetic_vo
    config: ../rgbd_synthetic_short.yaml
    quick_set: [dataset.render.duration_s=1.0]
  # RGB-D: pose-graph SLAM with manual and automatic loop closure (our Gauss-Newton, GTSAM LM, iSAM2), TSDF map
  - kind: run
    name: rgbd_synthetic_pose_graph
    config: ../rgbd_synthetic_pose_graph_short.yaml
    quick_set:  # our Gauss-Newton vs GTSAM LM on the manual closure only (each pose-graph estimator tracks itself)
      - dataset.render.duration_s=1.5
      - "estimators=[{kind: pose_graph_gn, name: pg_gn_manual, alignment: {finest_level: 0, coarsest_level: 2},
         loop_closure: {mode: manual, manual_pairs: [[0, -1]]}, pgo: {marginals: true}},
         {kind: pose_graph_gtsam_lm, name: pg_lm_manual, alignment: {finest_level: 0, coarsest_level: 2},
         loop_closure: {mode: manual, manual_pairs: [[0, -1]]}}]"
  # visual-inertial: the simulator (stereo landmarks + IMU): EKF vs GTSAM smoothers
  - kind: run
    name: vislam_sim
    config: ../vislam_sim_short.yaml
    quick_set: [dataset.duration_s=2.0, "estimators=[dead_reckoning, ekf_vislam, isam2]"]
  # the sphere2500 pose graph (shipped with gtsam): our Gauss-Newton vs GTSAM Levenberg-Marquardt
  - kind: pgo
    name: sphere2500
    graph: gtsam:sphere2500.txt
    solvers: [gauss-newton, gtsam-lm]
    quick_max_iterations: 2
