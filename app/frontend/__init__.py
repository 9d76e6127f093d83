"""RGB-D frontend: image pyramids, direct image alignment, keyframe visual odometry."""
