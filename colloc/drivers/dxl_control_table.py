"""The XL430-W250-T control table as data (ROBOTIS e-Manual, "XL430-W250-T", firmware v45+).

Each row: address, size in bytes, access, default, valid range. EEPROM rows (address < 64) can
only be written while Torque Enable (64) is 0; the servo answers ACCESS (0x07) otherwise.
Multi-byte values are little endian; rows marked signed are two's complement.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from colloc.base.errors import ConfigError

MODEL_NUMBER_XL430_W250 = 1060
COUNTS_PER_REV = 4096
RAD_PER_COUNT = 2.0 * math.pi / COUNTS_PER_REV
VELOCITY_UNIT_RPM = 0.229  # Profile Velocity, Velocity Limit, Present Velocity units
EXTENDED_POSITION_LIMIT = 1_048_575  # Goal Position range in extended position mode (+-)
EEPROM_END = 64  # addresses below this are EEPROM
TABLE_SIZE = 662  # Indirect Data 56 is the last byte (661)

# Baud Rate (8) value -> bits per second.
BAUD_RATES = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000,
              6: 4_000_000, 7: 4_500_000}


class OperatingMode(enum.IntEnum):
    VELOCITY = 1
    POSITION = 3
    EXTENDED_POSITION = 4
    PWM = 16


class HardwareError(enum.IntFlag):
    """Hardware Error Status (70) and Shutdown (63) bits."""

    NONE = 0
    INPUT_VOLTAGE = 0x01
    OVERHEATING = 0x04
    MOTOR_ENCODER = 0x08
    ELECTRICAL_SHOCK = 0x10
    OVERLOAD = 0x20


@dataclass(frozen=True, slots=True)
class Field:
    name: str
    address: int
    size: int
    access: str  # "R" or "RW"
    default: int | None  # None: set by the device at run time
    minimum: int | None = None
    maximum: int | None = None
    signed: bool = False

    @property
    def writable(self) -> bool:
        return self.access == "RW"

    @property
    def eeprom(self) -> bool:
        return self.address < EEPROM_END

    @property
    def end(self) -> int:
        return self.address + self.size

    def encode(self, value: int) -> bytes:
        """``value`` as the field's little-endian bytes; ConfigError if it does not fit."""
        value = int(value)
        try:
            return value.to_bytes(self.size, "little", signed=self.signed)
        except OverflowError:
            raise ConfigError(f"{self.name}: {value} does not fit {self.size} bytes") from None

    def decode(self, data: bytes) -> int:
        if len(data) != self.size:
            raise ConfigError(f"{self.name}: expected {self.size} bytes, got {len(data)}")
        return int.from_bytes(data, "little", signed=self.signed)

    def in_range(self, value: int) -> bool:
        lo = -math.inf if self.minimum is None else self.minimum
        hi = math.inf if self.maximum is None else self.maximum
        return lo <= value <= hi


def _indirect() -> list[Field]:
    rows = []
    for k in range(56):
        addr = 168 + 2 * k if k < 28 else 578 + 2 * (k - 28)
        data = 224 + k if k < 28 else 634 + (k - 28)
        rows.append(Field(f"indirect_address_{k + 1}", addr, 2, "RW", data, 64, 661))
        rows.append(Field(f"indirect_data_{k + 1}", data, 1, "RW", 0, 0, 255))
    return rows


