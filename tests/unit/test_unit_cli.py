"""``colloc-unit --sim``: one unit in a simulated world publishing signed MAVLink over real UDP."""

from __future__ import annotations

import math
import threading

import pytest

from colloc.mavlink.keys import generate_key
from colloc.transport.bus import ObservationListener
from colloc.unit.runtime import main


def test_sim_unit_publishes_signed_observations_over_udp(scene, tmp_path, capsys):
    key = generate_key(tmp_path / "swarm.key")
    listener = ObservationListener("udpin:127.0.0.1:0", key)
    wrong = ObservationListener("udpin:127.0.0.1:0", bytes(32))
    argv = ["--sim", str(scene()), "--id", "1", "--duration", "4", "--particles", "4096",
            "--key", str(tmp_path / "swarm.key"), "--status-every", "0",
            "--endpoint", f"udpout:127.0.0.1:{listener.port}",
            "--endpoint", f"udpout:127.0.0.1:{wrong.port}"]
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("rc", main(argv)), daemon=True)
    worker.start()
    got, status = [], []
    while True:
        alive = worker.is_alive()
        got += listener.poll(timeout_s=0.2)
        status += [m for m in listener.messages if m.get_type() == "COLLOC_UNIT_STATUS"]
        if not alive:
            break
    worker.join(10)
    assert result["rc"] == 0
    assert got, "no observation arrived"
    truth = {2: math.hypot(3.0, 1.0), 3: math.hypot(-1.0, 2.5)}
    for obs in got:
        assert obs.observer_id == 1
        assert obs.range_m == pytest.approx(truth[obs.target_id], abs=0.08)
    assert listener.counters["accepted"] >= len(got)
    assert status and status[-1].frames > 60  # 1 Hz health with counters
    assert 20 < status[-1].frame_rate_hz < 40
    assert wrong.poll(timeout_s=0.2) == []  # a listener with another key fuses nothing
    assert wrong.counters["bad_signature"] >= 1
    assert "unit 1:" in capsys.readouterr().out
    listener.close()
    wrong.close()


def test_config_errors_exit_with_a_message(tmp_path, capsys):
    bad = tmp_path / "unit.toml"
    bad.write_text("[unit]\nid = 'one'\n")
    assert main(["--config", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "ConfigError" in err and str(bad) in err and "[unit] id" in err
    assert main(["--sim", "no-such-scenario", "--id", "1"]) == 1
    assert "unknown scenario" in capsys.readouterr().err


def test_passive_unit_has_nothing_to_do(capsys):
    assert main(["--sim", "paper-stationary", "--id", "3", "--duration", "1"]) == 0
    assert "passive" in capsys.readouterr().out
