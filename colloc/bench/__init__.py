"""Benchmarks and their tables (``colloc bench NAME``) and the synthetic test video.
Dev tooling: only the applications layer (``colloc bench``, ``colloc track --make-demo``) and
the tests import it."""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["fusion", "mavlink", "refind", "sim", "testvideo", "tracker", "unit"]
