"""Visual-inertial data: ECE 276A loader (+ KITTI ground truth) and the simulator."""
