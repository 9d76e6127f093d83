# Tiny synthetic RGB-D run used by the tests: 1.5 s of the built-in orbit around the desk, 160x120,
# rendered into the run folder's cache (needs no data). Both estimators on the same frames.
family: rgbd
experiment: rgbd_synthetic_short
dataset:
  kind: synthetic
  trajectory: builtin:orbit
  render:
    camera: fr2
    width: 160
    height: 120
    fps: 10
    duration_s: 1.5
    seed: 1
keyframes: {max_translation_m: 0.10, max_rotation_deg: 5.0}
estimators:
  - {kind: direct_vo, name: direct_vo}
  - {kind: open3d_rgbd_odometry, name: open3d, backend: legacy, term: hybrid}
