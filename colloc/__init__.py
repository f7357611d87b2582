"""colloc: collaborative localisation sensor for ground robots."""

__version__ = "0.1.0"
