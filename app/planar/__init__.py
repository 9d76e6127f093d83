"""Planar landmark SLAM: config -> data (Freiburg, Victoria Park, simulator) -> EKF / GTSAM smoothers -> plots -> pipeline."""
