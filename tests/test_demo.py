"""`colloc demo` end to end: four colloc-unit --sim processes, colloc-hub, signed loopback MAVLink,
a simulated autopilot that must receive every robot's pose and none of the forger's."""

import json
import subprocess
import sys

import pytest

from colloc.apps.demo import Forger


@pytest.mark.timeout(240)
def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    run = subprocess.run([sys.executable, "-m", "colloc.apps.cli", "demo", "--duration", "30",
                          "--out", str(out), "--particles", "2048"],
                         capture_output=True, text=True, timeout=200)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "pos err med" in run.stdout and "spoofing robot" in run.stdout
    report = json.loads((out / "report.json").read_text())
    robots = report["robots"]
    assert set(robots) == {"1", "2", "3", "4"}
    for r in robots.values():
        assert r["rate_hz"] == pytest.approx(30.0, rel=0.05)  # the pose stream never stops
        assert r["heartbeats"] > 10
    moving = [r for r in robots.values() if not r["anchor"]]
    assert all(r["tracked"] > 0 for r in moving), ("a robot never got a fix", robots)
    assert all(r["position_error_m"]["median"] < 0.05 for r in moving), (robots, run.stdout)
    # with each robot's wheel odometry (COLLOC_ODOMETRY) the heading is known and consistent
    assert all(r["heading_claimed_share"] > 0.5 for r in moving)
    assert all(r["heading_error_rad"]["median"] < 0.05 for r in moving)
    assert all(r["position_in_95"] > 0.8 for r in moving)
    # every forged packet was dropped, at the autopilot and at the hub; none became a pose
    sent = report["forged_sent"]
    assert report["rejected_at_autopilot"] == sent["autopilot"] > 0
    hub = dict(zip(*[iter(report["hub_bus"].removeprefix("bus:").split()[:10])] * 2,
                   strict=True))
    assert int(hub["unsigned"]) + int(hub["bad_sig"]) == sent["hub"] > 0
    assert robots[str(Forger.SPOOFED_ID)]["position_error_m"]["max"] < 5.0
    assert (out / "map.png").stat().st_size > 10_000
    assert (out / "error_over_time.png").stat().st_size > 10_000
    replay = subprocess.run([sys.executable, "-m", "colloc.apps.cli", "replay",
                             str(out / "hub.tlog")],
                            capture_output=True, text=True, timeout=120)
    assert replay.returncode == 0 and "bit-identical" in replay.stdout, replay.stdout
