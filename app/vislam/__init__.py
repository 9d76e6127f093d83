"""Visual-inertial SLAM: config -> data (ECE 276A, simulator) -> SE(3) EKF / GTSAM smoothers -> pipeline."""
