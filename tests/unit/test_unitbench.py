"""colloc.bench.unit: its scenario and its figures (no timing asserted)."""

from __future__ import annotations

from colloc.bench.unit import UnitBenchOptions, main, ring_scenario, run
from colloc.sim import scenario as scenario_mod


def test_ring_scenario_has_the_peers_around_unit_1(tmp_path):
    scn = scenario_mod.load(ring_scenario(tmp_path / "ring.toml", 8))
    assert [u.id for u in scn.units] == list(range(1, 10))
    pairs = {(u.top, u.bottom) for u in scn.units[1:]}
    assert len(pairs) == 8  # every peer can be told apart


def test_run_reports_rates_latency_and_counters(capsys):
    result = run(UnitBenchOptions(frames=150, targets=8, particles=4096))
    assert result["frames"] == 150 and result["loop_fps"] > 0 and result["unit_fps"] > 0
    assert result["observations"] > 0
    assert 0 < result["latency_median_ms"] <= result["latency_p99_ms"]
    assert result["counters"]["frames"] == 160  # 10 warm-up frames
    assert main(["--frames", "30", "--targets", "1", "--particles", "256"]) == 0
    assert "capture->observation" in capsys.readouterr().out
