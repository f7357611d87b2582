"""The colloc dialect: ids, deterministic generation, and C headers decoding our bytes."""

from __future__ import annotations

import shutil
import subprocess
import textwrap

import pytest

from colloc.base.types import Observation
from colloc.mavlink import dialect
from colloc.transport.bus import ObservationPublisher

OUR_IDS = ("COLLOC_OBSERVATION", "COLLOC_UNIT_STATUS", "COLLOC_FUSED_POSE")


def test_message_ids_collide_with_nothing_in_pymavlinks_all_dialect():
    from pymavlink.dialects.v20 import all as all_dialect

    mod = dialect.load()
    ours = {getattr(mod, f"MAVLINK_MSG_ID_{name}") for name in OUR_IDS}
    assert len(ours) == 3
    assert not ours & set(all_dialect.mavlink_map), "colloc ids reused by pymavlink's all.xml"
    # and MAVLink 2 ids fit 24 bits
    assert all(0 < i < 2**24 for i in ours)


def test_dialect_includes_common_messages():
    mod = dialect.load()
    assert mod.WIRE_PROTOCOL_VERSION == "2.0"
    for name in ("HEARTBEAT", "ODOMETRY", "VISION_POSITION_ESTIMATE"):
        assert hasattr(mod, f"MAVLINK_MSG_ID_{name}")


def test_generation_is_deterministic(tmp_path):
    a = dialect.generate_python(tmp_path / "a")
    b = dialect.generate_python(tmp_path / "b")
    assert a.read_bytes() == b.read_bytes()
    assert dialect.source_digest() in (tmp_path / "a" / "_digest.py").read_text()
    # the package's copy is the same generator output
    assert a.read_bytes() == (dialect.GENERATED_DIR / "colloc.py").read_bytes()


def test_cli_writes_c_headers(tmp_path):
    assert dialect.main(["--c-out", str(tmp_path / "c")]) == 0
    header = tmp_path / "c" / "colloc" / "mavlink_msg_colloc_observation.h"
    assert header.is_file()
    assert "MAVLINK_MSG_ID_COLLOC_OBSERVATION 42740" in header.read_text()


C_DECODER = textwrap.dedent(r"""
    #include <stdio.h>
    #include "colloc/mavlink.h"
    int main(void) {
        mavlink_message_t msg; mavlink_status_t st; int c, n = 0;
        while ((c = getchar()) != EOF) {
            if (mavlink_parse_char(MAVLINK_COMM_0, (uint8_t)c, &msg, &st)) {
                if (msg.msgid != MAVLINK_MSG_ID_COLLOC_OBSERVATION) continue;
                mavlink_colloc_observation_t o;
                mavlink_msg_colloc_observation_decode(&msg, &o);
                printf("%u %u %u %llu %.9g %.9g %.9g %.9g %u %d\n", msg.sysid, o.observer,
                       o.target, (unsigned long long)o.t_capture_us, o.range_m, o.bearing_rad,
                       o.var_range_m2, o.var_bearing_rad2, o.flags,
                       (msg.incompat_flags & MAVLINK_IFLAG_SIGNED) != 0);
                n++;
            }
        }
        return n == 0;
    }
""")


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
def test_c_headers_decode_our_observation_bytes(tmp_path, key):
    inc = dialect.generate_c(tmp_path / "inc")
    src = tmp_path / "decode.c"
    src.write_text(C_DECODER)
    exe = tmp_path / "decode"
    subprocess.run(["gcc", "-std=c99", "-O1", "-Wall", "-Werror", "-Wno-address-of-packed-member",
                    f"-I{inc}", str(src), "-o", str(exe)], check=True, capture_output=True)
    pub = ObservationPublisher(["udpout:127.0.0.1:9"], key, system_id=7)
    obs = [Observation(7, 3, 1_700_000_000_123_456 + i, 4.25 + i, -0.5, 1e-4, 2e-5)
           for i in range(3)]
    stream = b"\x00\x01garbage" + b"".join(pub.encode(o) for o in obs)
    pub.close()
    out = subprocess.run([str(exe)], input=stream, capture_output=True, check=True).stdout
    lines = out.decode().split("\n")[:-1]
    assert len(lines) == 3
    for o, line in zip(obs, lines, strict=True):
        f = line.split()
        assert [int(v) for v in f[:4]] == [7, 7, 3, o.t_capture_us]
        assert float(f[4]) == pytest.approx(o.range_m, rel=1e-7)
        assert float(f[5]) == pytest.approx(o.bearing_rad, rel=1e-7)
        assert float(f[6]) == pytest.approx(o.var_range_m2, rel=1e-6)
        assert float(f[7]) == pytest.approx(o.var_bearing_rad2, rel=1e-6)
        assert int(f[8]) == 3 and int(f[9]) == 1
