"""Warp (any device) vs the C backend at full scale: states and detections after each frame.

    python3 bench/warp_parity.py --device cuda:0 --targets 4 --particles 4194304 --frames 4

At T*N*weight_hi >= 2^31 the global int32 prefix sum wraps; this checks that resampling stays
exact there. Exits 1 when a state differs by more than float rounding or a flag differs.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from warp_table import scene  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None)
    parser.add_argument("--targets", type=int, default=2)
    parser.add_argument("--particles", type=int, default=65536)
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--against", choices=("c", "numpy"), default="c")
    args = parser.parse_args(argv)

    from colloc.tracker.warp import WarpBackend

    if args.against == "c":
        from colloc.tracker.native import NativeBackend as Other
    else:
        from colloc.tracker.reference import NumpyBackend as Other
    frame, lut, top_bit, bottom_bit = scene()
    # target 0 is the cylinder; the others swap the colours (absent), so both paths run
    top = np.array([top_bit] + [bottom_bit] * (args.targets - 1), np.uint16)
    bottom = np.array([bottom_bit] + [top_bit] * (args.targets - 1), np.uint16)
    wb = WarpBackend(args.targets, args.particles, seed=7, device=args.device)
    ob = Other(args.targets, args.particles, seed=7)
    for b in (wb, ob):
        b.init(frame.shape[1], frame.shape[0])
    ok = True
    print(f"warp {wb.device} vs {args.against}: T={args.targets} N={args.particles}")
    for f in range(args.frames):
        dw = wb.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=f)
        do = ob.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=f)
        sw, so = wb.state, ob.state
        diff = np.abs(sw - so)
        exact = float((sw == so).mean())
        ddet = float(np.abs(dw - do).max())
        flags = np.array_equal(dw[:, 5], do[:, 5]) and np.array_equal(wb.lost, ob.lost)
        good = bool(np.allclose(sw, so, rtol=1e-6, atol=1e-3)) and flags
        ok &= good
        print(f"frame {f}: state max|diff| {diff.max():.3g}, bit-exact {exact:.6f}, "
              f"det max|diff| {ddet:.3g}, flags equal {flags}, detected {dw[:, 5].tolist()}")
    print("PARITY OK" if ok else "PARITY FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
