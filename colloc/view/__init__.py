"""The live view in the browser (``pip install 'colloc[view]'``, Rerun): see colloc.view.live.
Nothing outside this package imports rerun."""

# the package's modules (imported on demand: the package itself imports none of them)
__all__ = ["live", "unit_view"]
