"""Back end: pose graph container and I/O, our Gauss-Newton, GTSAM solvers, loop closure, keyframe SLAM, TSDF map."""
