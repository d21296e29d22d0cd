"""The real emulator and daemon on SocketCAN vcan0 (scripts/test runs this inside scripts/with-vcan).

Code in the VM runs 15-20x slower than on the host, so these runs are lock-step:
the result must not depend on the transport.  One short run (the golden trace's
experiment, 2.5 s) rather than two long ones: a process start alone takes 20-40 s
in the VM.
"""
from __future__ import annotations

import subprocess

import pytest

from tests.procs import ROOT, demo_json, golden_lockstep

pytestmark = pytest.mark.vcan


@pytest.fixture(scope="module", autouse=True)
def _vcan0():
    state = subprocess.run(["ip", "-details", "link", "show", "vcan0"], capture_output=True, text=True)
    if state.returncode != 0 or "vcan" not in state.stdout:
        pytest.fail("vcan0 is missing: run these tests through scripts/with-vcan (scripts/test does)", pytrace=False)


@pytest.fixture(scope="module")
def vcan_run():
    """The golden trace's lock-step experiment (ARDSC, case 2, 2.5 s) over vcan0."""
    meta, args = golden_lockstep()
    return meta, demo_json(*args, "--bus", "vcan", timeout=900)


def test_vcan_lockstep_runs_clean(vcan_run):
    _, vcan = vcan_run
    assert vcan["exit_status"] == {"daemon": 0, "emulator": 0} and vcan["faults"] == []
    assert vcan["frames"]["rejected"] == {} and sum(vcan["frames_lost"].values()) == 0
    # a lock-step resend (liveness backstop after emulator.lockstep_resend_s of silence) changes the sequence
    assert vcan["emulator"]["resends"] == 0


def test_transport_does_not_change_the_result(vcan_run):
    """Every command bit-identical to the golden trace's run over udp_multicast on the host (the VM runs
    the kernels as Python, VCCS_HIL_JIT=0): neither the transport nor the JIT may change a bit, so the
    tracking is that of the host's lock-step band tests (tests/test_bus_integration.py)."""
    meta, vcan = vcan_run
    assert vcan["commands_sha256"] == meta["result"]["commands_sha256"], \
        "different commands over vcan0 than in tests/data (re-recorded after an intended change? see its README)"


def test_can_fd_over_socketcan_the_same_commands_and_candump_sees_fd_frames():
    """dbc/vccs_fd.dbc on SocketCAN with CAN FD (vcan0 at MTU 72, profile vcan_fd): encoder and pressures in one
    16-byte FD frame, the commands bit-identical to the golden run's two classical frames, and candump shows the
    frames as FD (its ``##``)."""
    meta, args = golden_lockstep()
    dump = subprocess.Popen(["candump", "-L", "-n", "20", "vcan0,118:7FF"], stdout=subprocess.PIPE, text=True)
    try:
        run = demo_json(*args, "--bus", "vcan_fd", "--config", str(ROOT / "config" / "can_fd" / "daemon.yaml"),
                        "--plant-config", str(ROOT / "config" / "can_fd" / "emulator.yaml"), timeout=900)
        lines = dump.communicate(timeout=60)[0].splitlines()
    finally:
        if dump.poll() is None:
            dump.kill()
            dump.wait()
    assert run["exit_status"] == {"daemon": 0, "emulator": 0} and run["faults"] == [], run["faults"]
    assert run["frames"]["rejected"] == {} and run["frames"]["received"]["SensorFrame"] > 0
    assert run["commands_sha256"] == meta["result"]["commands_sha256"]
    assert len(lines) == 20 and all(" 118##" in line for line in lines), lines

