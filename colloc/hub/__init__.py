"""The fusion node (runtime layer): ``node`` (``Hub``: listener, FusionEngine, pose streams,
tlog), ``swarm`` (swarm.toml) and ``replay`` (``colloc replay``: fusion re-run bit for bit).
The ``colloc-hub`` command is ``colloc.apps.hub``."""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["node", "replay", "swarm"]
