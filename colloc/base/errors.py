"""The exception hierarchy. Everything colloc raises on purpose derives from CollocError."""

from __future__ import annotations


class CollocError(Exception):
    """Base of every colloc error; never raised directly."""


class ConfigError(CollocError, ValueError):
    """A configuration file or option is wrong; the message names the key and the file."""


class DeviceTimeout(CollocError, TimeoutError):
    """A device did not answer before its deadline."""


class BusError(CollocError, OSError):
    """An I2C/serial bus transaction failed after bounded retries."""


class PacketError(CollocError, ValueError):
    """A packet is malformed: bad header, length, CRC, or truncated."""


class ServoError(CollocError):
    """A servo answered with a non-zero error byte (see ``error`` for the decoded IntEnum)."""

    def __init__(self, message: str, error=None, hardware_alert: bool = False):
        super().__init__(message)
        self.error = error
        self.hardware_alert = hardware_alert


class MeasurementError(CollocError):
    """A sensor produced no valid measurement (no signal, overflow, health fault...)."""


class CameraError(CollocError):
    """A camera could not be opened or stopped delivering frames."""


class EstimationError(CollocError, ValueError):
    """An estimator was given input it cannot use (too few points, ill-conditioned geometry)."""
