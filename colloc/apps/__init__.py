"""Applications: the command lines (``colloc``, ``colloc-unit`` is colloc.unit.runtime,
``colloc-hub``, ``colloc-ros2``), the demo, the autopilot demo and the calibration commands."""
