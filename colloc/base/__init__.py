"""The base layer: what every other layer may use and which imports nothing of colloc.

- ``errors``: ``CollocError`` and its subclasses;
- ``types``: ``Observation``, ``Pose2``, ``PoseEstimate``, ``wrap_angle``, ``unix_us``;
- ``noise``: ``NoiseTable`` (paper eq. 1-2) and the paper's range and bearing tables;
- ``progress``: the command line's progress bar.
"""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["errors", "noise", "progress", "types"]
