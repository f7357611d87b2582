"""The live view in the browser (``pip install 'colloc[view]'``, Rerun): see colloc.view.live.
Nothing outside this package imports rerun."""
