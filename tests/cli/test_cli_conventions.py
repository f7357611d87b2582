"""CLI conventions: --version, python -m colloc, clear errors instead of tracebacks, one JSON
document on stdout with --json, the progress bar only for a person at a terminal."""

import io
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

import colloc
from colloc.apps import cli
from colloc.base import progress

ROOT = Path(__file__).resolve().parents[2]


def _run(argv, capsys):
    """colloc ARGV in this process: (exit code, stdout, stderr)."""
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _clear_error(argv, capsys, *expect):
    rc, out, err = _run(argv, capsys)
    assert rc == 1, (out, err)
    assert "Traceback" not in err
    assert err.startswith(f"colloc {argv[0]}: "), err
    for text in expect:
        assert text in err, err
    return err


def test_version_everywhere(capsys):
    rc, out, _ = _run(["--version"], capsys)
    assert rc == 0 and out.strip() == f"colloc {colloc.__version__}"
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["version"] == colloc.__version__
    run = subprocess.run([sys.executable, "-m", "colloc", "--version"], capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 0 and run.stdout.strip() == f"colloc {colloc.__version__}"


def test_python_m_colloc_dispatches(tmp_path):
    run = subprocess.run([sys.executable, "-m", "colloc", "key", "generate",
                          str(tmp_path / "k.key")], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert len((tmp_path / "k.key").read_text().strip()) == 64


def test_output_onto_an_existing_file(tmp_path, capsys):
    existing = tmp_path / "taken.png"
    existing.write_bytes(b"x")
    _clear_error(["sim", "paper-stationary", "--plots", str(existing)], capsys,
                 "ConfigError", "--plots", "not a folder")
    _clear_error(["eval", "mrclam", str(tmp_path), "--plots", str(existing)], capsys,
                 "--plots", "not a folder")
    _clear_error(["demo", "--out", str(existing)], capsys, "--out", "not a folder")


def test_output_into_a_missing_folder(tmp_path, capsys):
    missing = tmp_path / "no" / "such"
    _clear_error(["key", "generate", str(missing / "swarm.key")], capsys,
                 "FileNotFoundError", f"folder {missing} does not exist")
    _clear_error(["characterize", "range", "--sim", "--out", str(missing / "r.json")], capsys,
                 "ConfigError", "--out", "does not exist")
    _clear_error(["track", "--demo", str(missing / "d.avi"), "--frames", "2"], capsys,
                 "--demo", "does not exist")


def test_hub_tlog_into_a_missing_folder(tmp_path):
    from colloc.apps import demo

    (tmp_path / "swarm.toml").write_text(demo._swarm_toml(
        __import__("colloc.sim.scenario", fromlist=["load"]).load(demo.DEMO_SCENARIO),
        tmp_path / "k.key", hub_port=14550, ap_port=14551, tlog=tmp_path / "hub.tlog"))
    (tmp_path / "k.key").write_text("00" * 32 + "\n")
    run = subprocess.run([sys.executable, "-m", "colloc.apps.hub", "--config",
                          str(tmp_path / "swarm.toml"), "--tlog", str(tmp_path / "no" / "h.tlog"),
                          "--duration", "0.1"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 1 and "Traceback" not in run.stderr
    assert "does not exist" in run.stderr and "h.tlog" in run.stderr


def test_bad_range_table(tmp_path, capsys):
    points = tmp_path / "points.csv"
    points.write_text("x_m,y_m,range_m,bearing_rad\n1,0,1,0\n0,1,1,1.57\n-1,0,1,3.14\n")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    _clear_error(["calibrate-pose", str(points), "--range-table", str(bad)], capsys,
                 "ConfigError", "bad.json", "cannot read noise table")
    _clear_error(["calibrate-pose", str(points), "--range-table", str(tmp_path / "none.json")],
                 capsys, "none.json")


def test_track_arguments(tmp_path, capsys):
    _clear_error(["track", "--demo", str(tmp_path / "d.avi"), "--frames", "-5"], capsys,
                 "--frames must be >= 1")
    video = tmp_path / "d.avi"
    assert _run(["track", "--demo", str(video), "--frames", "3"], capsys)[0] == 0
    _clear_error(["track", str(video), "--device", "cuda:0"], capsys,
                 "ConfigError", "CPU only")
    _clear_error(["track", str(video), "--particles", "0"], capsys, "--particles")


def test_track_warp_device_that_is_not_here(tmp_path, capsys):
    pytest.importorskip("warp", reason="warp-lang (test extra) not installed")
    from colloc.tracker.warp import available_devices

    if "cuda:7" in available_devices():
        pytest.skip("this machine has a cuda:7")
    _clear_error(["track", "missing.avi", "--backend", "warp", "--device", "cuda:7"], capsys,
                 "--device cuda:7: not available here")


def test_characterize_bearing_pair_takes_top_slash_bottom(tmp_path, capsys):
    from colloc.experiments.characterize import parse_pair_option

    assert parse_pair_option("green/red") == ("green", "red")
    assert parse_pair_option("green,red") == ("green", "red")  # the old spelling still works
    out = str(tmp_path / "b.json")
    _clear_error(["characterize", "bearing", "--pair", "green", "--out", out], capsys,
                 "expected TOP/BOTTOM")
    # the pair parses; what fails next is the (absent) camera, named as such
    _clear_error(["characterize", "bearing", "--pair", "green/red", "--camera",
                  str(tmp_path / "none.avi"), "--out", out], capsys, "CameraError")


def test_replay_names_the_missing_tlog(tmp_path, capsys):
    log = str(tmp_path / "hub.tlog")
    err = _clear_error(["replay", log], capsys, "no such tlog")
    assert ".json" not in err
    Path(log).write_bytes(b"")
    _clear_error(["replay", log, "--config", str(tmp_path / "none.toml")], capsys, "none.toml")


def test_demo_validates_before_starting_processes(tmp_path, capsys, monkeypatch):
    def no_process(*a, **k):
        raise AssertionError("a process was started before the arguments were checked")

    monkeypatch.setattr(subprocess, "Popen", no_process)
    out = str(tmp_path / "d")
    for argv, text in ((["--duration", "3"], "--duration"), (["--duration", "nan"], "--duration"),
                       (["--particles", "0"], "--particles"),
                       (["--keep-view"], "needs --view"),
                       (["--scenario", "paper-stationary"], "swarm scenarios"),
                       (["--scenario", str(tmp_path / "none.toml")], "none.toml")):
        _clear_error(["demo", "--out", out, *argv], capsys, text)
    assert not (tmp_path / "d").exists()


def test_demo_json_is_the_only_thing_on_stdout(tmp_path, capsys, monkeypatch):
    from colloc.apps import demo

    def fake_run(duration_s, out_dir, *, seed, particles, scenario_path, log=sys.stdout, **kw):
        print("  t= 10.0 s  poses received per robot: {}", file=log)
        out_dir.mkdir(parents=True, exist_ok=True)
        return {"robots": {1: {"anchor": True, "_rows": []}}, "plots": []}

    monkeypatch.setattr(demo, "run", fake_run)
    rc, out, err = _run(["demo", "--json", "--out", str(tmp_path / "d")], capsys)
    assert rc == 0
    assert json.loads(out)["robots"] == {"1": {"anchor": True}}
    assert "colloc demo:" in err and "poses received" in err


def test_sim_json_is_one_document():
    run = subprocess.run([sys.executable, "-m", "colloc", "sim", "paper-zigzag", "--duration",
                          "1", "--json"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["scenario"] == "paper-zigzag"
    assert "\r" not in run.stderr  # not a terminal: no progress bar


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_only_on_a_terminal_and_never_with_json():
    assert progress.wanted(["x"], _Tty())
    assert not progress.wanted(["x", "--json"], _Tty())
    assert not progress.wanted(["x"], io.StringIO())
    stream, now = _Tty(), [0.0]
    with progress.bar("colloc sim", stream=stream) as bar:
        bar._clock = lambda: now[0]
        for k in range(10):
            now[0] += 0.25  # simulated time: every update is due
            progress.update(k + 1, 10)
    text = stream.getvalue()
    assert "colloc sim [" in text and "100%" in text and text.endswith("\r\x1b[K")
    progress.update(1, 2)  # no bar open: nothing happens
    assert stream.getvalue() == text


def test_sim_plots_for_a_kind_without_figures_is_said_up_front(tmp_path, capsys):
    _clear_error(["sim", "intercal", "--plots", str(tmp_path / "p")], capsys,
                 "'intercal' scenarios have no figures")
    assert not (tmp_path / "p").exists()


def test_progress_bar_on_a_terminal_for_sim():
    """stderr on a pseudo-terminal (a person watching): the bar is drawn there, stdout is clean."""
    import os
    import pty

    primary, secondary = pty.openpty()
    try:
        run = subprocess.run([sys.executable, "-m", "colloc", "sim", "paper-zigzag",
                              "--duration", "2"], stdout=subprocess.PIPE, stderr=secondary,
                             text=True, timeout=120)
        os.close(secondary)
        secondary = None
        err = b""
        while True:
            try:
                chunk = os.read(primary, 65536)
            except OSError:  # EIO: the writer is gone and everything was read
                break
            if not chunk:
                break
            err += chunk
    finally:
        if secondary is not None:
            os.close(secondary)
        os.close(primary)
    assert run.returncode == 0
    assert b"colloc sim [" in err and b"%" in err
    assert "\r" not in run.stdout and run.stdout.startswith("scenario paper-zigzag")


def test_demo_heading_plot_sets_unknown_yaw_apart(tmp_path, monkeypatch):
    import math

    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.axes import Axes

    from colloc.apps import demo
    from colloc.sim import scenario

    labels = []
    original = Axes.plot

    def plot(self, *args, **kwargs):
        labels.append(kwargs.get("label"))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Axes, "plot", plot)
    scn = scenario.load(demo.DEMO_SCENARIO)

    def row(t_s, yaw_sigma_rad):
        s = demo.PoseSample(0, 0, 1.0, 1.0, 0.0, np.eye(2) * 1e-4, yaw_sigma_rad, 0, 0)
        return (t_s, 0.01, math.radians(120.0), s, np.zeros(2))

    rows = [row(9.0, 3.0), row(10.0, 0.01)]  # first yaw unknown (sigma ~ pi), then known
    report = {"robots": {u.id: {"anchor": u.anchor, "_rows": rows if u.id == 3 else []}
                         for u in scn.units}}
    paths = demo.write_plots(report, scn, seed=0, epoch_us=0, out_dir=tmp_path)
    assert all(p.stat().st_size > 1000 for p in paths)
    assert labels.count("yaw unknown (sigma > 45 deg)") == 1


def test_demo_view_without_the_extra_says_so_before_starting(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)
    _clear_error(["demo", "--view", "--out", str(tmp_path / "d")], capsys,
                 "pip install 'colloc[view]'")
    assert not (tmp_path / "d").exists()
