"""Fusion: the paper's estimators (eq. 3-12; eq. 1-2 are colloc.base.noise), pose calibration,
joint swarm solve (``joint.solve_swarm`` with ``joint.SolveOptions``), tracking filter, engine."""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["calibrate", "combine", "engine", "gaussian", "intercal", "joint", "joint_init",
           "joint_window", "montecarlo", "track"]
