"""The XL430 control table: addresses the design relies on, and the table's own consistency."""

import math

import pytest

from colloc.base.errors import ConfigError
from colloc.drivers import dxl_control_table as ct


def test_addresses_the_project_relies_on():
    expected = {"model_number": (0, 2), "id": (7, 1), "baud_rate": (8, 1),
                "operating_mode": (11, 1), "torque_enable": (64, 1),
                "hardware_error_status": (70, 1), "profile_velocity": (112, 4),
                "goal_position": (116, 4), "moving": (122, 1), "present_position": (132, 4)}
    for name, (address, size) in expected.items():
        f = ct.field(name)
        assert (f.address, f.size) == (address, size), name
    assert ct.FIELDS["model_number"].default == ct.MODEL_NUMBER_XL430_W250 == 1060
    assert ct.FIELDS["operating_mode"].default == ct.OperatingMode.POSITION == 3
    assert ct.OperatingMode.EXTENDED_POSITION == 4
    assert ct.BAUD_RATES[ct.FIELDS["baud_rate"].default] == 57600


def test_rows_do_not_overlap_and_fit_the_table():
    rows = sorted(ct.XL430_W250, key=lambda f: f.address)
    for a, b in zip(rows, rows[1:], strict=False):
        assert a.end <= b.address, (a.name, b.name)
    assert rows[-1].end == ct.TABLE_SIZE
    assert len(ct.FIELDS) == len(ct.XL430_W250)


def test_defaults_are_in_range_and_eeprom_is_below_64():
    for f in ct.XL430_W250:
        if f.default is not None:
            assert f.in_range(f.default), f.name
            assert f.decode(f.encode(f.default)) == f.default
        assert f.eeprom == (f.address < 64)
    assert ct.FIELDS["torque_enable"].eeprom is False and ct.FIELDS["operating_mode"].eeprom


def test_signed_encoding_and_lookup():
    pos = ct.field("present_position")
    assert pos.decode(pos.encode(-5)) == -5 and pos.encode(-1) == b"\xff\xff\xff\xff"
    with pytest.raises(ConfigError):
        ct.field("torque_enable").encode(256)
    with pytest.raises(ConfigError, match="goal"):
        ct.field("goal_postion")
    assert ct.field_at(116).name == "goal_position" and ct.field_at(117) is None
    assert [f.name for f in ct.fields_in(112, 8)] == ["profile_velocity", "goal_position"]


def test_unit_conversions():
    assert ct.counts_to_rad(4096) == pytest.approx(2 * math.pi)
    assert ct.rad_to_counts(math.pi) == pytest.approx(2048)
    # 0.229 rev/min per unit
    assert ct.velocity_units_to_rad_s(100) == pytest.approx(22.9 * 2 * math.pi / 60)
    assert ct.rad_s_to_velocity_units(ct.velocity_units_to_rad_s(123)) == 123
    assert ct.rad_s_to_velocity_units(1e-9) == 1  # never 0, which means "unlimited"
