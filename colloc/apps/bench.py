"""``colloc bench NAME``: run one of the ratio-table scripts in bench/ (or its installed twin)."""

from __future__ import annotations

import argparse
import importlib
import runpy
import sys
from pathlib import Path

from colloc.base.errors import ConfigError

# benchmark name -> module with main(argv) printing the table
BENCHES = {
    "tracker": "colloc.bench.tracker",
    "fusion": "colloc.bench.fusion",
    "mavlink": "colloc.bench.mavlink",
    "unit": "colloc.bench.sim",
}
# tables that live in bench/ of a source checkout (they need the repository, not only the package)
SCRIPTS = {"warp": "warp_table.py"}
BENCH_DIR = Path(__file__).resolve().parents[2] / "bench"


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="colloc bench", description=__doc__)
    parser.add_argument("name", choices=sorted(BENCHES) + sorted(SCRIPTS))
    args, rest = parser.parse_known_args(argv)
    if args.name in SCRIPTS:
        script = BENCH_DIR / SCRIPTS[args.name]
        if not script.is_file():
            raise ConfigError(f"{script} not found: run `colloc bench {args.name}` from a checkout")
        sys.argv = [str(script), *rest]
        runpy.run_path(str(script), run_name="__main__")
        return 0
    return int(importlib.import_module(BENCHES[args.name]).main(rest) or 0)
