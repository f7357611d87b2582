"""Fusion: the paper's estimators (eq. 1-12), pose calibration, joint swarm solve, tracking."""
