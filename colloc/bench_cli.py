"""``colloc bench NAME``: run one of the ratio-table scripts in bench/ (or its installed twin)."""

from __future__ import annotations

import argparse
import importlib

# benchmark name -> module with main(argv) printing the table
BENCHES = {
    "tracker": "colloc.tracker.benchtable",
    "fusion": "colloc.fusion.benchtable",
    "mavlink": "colloc.mavlink.benchtable",
    "unit": "colloc.sim.benchtable",
}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="colloc bench", description=__doc__)
    parser.add_argument("name", choices=sorted(BENCHES))
    args, rest = parser.parse_known_args(argv)
    return int(importlib.import_module(BENCHES[args.name]).main(rest) or 0)
