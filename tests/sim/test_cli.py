"""``colloc sim``: JSON output, plots, MAVLink out to a real UDP socket, the unit-mode switch."""

import json
import socket
import subprocess
import sys

import pytest

from colloc.apps import sim as cli
from colloc.base.errors import ConfigError


def _run(capsys, argv):
    assert cli.main(argv) == 0
    return capsys.readouterr().out


def test_stationary_json_shape(capsys):
    d = json.loads(_run(capsys, ["paper-stationary", "--json", "--trials", "2", "--samples",
                                 "3"]))
    assert len(d["positions"]) == 90
    p = d["positions"][0]
    assert {"true_xy_m", "individual_error_m", "collaborative_error_m", "distance_m"} <= set(p)
    assert len(p["individual_error_m"]) == 2
    assert set(d["summary"]) >= {"positions", "individual_max_m", "collaborative_max_m",
                                 "collaborative_better_share"}


def test_swarm_json_and_plots(capsys, tmp_path):
    d = json.loads(_run(capsys, ["swarm", "--units", "5", "--duration", "15", "--json",
                                 "--plots", str(tmp_path)]))
    assert d["units"] == 5 and set(d["per_unit"]) == {"1", "2", "3", "4", "5"}
    row = d["per_unit"]["4"]
    assert {"position_rmse_m", "heading_rmse_rad", "observations_made", "counters"} <= set(row)
    assert (tmp_path / "swarm_rmse.png").exists()


def test_track_plot(capsys, tmp_path):
    out = _run(capsys, ["paper-zigzag", "--duration", "10", "--plots", str(tmp_path)])
    assert "engine_rmse_m" in out and (tmp_path / "track.png").stat().st_size > 5000


def test_mavlink_out_reaches_a_real_socket(capsys):
    from pymavlink.dialects.v20 import common

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(2.0)
    port = sock.getsockname()[1]
    try:
        _run(capsys, ["swarm", "--units", "4", "--duration", "6", "--json",
                      "--mavlink-out", f"udpout:127.0.0.1:{port}", "--fast"])
        mav = common.MAVLink(None)
        names = set()
        sysids = set()
        sock.setblocking(False)
        while True:
            try:
                data = sock.recv(4096)
            except BlockingIOError:
                break
            for msg in mav.parse_buffer(data) or []:
                names.add(msg.get_type())
                sysids.add(msg.get_srcSystem())
    finally:
        sock.close()
    assert "HEARTBEAT" in names and "ODOMETRY" in names
    assert 4 in sysids  # the one non-anchor robot of the first four units


def test_option_errors(tmp_path):
    with pytest.raises(ConfigError, match="--units"):
        cli.main(["paper-stationary", "--units", "3"])
    with pytest.raises(ConfigError, match="--mavlink-out"):
        cli.main(["intercal", "--mavlink-out", "udpout:127.0.0.1:9"])
    with pytest.raises(ConfigError, match="--units must be in"):
        cli.main(["swarm", "--units", "99"])


def test_colloc_entry_point_reports_config_errors():
    out = subprocess.run([sys.executable, "-m", "colloc.apps.cli", "sim", "nope"],
                         capture_output=True, text=True)
    assert out.returncode == 1 and "ConfigError" in out.stderr and "swarm" in out.stderr


def test_unit_mode_runs_the_real_unit_controller():
    pytest.importorskip("colloc.unit.runtime")
    pytest.importorskip("colloc.tracker")
    from colloc.experiments.dynamic import run_track
    from colloc.sim.scenario import load

    r = run_track(load("paper-zigzag"), seed=0, duration_s=6.0, mode="unit", particles=512)
    assert r["counters"]["1"]["frames"] == 180  # one frame per tick at 30 fps
    assert min(r["summary"]["observations"]) > 5
    assert r["summary"]["engine_rmse_m"] < 0.1
