"""Applications: the command lines (``colloc``, ``colloc-unit`` is colloc.unit.runtime,
``colloc-hub``, ``colloc-ros2``), the demo, the autopilot demo and the calibration commands."""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["autopilot_demo", "bench", "cli", "colour_calibration", "demo", "hub", "hub_extras",
           "pose_calibration", "sim", "sitl", "track"]
