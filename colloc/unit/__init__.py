"""One sensor unit (runtime layer): ``config`` (unit.toml), ``params`` (the loop's parameter
objects, defaults written once; ``UnitParams`` bundles them; ``ControlParams`` =
``[control]``), ``loop`` (``UnitController``, the facade: search, track, aim, range, one call
per frame) over its parts ``targets`` (the scheduler), ``acquire`` (screening and the search
sweep), ``aim``, ``ranging`` (range validation) and ``encoder`` (the bearing model), and
``runtime`` (building a hardware or simulated unit, ``colloc-unit``)."""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["acquire", "aim", "config", "encoder", "loop", "params", "ranging", "runtime",
           "targets"]
