"""Hardware drivers (servo, lidar, camera) behind small interfaces the simulator also implements."""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["camera", "dxl_control_table", "dxl_protocol", "dynamixel", "emulate", "fake_bus",
           "interfaces", "lidar_lite"]
