"""RGB-D direct visual SLAM: config -> TUM data / synthetic render -> frontend (pyramid, alignment, keyframe
policy, tracker) -> backend (graph, Gauss-Newton, GTSAM, loop closure, keyframe SLAM, TSDF) -> pipeline."""
