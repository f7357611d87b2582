"""CFFI build of the C kernel (API mode, out of line). The cdef is read from native/colloc_pf.h."""

from __future__ import annotations

import re
from pathlib import Path

from cffi import FFI

ROOT = Path(__file__).resolve().parents[2]
NATIVE = ROOT / "native"
HEADER = NATIVE / "colloc_pf.h"


def read_cdef(header: Path = HEADER) -> str:
    text = header.read_text()
    match = re.search(r"/\* CDEF-BEGIN \*/(.*?)/\* CDEF-END \*/", text, re.S)
    if match is None:
        raise RuntimeError(f"{header}: CDEF-BEGIN/CDEF-END markers not found")
    return re.sub(r"/\*.*?\*/", "", match.group(1), flags=re.S)


ffibuilder = FFI()
ffibuilder.cdef(read_cdef())
ffibuilder.set_source(
    "colloc.tracker._colloc_pf",
    '#include "colloc_pf.h"',
    # setuptools wants paths relative to the project root
    sources=["native/colloc_classmap.c", "native/colloc_pf.c", "native/colloc_predict.c",
             "native/colloc_resample.c", "native/colloc_search.c",
             "native/colloc_weigh.c"],
    include_dirs=["native"],
    # no FMA contraction: bit parity with NumPy/Warp; -fno-trapping-math only lets the predicated
    # reseed loop vectorise (IEEE results unchanged)
    extra_compile_args=["-O3", "-std=c11", "-ffp-contract=off", "-fno-math-errno",
                        "-fno-trapping-math"],
    depends=["native/colloc_classmap.h", "native/colloc_pf.h", "native/colloc_pixel.h",
             "native/colloc_predict.h", "native/colloc_resample.h", "native/colloc_rng.h",
             "native/colloc_search.h", "native/colloc_simd.h", "native/colloc_weigh.h"],
)

if __name__ == "__main__":
    ffibuilder.compile(verbose=True)
