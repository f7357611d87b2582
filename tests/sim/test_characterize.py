"""colloc characterize: the simulator recovers the table it follows; replay logs; errors."""

import io
import json

import numpy as np
import pytest

from colloc.base.errors import ConfigError
from colloc.base.noise import PAPER_BEARING, PAPER_RANGE, NoiseTable
from colloc.experiments import characterize


@pytest.mark.parametrize("kind, ref, samples", [("range", PAPER_RANGE[1], 600),
                                                 ("bearing", PAPER_BEARING[1], 400)])
def test_sim_round_trip_recovers_the_table(tmp_path, capsys, kind, ref, samples):
    out = tmp_path / f"{kind}.json"
    rc = characterize.main([kind, "--sim", "--distances", "1,3,5,7", "--samples", str(samples),
                            "--out", str(out), "--record", str(tmp_path / "log.jsonl")])
    assert rc == 0
    table = NoiseTable.load(out)
    assert table.kind == kind and list(table.distance_m) == [1, 3, 5, 7]
    assert list(table.samples) == [samples] * 4
    # the sample sigma of n normal draws is within ~4/sqrt(2n) of the truth
    assert np.allclose(table.sigma, ref.sigma_at(table.distance_m), rtol=4 / np.sqrt(2 * samples))
    assert np.all(np.abs(table.bias) < 4 * table.sigma / np.sqrt(samples))
    assert (tmp_path / f"{kind}.png").stat().st_size > 5000
    assert "#" in capsys.readouterr().err  # the progress bar went to stderr
    # the recorded readings replay to the same table
    again = tmp_path / "again.json"
    characterize.main([kind, "--replay", str(tmp_path / "log.jsonl"), "--out", str(again)])
    assert np.allclose(NoiseTable.load(again).sigma, table.sigma)
    assert np.allclose(NoiseTable.load(again).bias, table.bias)


def test_sim_follows_a_given_table(tmp_path):
    given = tmp_path / "given.json"
    NoiseTable("range", np.array([1.0, 10.0]), np.array([0.05, 0.05]), np.zeros(2),
               np.array([1, 1])).save(given)
    out = tmp_path / "out.json"
    characterize.main(["range", "--sim", "--sim-table", str(given), "--distances", "2,4",
                       "--samples", "500", "--out", str(out)])
    assert np.allclose(NoiseTable.load(out).sigma, 0.05, rtol=0.15)


def test_replay_log_format(tmp_path):
    log = tmp_path / "log.jsonl"
    rows = [{"distance_m": 2.0, "value": v} for v in (1.99, 2.01, 2.02, 1.98)]
    rows += [{"distance_m": 4.0, "value": v, "true": 4.1} for v in (4.0, 4.2)]
    log.write_text("\n".join(json.dumps(r) for r in rows) + "\n\n")
    data = characterize.collect_replay(log, "range")
    table = characterize.table_from_samples("range", data)
    assert list(table.distance_m) == [2.0, 4.0] and list(table.samples) == [4, 2]
    assert table.sigma[0] == pytest.approx(np.std([1.99, 2.01, 2.02, 1.98], ddof=1))
    assert table.bias[0] == pytest.approx(0.0, abs=1e-12)
    assert table.bias[1] == pytest.approx(0.0, abs=1e-12)  # mean 4.1 == true 4.1


def test_bad_replay_lines_name_the_line(tmp_path):
    log = tmp_path / "log.jsonl"
    log.write_text('{"distance_m": 1.0, "value": 1.0}\n{"distance_m": 1.0}\n')
    with pytest.raises(ConfigError, match=r"log.jsonl:2"):
        characterize.collect_replay(log, "range")
    log.write_text('{"distance_m": 1.0, "value": NaN}\n')
    with pytest.raises(ConfigError, match=r"log.jsonl:1"):
        characterize.collect_replay(log, "range")


def test_bad_distances(tmp_path):
    for text in ("3,2", "1,x", "0,1", ""):
        with pytest.raises(ConfigError, match="--distances"):
            characterize.main(["range", "--sim", "--distances", text, "--out",
                               str(tmp_path / "o.json")])


def test_progress_bar_is_plain_text():
    s = io.StringIO()
    bar = characterize.Progress("range 1 m", 4, s, width=8)
    for i in range(1, 5):
        bar.update(i)
    text = s.getvalue()
    assert text.endswith("range 1 m [########] 4/4\n") and "\x1b" not in text


def test_hardware_mode_prompts_and_reads(monkeypatch):
    """The real-hardware path: the LIDAR-Lite driver on its register-level fake bus."""
    from colloc.drivers import lidar_lite
    from colloc.drivers.fake_bus import FakeLidarBus

    placed = {"d": None}
    bus = FakeLidarBus(range_fn=lambda t_s: placed["d"])
    monkeypatch.setattr(lidar_lite.LidarLite, "open", classmethod(lambda cls, *a, **k: cls(bus)))
    prompts = []

    def operator(msg):  # reads the prompt, places the panel
        prompts.append(msg)
        placed["d"] = [1.0, 2.5][len(prompts) - 1]

    class Args:
        i2c_bus = 1

    data = characterize.collect_hardware("range", [1.0, 2.5], 5, args=Args(), input_fn=operator,
                                         stream=io.StringIO())
    assert len(prompts) == 2 and "1 m" in prompts[0] and "2.5 m" in prompts[1]
    assert [v.size for v, _ in data.values()] == [5, 5]
    assert data[2.5][0].mean() == pytest.approx(2.5, abs=0.01) and data[2.5][1] == 2.5


def test_sim_bearing_through_the_real_tracker(tmp_path):
    pytest.importorskip("colloc.unit.runtime")
    out = tmp_path / "bt.json"
    characterize.main(["bearing", "--sim", "--pipeline", "tracker", "--distances", "2,4",
                       "--samples", "20", "--particles", "1024", "--out", str(out)])
    table = NoiseTable.load(out)
    # the rendered landmark is tracked to well under the paper's 0.2-0.3 degrees
    assert np.all(table.sigma < np.deg2rad(0.2)) and np.all(np.abs(table.bias) < 0.005)
    assert table.sensor == "sim:rendered+tracker"
