"""colloc.base.config: the one TOML reader (lines, types, unknown keys, defaults from the
dataclasses) and the one endpoint grammar, as the three config files see them."""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import pytest

from colloc.base.config import (
    UNIT_STYLE,
    Endpoint,
    Source,
    Table,
    find_line,
    parse_endpoint,
    read_fields,
)
from colloc.base.errors import ConfigError
from colloc.hub import swarm
from colloc.sim import scenario
from colloc.transport.bus import ObservationListener, ObservationPublisher
from colloc.transport.pose_out import parse_link
from colloc.unit import config as unit_config

TEXT = """\
top = 1
[camera]
width = 640
[camera.intrinsics]
fx = 5
[peers]
7 = { top = "blue", bottom = "red" }
[[unit]]
id = 1
[[unit]]
id = 2
trajectory = { kind = "static" }
[unit.extra]
x = 1
"""


@pytest.mark.parametrize("table, key, line", [
    ((), "top", 1),
    (("camera",), "width", 3),
    (("camera",), "height", 2),  # missing: the table's header
    (("camera", "intrinsics"), "fx", 5),
    (("peers", "7"), "top", 7),  # inline table: its key's line
    (("unit", 0), "id", 9),
    (("unit", 1), "id", 11),
    (("unit", 1, "trajectory"), "kind", 12),
    (("unit", 1, "extra"), "x", 14),  # a sub-table of the array's latest element
    (("nowhere",), "x", None),
])
def test_find_line(table, key, line):
    assert find_line(TEXT, table, key) == line


@dataclass(frozen=True)
class Spec:
    rate_hz: float = 30.0
    count: int = 2
    name: str = "x"
    flag: bool = False
    limit_m: float | None = None
    names: tuple[str, ...] = ("a",)


def _table(data, text=None):
    return Table(Source(Path("f.toml"), text, UNIT_STYLE), data, ("s",))


def test_read_fields_takes_types_and_defaults_from_the_dataclass():
    assert Spec(**read_fields(_table({}), Spec)) == Spec()
    got = Spec(**read_fields(_table({"rate_hz": 5, "names": ["b", "c"], "limit_m": 1.5}), Spec))
    assert got.rate_hz == 5.0 and isinstance(got.rate_hz, float) and got.names == ("b", "c")
    assert got.limit_m == 1.5


@pytest.mark.parametrize("data, words", [
    ({"rate_hz": True}, "[s] rate_hz: must be a number, got bool True"),  # TOML true is not 1
    ({"count": 1.5}, "[s] count: must be an integer, got float 1.5"),
    ({"rate_hz": float("nan")}, "[s] rate_hz: must be finite, got nan"),
    ({"limit_m": float("inf")}, "[s] limit_m: must be finite"),
    ({"flag": 1}, "[s] flag: must be true or false"),
    ({"rate_hz": -1}, "[s] rate_hz: must be > 0, got -1.0"),
    ({"rat_hz": 1}, "[s] rat_hz: unknown key"),
])
def test_every_rule_names_file_line_and_key(data, words):
    text = "[s]\n" + "".join(f"{k} = 0\n" for k in data)
    with pytest.raises(ConfigError) as err:
        read_fields(_table(data, text), Spec, {"rate_hz": (lambda v: v > 0, "must be > 0")})
    assert str(err.value).startswith(f"f.toml:2: {words}")


def test_the_three_files_refuse_nan_and_name_the_line(tmp_path):
    """NaN was accepted by the scenario reader; every file now refuses it, with its line."""
    p = tmp_path / "s.toml"
    p.write_text('[area]\nx_m = [0.0, 5.0]\ny_m = [0.0, 5.0]\n\n[lidar]\nmax_range_m = nan\n'
                 '[[unit]]\nid = 1\ntop = "green"\nbottom = "red"\n'
                 'trajectory = { kind = "static", pose = [1.0, 1.0, 0.0] }\n')
    with pytest.raises(ConfigError) as err:
        scenario.load(p)
    assert str(err.value).startswith(f"{p}:6: key 'lidar.max_range_m': must be finite")
    p.write_text(p.read_text().replace("max_range_m = nan", "samples = 10").replace(
        "pose = [1.0, 1.0, 0.0]", "pose = [1.0, inf, 0.0]"))
    with pytest.raises(ConfigError, match=r"s.toml:11: key 'unit\[0\].trajectory.pose': must "
                                          r"hold finite numbers"):
        scenario.load(p)

    p = tmp_path / "swarm.toml"
    p.write_text("[[unit]]\nid = 2\n\n[[anchor]]\nid = 1\nx_m = 0.0\ny_m = nan\nphi_rad = 0\n")
    with pytest.raises(ConfigError, match=r"swarm.toml:7: anchor\[0\]: y_m must be finite"):
        swarm.load(p)
    p.write_text("[[unit]]\nid = 2\nz_m = true\n[[anchor]]\nid = 1\nx_m = 0\ny_m = 0\n"
                 "phi_rad = 0\n")
    with pytest.raises(ConfigError, match=r"swarm.toml:3: unit\[0\]: z_m must be a number"):
        swarm.load(p)


