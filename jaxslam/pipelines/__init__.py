"""Compositions of the capability packages that a user or the CLI runs whole; each returns a
result with ``summary()``.

- ``ekf_slam``, ``ekf_datasets``: EKF-SLAM Monte Carlo, noise tuning, UTIAS / Victoria Park runs;
- ``odometry``: ICP odometry over a CARMEN log or KITTI scans, with its evaluation;
- ``track``: tracking Monte Carlo on the simulated scenarios;
- ``slam``, ``slam_live``, ``slam_metrics``, ``map_metrics``: the laser SLAM system and its scores;
- ``slam_batch``: a batch of SLAM front-end runs in one call, sharded over a device mesh;
- ``robot``: the robot loop of ``jaxslam demo``.
"""
