"""Simulated devices: the world (``scenario``, ``world``), the renderer, simulated sensors that
implement the driver interfaces (``sensors``), rigs of them per unit (``rig``) and
``OracleUnit`` (detections from the world's truth)."""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["oracle", "render", "rig", "scenario", "sensors", "world"]
