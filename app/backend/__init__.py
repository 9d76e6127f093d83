"""Back end: pose graphs (our Gauss-Newton and GTSAM), loop closure, TSDF map."""
