"""Colour-pair particle tracker (paper section IV.B): ``Tracker`` and ``Detection``.

Backends: "c" (native/colloc_pf.c via CFFI), "numpy" (reference), "warp" (GPU or CPU).
The kernel is specified once, in docs/tracker-kernel.md.
"""

from colloc.tracker.backend import TrackerBackend
from colloc.tracker.facade import Detection, Tracker

__all__ = ["Detection", "Tracker", "TrackerBackend"]
