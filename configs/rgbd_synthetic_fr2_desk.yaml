# Synthetic fr2/desk: a textured room rendered along the REAL fr2/desk ground truth (99 s loop
# around a desk) at 30 Hz, 640x480, fr2 intrinsics, Kinect-like noise; then our direct VO and the
# Open3D peer on the same frames. The render is cached under results/cache/ and re-used while the
# render config and trajectory are unchanged. The first 20 s by default (~600 frames, a few minutes
# of rendering); --set dataset.render.duration_s=null renders all 2980 frames.
family: rgbd
experiment: rgbd_synthetic_fr2_desk
dataset:
  kind: synthetic
  trajectory: tum_rgbd/rgbd_dataset_freiburg2_desk/groundtruth.txt
  cache_dir: results/cache
  render:
    camera: fr2
    fps: 30
    start_s: 0.0
    duration_s: 20.0
    seed: 0
keyframes: {max_translation_m: 0.10, max_rotation_deg: 5.0}
estimators:
  - {kind: direct_vo, name: direct_vo}
  - {kind: open3d_rgbd_odometry, name: open3d_hybrid, backend: legacy, term: hybrid}
