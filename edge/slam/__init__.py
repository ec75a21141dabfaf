"""SLAM on the car: FastSLAM 2.0 (`fastslam`: the filter and its numpy reference twin), its compiled
kernels (`kernels`, numba), the pose-graph back end that smooths the path and map after a loop
closure (`pose_graph`) and the odometry's side-slip model (`odometry`).
"""
