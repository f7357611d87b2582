"""ROS 2 for colloc (``pip install 'colloc[ros2]'``): the hub's fused poses as nav_msgs/Odometry,
geometry_msgs/PoseWithCovarianceStamped, /tf, RViz markers, raw observations and diagnostics;
wheel odometry in from a nav_msgs/Odometry topic. See docs/ros2.md.

Only :mod:`colloc.ros2.node` imports rclpy; :mod:`colloc.ros2.layout` (frames, covariance layout,
the ``[ros2]`` table) does not, and nothing outside this package imports either.
"""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["layout", "node"]
