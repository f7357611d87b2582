"""Figures for docs/autopilot.md: one ArduPilot Rover SITL run per variant, driving the same
curve at ~0.5 m/s on colloc's pose (FusionEngine on SIMSTATE truth, the paper's noise).

    .venv/bin/python tests/autopilot/measure.py [variant ...]

Variants: default (ODOMETRY, VISO_DELAY_MS 0, TIMESYNC stamps), vpe (VISION_POSITION_ESTIMATE),
delay80 (VISO_DELAY_MS 80), velocity (ODOMETRY velocity + EK3_SRC1_VELXY 6), unix_stamps
(time_usec in our clock instead of ArduPilot's), baud57600 (SERIAL1_BAUD 57: SITL's default).
Prints EKF-vs-truth median/p95 and the median
of EKF_STATUS_REPORT's pos_horiz_variance (EKF3's normalised position innovation). Not a test:
about 40 s per variant.
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import sitl as sitl_mod  # noqa: E402
import test_ardupilot_sitl as T  # noqa: E402

from colloc.transport import pose_out  # noqa: E402

VARIANTS = {
    "default": ({}, {}),
    "vpe": ({}, {"messages": ("vision_position_estimate",)}),
    "delay80": ({"VISO_DELAY_MS": 80}, {}),
    "velocity": ({"EK3_SRC1_VELXY": 6}, {"send_velocity": True}),
    "unix_stamps": ({}, {"unix_stamps": True}),
    "baud57600": ({"SERIAL1_BAUD": 57}, {}),
}


def run(name: str) -> dict:
    params, options = VARIANTS[name]
    unix = options.pop("unix_stamps", False)
    with tempfile.TemporaryDirectory() as d, \
            sitl_mod.Sitl(Path(d), params={**T.SITL_PARAMS, **params}) as s:
        st = T.Story(s, **options)
        if unix:
            st.streamer.stamp_us = lambda t_us: int(t_us)  # our own time base throughout
        try:
            st.run(40.0, until=lambda: any("using external nav" in t for _, t in s.statustext))
            st.run(2.0)
            s.arm()
            st.rc = (1540, 1550)
            t0 = time.monotonic()
            st.run(20.0)
            t1 = time.monotonic()
        finally:
            st.streamer.close()
        err = st.errors(t0 + 4.0, t1)
        inn = [v for t, v in st.innovation if t0 + 4.0 <= t <= t1]
        yaw = st.yaw_errors(t0 + 4.0, t1)
        return {"variant": name, "n": len(err), "median_m": float(np.median(err)),
                "p95_m": float(np.percentile(err, 95)),
                "yaw_median_deg": math.degrees(float(np.median(yaw))),
                "innovation_median": float(np.median(inn)) if inn else math.nan,
                "timesync_offset_us": st.streamer.timesync.offset_us}


def main(argv: list[str]) -> int:
    if sitl_mod.binary() is None:
        print("no SITL binary (COLLOC_ARDUPILOT_SITL)")
        return 1
    assert pose_out.PROFILES["ardupilot"].frame == "local_frd"
    for name in argv or list(VARIANTS):
        r = run(name)
        print(f"{r['variant']:12s} n={r['n']:4d} median {r['median_m'] * 100:5.1f} cm  "
              f"p95 {r['p95_m'] * 100:5.1f} cm  yaw {r['yaw_median_deg']:.2f} deg  "
              f"innovation {r['innovation_median']:.3f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
