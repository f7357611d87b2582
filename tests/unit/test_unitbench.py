"""colloc.unitbench: its scenario, its tracker adapter and its figures (no timing asserted)."""

from __future__ import annotations

import numpy as np

from colloc.sim import scenario as scenario_mod
from colloc.sim.render import colour_bgr
from colloc.unitbench import _PAIRS, BackendTracker, _lut, main, ring_scenario, run


def test_ring_scenario_has_the_peers_around_unit_1(tmp_path):
    scn = scenario_mod.load(ring_scenario(tmp_path / "ring.toml", 8))
    assert [u.id for u in scn.units] == list(range(1, 10))
    pairs = {(u.top, u.bottom) for u in scn.units[1:]}
    assert len(pairs) == 8  # every peer can be told apart


def test_lut_marks_each_landmark_colour_with_its_own_bit():
    names = ["blue", "green", "red", "yellow"]
    lut = _lut(names)
    for bit, name in enumerate(names):
        b, g, r = (int(c) for c in colour_bgr(name))
        index = (b >> 3) << 10 | (g >> 3) << 5 | (r >> 3)
        assert lut[index] == 1 << bit
    assert lut[0] == 0 and lut[-1] == 0  # black and white are no landmark colour


def test_c_and_numpy_backends_agree_through_the_adapter(tmp_path):
    from colloc.unit import build_sim_unit

    path = ring_scenario(tmp_path / "ring.toml", 2)
    controller, clock = build_sim_unit(path, 1, stepped=True, tracker=None, particles=256)
    image = controller.camera.read().image_bgr
    c = BackendTracker(_PAIRS[:2], 256, "c", seed=3)
    ref = BackendTracker(_PAIRS[:2], 256, "numpy", seed=3)
    for _ in range(5):
        dc, dn = c.step(image), ref.step(image)
    assert [d.detected for d in dc] == [d.detected for d in dn]
    assert np.allclose([d.u for d in dc], [d.u for d in dn], atol=1e-3)


def test_run_reports_rates_latency_and_counters(capsys):
    result = run(frames=150, targets=2, particles=4096)
    assert result["frames"] == 150 and result["loop_fps"] > 0 and result["unit_fps"] > 0
    assert result["observations"] > 0
    assert 0 < result["latency_median_ms"] <= result["latency_p99_ms"]
    assert result["counters"]["frames"] == 160  # 10 warm-up frames
    assert main(["--frames", "30", "--targets", "1", "--particles", "256"]) == 0
    assert "capture->observation" in capsys.readouterr().out
