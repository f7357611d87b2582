"""The SITL helper lives in colloc.apps.sitl (the closed-loop demo uses it too)."""

from colloc.apps.sitl import DEFAULT_BINARY, HOME_LLA, Sitl, binary, ned_from_lla

__all__ = ["DEFAULT_BINARY", "HOME_LLA", "Sitl", "binary", "ned_from_lla"]
