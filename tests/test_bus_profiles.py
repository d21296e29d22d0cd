"""Bus profiles: resolution, validation, the network-namespace guard, receive filters."""
from __future__ import annotations

import can
import pytest

from hil.transport import bus
from hil.transport.bus import BusError, open_bus, resolve_profile
from hil.schema import ConfigError


def test_shipped_profiles_resolve():
    assert resolve_profile("vcan", "x.yaml") == {"interface": "socketcan", "channel": "vcan0"}
    assert resolve_profile("can0", "x.yaml")["channel"] == "can0"
    assert resolve_profile("udp_multicast", "x.yaml")["hop_limit"] == 0
    assert resolve_profile("env", "x.yaml") == {}  # python-can's CAN_INTERFACE / ~/.canrc apply


@pytest.mark.parametrize("value, message", [
    ("nosuch", "x.yaml: bus: expected a bus profile name"),
    ({"interface": "udp_multicast", "hop_limit": 1}, "x.yaml: bus.hop_limit: expected 0"),
    ({"interface": "hil_udp_multicast", "hop_limit": 1}, "x.yaml: bus.hop_limit: expected 0"),
    ({"interface": "carrier-pigeon"}, "x.yaml: bus.interface: expected a python-can interface"),
    (42, "x.yaml: bus: expected a bus profile name or a mapping"),
])
def test_bad_profiles_are_config_errors(value, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        resolve_profile(value, "x.yaml")


def test_udp_multicast_refused_outside_a_private_namespace(monkeypatch):
    monkeypatch.setattr(bus, "only_loopback", lambda: False)
    with pytest.raises(BusError, match="private network namespace"):
        open_bus(resolve_profile("udp_multicast", "x.yaml"), [(0x110, False)])


def test_receive_filters_drop_other_ids():
    rx = open_bus({"interface": "virtual", "channel": "filters-test"}, [(0x110, False), (0x111, False)])
    tx = can.Bus(interface="virtual", channel="filters-test")
    try:
        for can_id in (0x100, 0x110, 0x7FF, 0x111):
            tx.send(can.Message(arbitration_id=can_id, data=b"\0" * 8, is_extended_id=False))
        got = [rx.recv(0.1) for _ in range(3)]
        assert [m.arbitration_id for m in got if m is not None] == [0x110, 0x111]
    finally:
        rx.shutdown()
        tx.shutdown()
