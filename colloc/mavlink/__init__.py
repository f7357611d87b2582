"""MAVLink: the colloc dialect, signed observation bus, pose out to autopilots, tlogs, replay."""
