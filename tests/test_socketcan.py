"""The real emulator and daemon on SocketCAN vcan0 (scripts/test runs this inside scripts/with-vcan).

Code in the VM runs 15-20x slower than on the host, so these runs are lock-step:
the result must not depend on the transport.
"""
from __future__ import annotations

import subprocess

import pytest

from tests.procs import demo_json

pytestmark = pytest.mark.vcan


@pytest.fixture(scope="module", autouse=True)
def _vcan0():
    state = subprocess.run(["ip", "-details", "link", "show", "vcan0"], capture_output=True, text=True)
    if state.returncode != 0 or "vcan" not in state.stdout:
        pytest.fail("vcan0 is missing: run these tests through scripts/with-vcan (scripts/test does)", pytrace=False)


@pytest.fixture(scope="module")
def udp_and_vcan():
    """The same lock-step experiment over udp_multicast (hil demo makes its private namespace) and vcan0."""
    args = ("--lockstep", "--controller", "ardsc", "--case", "2", "--duration", "7")
    return demo_json(*args, "--bus", "udp_multicast", timeout=900), demo_json(*args, "--bus", "vcan", timeout=900)


def test_vcan_lockstep_tracks_inside_the_band(udp_and_vcan):
    _, vcan = udp_and_vcan
    assert vcan["exit_status"] == {"daemon": 0, "emulator": 0} and vcan["faults"] == []
    assert -0.5 <= vcan["steady"]["e_min_mm"] and vcan["steady"]["e_max_mm"] <= 0.5, vcan["steady"]
    assert vcan["frames"]["rejected"] == {} and sum(vcan["frames_lost"].values()) == 0


def test_transport_does_not_change_the_result(udp_and_vcan):
    udp, vcan = udp_and_vcan
    # a lock-step resend (liveness backstop after emulator.lockstep_resend_s of silence) changes the sequence
    assert udp["emulator"]["resends"] == 0 and vcan["emulator"]["resends"] == 0
    assert vcan["commands_sha256"] == udp["commands_sha256"]
    assert vcan["steady"] == udp["steady"]
