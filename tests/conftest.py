"""Shared fixtures and markers of the test suite."""
from __future__ import annotations

import pytest

from hil.config import load_sim_config
from hil.resources import DEFAULT_DAEMON_CONFIG, DEFAULT_EMULATOR_CONFIG


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "vcan: needs vcan0 (scripts/test runs these inside scripts/with-vcan)")
    config.addinivalue_line("markers", "vm: tests of scripts/with-vcan itself (boots its VM from the host)")
    config.addinivalue_line("markers", "netns: runs processes over udp_multicast inside a private network namespace")


@pytest.fixture(scope="session")
def sim_config():
    """(SimSection, PlantSection) of the shipped config files."""
    return load_sim_config(DEFAULT_DAEMON_CONFIG, DEFAULT_EMULATOR_CONFIG)
