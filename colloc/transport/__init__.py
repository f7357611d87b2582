"""Transport (runtime layer): MAVLink links between units, hub and autopilots.

- ``bus``: ObservationPublisher / ObservationListener (signed, UDP broadcast on 14660 by default);
- ``pose_out``: PoseStreamer (ODOMETRY / VISION_POSITION_ESTIMATE + HEARTBEAT), enu_to_ned;
- ``timesync``: TIMESYNC answered and originated;
- ``odometry_in``: wheel odometry read from the autopilot link;
- ``sim_out``: pose streams of a simulated swarm.
"""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["bus", "odometry_in", "pose_out", "sim_out", "timesync"]
