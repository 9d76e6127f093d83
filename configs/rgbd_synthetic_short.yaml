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
  # 160x120 input: align at full resolution (level 0) from 40x30 (level 2); the 640x480 default
  # (levels 4..1 = 40x30..320x240) would stop at 80x60 here
  - {kind: direct_vo, name: direct_vo, alignment: {finest_level: 0, coarsest_level: 2}}
  - {kind: open3d_rgbd_odometry, name: open3d, backend: legacy, term: hybrid}
