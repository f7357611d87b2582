"""Hardware drivers (servo, lidar, camera) behind small interfaces the simulator also implements."""
