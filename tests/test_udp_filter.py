"""The kernel receive filter of udp_multicast (hil.udp_filter): what reaches python-can at all."""
from __future__ import annotations

import time

import can
import pytest

from hil import udp_filter
from hil.bus import open_bus
from tests.procs import require_private_netns

PROFILE = {"interface": "udp_multicast", "channel": "239.74.163.9", "hop_limit": 0}
# every msgpack encoding of an ID (fixint, uint8, uint16, uint32) and both ID types
WANTED = [(0x5A, False), (0xA5, False), (0x100, False), (0x7A5, False), (0x110, True), (0x1ABCDEF, True)]
OTHERS = [(0x5B, False), (0xA5, True), (0x110, False), (0x100, True), (0x1ABCDEE, True), (0x7FF, False)]


def test_layout_of_the_installed_python_can_is_the_expected_one():
    assert udp_filter.layout_matches()


def test_no_filter_for_no_ids():
    """python-can reads an empty filter list as every frame: the kernel must not drop anything then."""
    assert udp_filter.attach(object(), []) is False


@pytest.mark.netns
def test_only_wanted_ids_reach_the_socket():
    require_private_netns()
    rx = open_bus(PROFILE, WANTED)
    tx = can.Bus(**PROFILE)
    try:
        for frame_id, ext in OTHERS + WANTED + OTHERS:
            tx.send(can.Message(arbitration_id=frame_id, is_extended_id=ext, data=bytes(8)))
        time.sleep(0.05)
        got = []
        while (msg := rx._recv_internal(timeout=0.1)[0]) is not None:  # below python-can's own filtering
            got.append((msg.arbitration_id, msg.is_extended_id))
    finally:
        rx.shutdown()
        tx.shutdown()
    assert got == WANTED


@pytest.mark.netns
def test_own_frames_stay_in_the_kernel():
    """The reason for the filter: a bus that sends ID a and reads ID b gets no datagram of its own back."""
    require_private_netns()
    node = open_bus(PROFILE, [(0x110, False)])
    peer = can.Bus(**PROFILE)
    try:
        for _ in range(20):
            node.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(8)))
        peer.send(can.Message(arbitration_id=0x110, is_extended_id=False, data=bytes(8)))
        time.sleep(0.05)
        first = node._recv_internal(timeout=0.5)[0]
        assert first is not None and first.arbitration_id == 0x110
        assert node._recv_internal(timeout=0.05)[0] is None
        seen = 0
        while peer._recv_internal(timeout=0.05)[0] is not None:   # the peer, unfiltered, got all 21
            seen += 1
        assert seen == 21
    finally:
        node.shutdown()
        peer.shutdown()
