"""Simulated devices: the world (``scenario``, ``world``), the renderer, simulated sensors that
implement the driver interfaces (``sensors``), rigs of them per unit (``rig``) and
``OracleUnit`` (detections from the world's truth)."""