@pytest.mark.parametrize("url, allowed, want", [
    ("udpin:0.0.0.0:14660", ("udpin",), Endpoint("udpin", "0.0.0.0", 14660)),
    ("udpin::14660", ("udpin",), Endpoint("udpin", "0.0.0.0", 14660)),
    ("udpout:127.0.0.1:14550", ("udpout",), Endpoint("udpout", "127.0.0.1", 14550)),
    ("tcp:127.0.0.1:5760", ("tcp",), Endpoint("tcp", "127.0.0.1", 5760)),
    ("serial:/dev/ttyTHS1:921600", ("serial",), Endpoint("serial", "/dev/ttyTHS1", 921600)),
    ("serial:/dev/ttyACM0", ("serial",), Endpoint("serial", "/dev/ttyACM0", 0)),
    ("/dev/ttyACM0:57600", ("serial",), Endpoint("serial", "/dev/ttyACM0", 57600)),
])
def test_endpoint_grammar(url, allowed, want):
    assert parse_endpoint(url, allowed) == want


@pytest.mark.parametrize("url, allowed, words", [
    ("udpout:1.2.3.4:5", ("udpin", "mcast"), "use udpin:HOST:PORT or mcast:GROUP:PORT"),
    ("udpin:h:port", ("udpin",), "port is not a number"),
    ("udpin:h:70000", ("udpin",), "port out of range"),
    ("tcp::5760", ("tcp",), "use tcp:HOST:PORT"),
    ("serial:ttyS0", ("serial",), "use serial:/dev/PATH[:BAUD]"),
    ("serial:/dev/ttyS0:fast", ("serial",), "use serial:/dev/PATH[:BAUD]"),
    ("nowhere", ("udpout",), "use udpout:HOST:PORT"),
    ("udp:1.2.3.4:5", ("udpout",), "'udp:' is ambiguous; use udpout:HOST:PORT"),
])
def test_bad_endpoints_name_the_forms(url, allowed, words):
    with pytest.raises(ConfigError, match=re.escape(words)):
        parse_endpoint(url, allowed)


def test_old_udp_means_listen_in_the_bus_and_send_in_pose_out():
    """The one place each meant something: accepted with a warning naming the new form."""
    with pytest.warns(FutureWarning, match="here it means udpin:127.0.0.1:0"):
        listener = ObservationListener("udp:127.0.0.1:0", None)
    listener.close()
    with pytest.warns(FutureWarning, match="here it means udpout:127.0.0.1:14550"):
        assert parse_link("udp:127.0.0.1:14550") == Endpoint("udpout", "127.0.0.1", 14550)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new forms never warn
        assert parse_link("udpout:127.0.0.1:14550").kind == "udpout"
    with pytest.raises(ConfigError, match="ambiguous"):  # a publisher sends; udp: meant listen
        ObservationPublisher(["udp:127.0.0.1:14660"])


def test_old_udp_in_a_config_warns_with_file_line_and_key(tmp_path):
    p = tmp_path / "swarm.toml"
    p.write_text('[[unit]]\nid = 2\nautopilot = "udp:127.0.0.1:14551"\n'
                 "[[anchor]]\nid = 1\nx_m = 0\ny_m = 0\nphi_rad = 0\n")
    with pytest.warns(FutureWarning, match=r"swarm.toml:3: unit\[0\]: autopilot .*udpout:"):
        cfg = swarm.load(p)
    assert cfg.units[0].autopilot == "udpout:127.0.0.1:14551"  # carried on in the new form
    unit = tmp_path / "unit.toml"
    unit.write_text('[unit]\nid = 4\ntop = "green"\nbottom = "red"\n[peers]\n'
                    '7 = { top = "blue", bottom = "yellow" }\n[camera.intrinsics]\nfx = 500\n'
                    'fy = 500\n[odometry]\nendpoint = "udp:0.0.0.0:14580"\nsystem_id = 2\n')
    with pytest.warns(FutureWarning, match=r"unit.toml:11: \[odometry\] endpoint: .*udpin:"):
        assert unit_config.load(unit).odometry.endpoint == "udpin:0.0.0.0:14580"
