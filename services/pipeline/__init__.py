"""The whole stack offline: drivers, estimator, lidar and SLAM cores over a recording, and its full report."""
