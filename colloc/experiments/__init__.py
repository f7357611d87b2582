"""Experiments: runs that put the runtime to work and score it.

- ``loop``: a scenario stepped in simulated time (``UnitController`` or ``OracleUnit``);
- ``stationary``, ``dynamic``, ``survey``, ``intercal``: the paper's experiments;
- ``unit_tables``: the simulated unit's noise tables through its own pipeline;
- ``characterize``: ``colloc characterize`` (sensor noise tables, paper IV.C);
- ``mrclam``, ``mrclam_sensors``, ``evaluate``: fusion on UTIAS MRCLAM (``colloc eval``);
- ``plots``: figures.
"""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["characterize", "dynamic", "evaluate", "intercal", "loop", "mrclam", "mrclam_sensors",
           "plots", "stationary", "survey", "unit_tables"]
