"""One sensor unit (runtime layer): ``config`` (unit.toml), ``params`` (``ControlParams``, the
loop's control parameters and their defaults), ``loop`` (``UnitController``: search, track,
aim, range, one call per frame) and ``runtime`` (building a hardware or simulated unit,
``colloc-unit``)."""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["config", "loop", "params", "runtime"]
