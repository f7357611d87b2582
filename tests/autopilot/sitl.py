"""The SITL helper lives in colloc.sitl (the closed-loop demo uses it too)."""

from colloc.sitl import DEFAULT_BINARY, HOME_LLA, Sitl, binary, ned_from_lla

__all__ = ["DEFAULT_BINARY", "HOME_LLA", "Sitl", "binary", "ned_from_lla"]