XL430_W250 = (
    # EEPROM
    Field("model_number", 0, 2, "R", MODEL_NUMBER_XL430_W250),
    Field("model_information", 2, 4, "R", 0),
    Field("firmware_version", 6, 1, "R", 46),
    Field("id", 7, 1, "RW", 1, 0, 252),
    Field("baud_rate", 8, 1, "RW", 1, 0, 7),
    Field("return_delay_time", 9, 1, "RW", 250, 0, 254),  # 2 us units
    Field("drive_mode", 10, 1, "RW", 0, 0, 5),
    Field("operating_mode", 11, 1, "RW", 3, 0, 16),
    Field("secondary_id", 12, 1, "RW", 255, 0, 255),
    Field("protocol_type", 13, 1, "RW", 2, 1, 2),
    Field("homing_offset", 20, 4, "RW", 0, -1_044_479, 1_044_479, signed=True),
    Field("moving_threshold", 24, 4, "RW", 10, 0, 1023),
    Field("temperature_limit", 31, 1, "RW", 72, 0, 100),
    Field("max_voltage_limit", 32, 2, "RW", 140, 60, 140),
    Field("min_voltage_limit", 34, 2, "RW", 60, 60, 140),
    Field("pwm_limit", 36, 2, "RW", 885, 0, 885),
    Field("velocity_limit", 44, 4, "RW", 265, 0, 1023),
    Field("max_position_limit", 48, 4, "RW", 4095, 0, 4095),
    Field("min_position_limit", 52, 4, "RW", 0, 0, 4095),
    Field("startup_configuration", 60, 1, "RW", 0, 0, 3),
    Field("shutdown", 63, 1, "RW", 52, 0, 255),
    # RAM
    Field("torque_enable", 64, 1, "RW", 0, 0, 1),
    Field("led", 65, 1, "RW", 0, 0, 1),
    Field("status_return_level", 68, 1, "RW", 2, 0, 2),
    Field("registered_instruction", 69, 1, "R", 0),
    Field("hardware_error_status", 70, 1, "R", 0),
    Field("velocity_i_gain", 76, 2, "RW", 1000, 0, 16383),
    Field("velocity_p_gain", 78, 2, "RW", 100, 0, 16383),
    Field("position_d_gain", 80, 2, "RW", 4000, 0, 16383),
    Field("position_i_gain", 82, 2, "RW", 0, 0, 16383),
    Field("position_p_gain", 84, 2, "RW", 640, 0, 16383),
    Field("feedforward_2nd_gain", 88, 2, "RW", 0, 0, 16383),
    Field("feedforward_1st_gain", 90, 2, "RW", 0, 0, 16383),
    Field("bus_watchdog", 98, 1, "RW", 0, 0, 127),
    Field("goal_pwm", 100, 2, "RW", 0, -885, 885, signed=True),
    Field("goal_velocity", 104, 4, "RW", 0, -1023, 1023, signed=True),
    Field("profile_acceleration", 108, 4, "RW", 0, 0, 32767),
    Field("profile_velocity", 112, 4, "RW", 0, 0, 32767),
    # range checked against the position limits by the servo (DATA_LIMIT), see the e-Manual
    Field("goal_position", 116, 4, "RW", 0, -EXTENDED_POSITION_LIMIT, EXTENDED_POSITION_LIMIT,
          signed=True),
    Field("realtime_tick", 120, 2, "R", 0),
    Field("moving", 122, 1, "R", 0),
    Field("moving_status", 123, 1, "R", 0),
    Field("present_pwm", 124, 2, "R", 0, signed=True),
    Field("present_load", 126, 2, "R", 0, signed=True),
    Field("present_velocity", 128, 4, "R", 0, signed=True),
    Field("present_position", 132, 4, "R", 0, signed=True),
    Field("velocity_trajectory", 136, 4, "R", 0, signed=True),
    Field("position_trajectory", 140, 4, "R", 0, signed=True),
    Field("present_input_voltage", 144, 2, "R", 111),
    Field("present_temperature", 146, 1, "R", 30),
    Field("backup_ready", 147, 1, "R", 0),
    *_indirect(),
)

FIELDS = {f.name: f for f in XL430_W250}
_BY_ADDRESS = {f.address: f for f in XL430_W250}


def field(name: str) -> Field:
    """The row called ``name``; ConfigError (listing close names) if there is none."""
    try:
        return FIELDS[name]
    except KeyError:
        close = [n for n in FIELDS if name.split("_")[0] in n][:5]
        raise ConfigError(f"no control-table field {name!r} (did you mean {close}?)") from None


def field_at(address: int) -> Field | None:
    """The row starting at ``address``, or None."""
    return _BY_ADDRESS.get(address)


def fields_in(address: int, length: int) -> list[Field]:
    """Rows overlapping the byte span [address, address + length)."""
    return [f for f in XL430_W250 if f.address < address + length and address < f.end]


def counts_to_rad(counts: float) -> float:
    return counts * RAD_PER_COUNT


def rad_to_counts(angle_rad: float) -> float:
    return angle_rad / RAD_PER_COUNT


def velocity_units_to_rad_s(units: float) -> float:
    return units * VELOCITY_UNIT_RPM * 2.0 * math.pi / 60.0


def rad_s_to_velocity_units(rad_s: float) -> int:
    """Nearest Profile Velocity value for ``rad_s`` (at least 1: 0 would mean "no limit")."""
    return max(1, round(rad_s * 60.0 / (2.0 * math.pi * VELOCITY_UNIT_RPM)))
