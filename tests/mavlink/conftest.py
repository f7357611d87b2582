"""Fixtures for the MAVLink tests: keys, a loopback port, a clean environment."""

from __future__ import annotations

import pytest
from mavhelpers import free_udp_port


@pytest.fixture
def key() -> bytes:
    return bytes(range(32))


@pytest.fixture
def other_key() -> bytes:
    return bytes(range(1, 33))


@pytest.fixture
def udp_port() -> int:
    return free_udp_port()


@pytest.fixture(autouse=True)
def _env(tmp_path_factory, monkeypatch):
    # MAVSDK and the dialect cache write under HOME; keep them out of the real one
    monkeypatch.setenv("HOME", str(tmp_path_factory.mktemp("home")))
    # without MAVLINK20, pymavlink's mavutil picks its MAVLink 1 dialect, which ignores
    # signatures: every pymavlink peer in these tests is a MAVLink 2 one
    monkeypatch.setenv("MAVLINK20", "1")
