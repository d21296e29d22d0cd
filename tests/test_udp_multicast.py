"""hil_udp_multicast (hil/transport/udp_multicast: bus, wire, kernel_filter): python-can's wire, a lean path, kernel filters.

The codec tests run anywhere; the bus tests send IP multicast and run inside a
private network namespace (network rule), each on a group of its own.
"""
from __future__ import annotations

import itertools
import logging
import math
import socket
import time

import can
import msgpack
import pytest
from can.interfaces.udp_multicast import UdpMulticastBus as StockBus
from can.interfaces.udp_multicast.utils import pack_message, unpack_message
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hil.transport.udp_multicast import bus as udp_bus

from hil.transport.udp_multicast import wire as udp_wire
from hil.transport.bus import BusError, is_ip_multicast, open_bus, resolve_profile
from hil.schema import ConfigError
from hil.transport.udp_multicast.bus import UdpMulticastBus
from tests.procs import require_private_netns

SETTINGS = settings(max_examples=400, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
_groups = itertools.count(20)
# every msgpack encoding of an ID (fixint, uint8, uint16, uint32) and both ID types
WANTED = [(0x5A, False), (0xA5, False), (0x100, False), (0x7A5, False), (0x110, True), (0x1ABCDEF, True)]
OTHERS = [(0x5B, False), (0xA5, True), (0x110, False), (0x100, True), (0x1ABCDEE, True), (0x7FF, False)]


def exact(pairs: list[tuple[int, bool]]) -> list[dict]:
    return [{"can_id": i, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext} for i, ext in pairs]


def frame(can_id: int, ext: bool, data: bytes = bytes(8)) -> can.Message:
    return can.Message(arbitration_id=can_id, is_extended_id=ext, data=data)


# ------------------------------------------------------------------ the wire, in process

classic = st.builds(
    lambda arb, ext, data, ts: can.Message(timestamp=ts, arbitration_id=arb % (1 << (29 if ext else 11)),
                                           is_extended_id=ext, data=data),
    st.integers(0, (1 << 29) - 1), st.booleans(), st.binary(max_size=8),
    st.floats(allow_nan=False, allow_infinity=False, min_value=0))

flag = st.one_of(st.booleans(), st.integers(0, 2))
anything = st.builds(
    lambda ts, arb, ext, rtr, err, ch, dlc, data, fd, brs, esi: can.Message(
        timestamp=ts, arbitration_id=arb, is_extended_id=ext, is_remote_frame=rtr, is_error_frame=err, channel=ch,
        dlc=dlc, data=data, is_fd=fd, bitrate_switch=brs, error_state_indicator=esi, check=False),
    st.one_of(st.floats(), st.integers(0, 1 << 40)),
    st.one_of(st.integers(-5, (1 << 33)), st.sampled_from([0x7F, 0x80, 0xFF, 0x100, 0xFFFF, 0x10000, 0x7FF, 0x800,
                                                          0x1FFFFFFF, 0x20000000, (1 << 32) - 1, 1 << 32])),
    flag, flag, flag, st.one_of(st.none(), st.text(max_size=5), st.integers(0, 3)),
    st.one_of(st.none(), st.integers(-1, 70)), st.binary(max_size=64), flag, flag, flag)


def decode(datagram: bytes, timestamp: float) -> can.Message:
    """What the bus makes of a datagram: the lean decode, else python-can's (raises CanOperationError)."""
    msg = udp_wire.unpack_canonical(datagram, timestamp)
    return msg if msg is not None else udp_wire.unpack_any(datagram, timestamp)


def stock_decode(datagram: bytes, timestamp: float) -> can.Message | None:
    """python-can's receiver (UdpMulticastBus._recv_internal): None where it raises."""
    try:
        return unpack_message(datagram, replace={"timestamp": timestamp}, check=True)
    except Exception:  # noqa: BLE001 - python-can wraps everything into CanOperationError
        return None


def same(a: can.Message, b: can.Message) -> bool:
    fields = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc",
              "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")
    return all(getattr(a, f) == getattr(b, f) and type(getattr(a, f)) is type(getattr(b, f)) for f in fields)


def test_the_installed_python_can_packs_as_the_lean_layout_expects():
    """Fails loudly when a python-can release changes its datagram: the fast paths are then off."""
    assert udp_wire.CANONICAL
    assert udp_wire.pack is udp_wire._pack_lean and udp_wire.unpack_canonical is udp_wire._unpack_lean


@SETTINGS
@given(classic)
def test_lean_pack_of_classic_frames_is_pack_message_byte_for_byte(msg):
    datagram = udp_wire.pack(msg)
    assert datagram == pack_message(msg)
    assert udp_wire.unpack_canonical(datagram, 5.0) is not None   # and the lean decode takes it


@SETTINGS
@given(anything)
@example(can.Message(arbitration_id=0x110, is_extended_id=False, data=bytes(8), timestamp=0))  # an int timestamp
def test_pack_is_pack_message_for_every_field_python_can_packs(msg):
    assert udp_wire.pack(msg) == pack_message(msg)


@SETTINGS
@given(st.one_of(classic, anything), st.floats(min_value=0, max_value=2e9, allow_nan=False))
def test_decode_equals_python_cans_or_both_refuse(msg, timestamp):
    datagram = pack_message(msg)
    theirs = stock_decode(datagram, timestamp)
    if theirs is None:
        with pytest.raises(can.CanOperationError, match="could not unpack a received datagram"):
            decode(datagram, timestamp)
    else:
        assert same(decode(datagram, timestamp), theirs)


def _mutations():
    good = pack_message(frame(0x1ABCDEF, True, b"\x01\x02\x03"))
    return st.one_of(
        st.binary(max_size=200),                                                         # garbage
        st.integers(0, len(good) - 1).map(lambda n: good[:n]),                           # truncated
        st.tuples(st.integers(0, len(good) - 1), st.integers(0, 255)).map(               # one byte changed
            lambda c: good[:c[0]] + bytes((c[1],)) + good[c[0] + 1:]))


@SETTINGS
@given(_mutations())
def test_a_damaged_datagram_is_refused_or_read_as_python_can_reads_it(datagram):
    """Never a wrong frame: what the lean decode accepts, python-can accepts the same; the rest is an error."""
    theirs = stock_decode(datagram, 7.0)
    try:
        ours = decode(datagram, 7.0)
    except can.CanOperationError:
        return            # refused (python-can may accept a map with keys missing: we do not)
    assert theirs is not None and same(ours, theirs)


def _datagram(**change) -> bytes:
    fields = msgpack.unpackb(pack_message(frame(0x110, False)))
    fields.update(change)
    return msgpack.packb({k: v for k, v in fields.items() if v is not ...}, use_bin_type=True)


def _lengths_lie(n: int) -> bytes:
    """A 3-byte data frame whose DLC and bin length both say ``n``: msgpack then reads the rest as garbage."""
    datagram = bytearray(pack_message(frame(0x110, False, b"\x01\x02\x03")))
    datagram[datagram.index(b"\xa3dlc") + 4] = n
    datagram[datagram.index(b"\xa4data\xc4") + 6] = n
    return bytes(datagram)


@pytest.mark.parametrize("datagram, says", [
    (_lengths_lie(2), "not msgpack"),
    (_lengths_lie(4), "not msgpack"),
    (b"", "not msgpack"),
    (b"\xc1garbage", "not msgpack"),
    (pack_message(frame(0x110, False))[:-3], "not msgpack"),
    (msgpack.packb([1, 2, 3]), "expected a map .*, got list"),
    (_datagram(dlc=...), r"keys missing \['dlc'\], unknown keys \[\]"),
    (_datagram(extra=1), r"keys missing \[\], unknown keys \['extra'\]"),
    (_datagram(arbitration_id="0x110"), "not a valid CAN frame"),
    (_datagram(arbitration_id=0x800), "Normal arbitration IDs must be less than 2\\^11"),
    (_datagram(dlc=7), "the DLC and the length of the data must match"),
    (_datagram(data="text"), "not a valid CAN frame"),
    (_datagram(is_remote_frame=True, is_error_frame=True), "remote and an error frame"),
])
def test_malformed_datagrams_are_can_operation_errors_that_say_what_is_wrong(datagram, says):
    assert udp_wire.unpack_canonical(datagram, 1.0) is None
    with pytest.raises(can.CanOperationError, match=says):
        udp_wire.unpack_any(datagram, 1.0)


def test_the_lean_decode_builds_python_cans_message():
    datagram = pack_message(frame(0x7A5, False, b"\x00\xff"))
    ours = udp_wire.unpack_canonical(datagram, 1234.5)
    assert same(ours, unpack_message(datagram, replace={"timestamp": 1234.5}, check=True))
    assert type(ours.data) is bytearray and ours.is_rx and ours.timestamp == 1234.5


# ------------------------------------------------------------------ profiles and open_bus


def test_both_interfaces_are_ip_multicast_and_must_keep_datagrams_on_the_host():
    assert resolve_profile("udp_multicast", "x.yaml") == {"interface": udp_bus.INTERFACE, "channel": "239.74.163.2",
                                                          "hop_limit": 0}
    assert resolve_profile("udp_multicast_stock", "x.yaml")["interface"] == "udp_multicast"
    assert is_ip_multicast({"interface": "udp_multicast"}) and is_ip_multicast({"interface": udp_bus.INTERFACE})
    assert not is_ip_multicast({"interface": "socketcan", "channel": "vcan0"}) and not is_ip_multicast({})
    with pytest.raises(ConfigError, match=r"x\.yaml: bus\.hop_limit: expected 0"):
        resolve_profile({"interface": udp_bus.INTERFACE, "channel": "239.74.163.2"}, "x.yaml")
    with pytest.raises(ConfigError, match=r"x\.yaml: bus\.bitrate: expected one of the known keys"):
        resolve_profile({"interface": udp_bus.INTERFACE, "hop_limit": 0, "bitrate": 500_000}, "x.yaml")


def test_refused_outside_a_private_namespace(monkeypatch):
    from hil.transport import bus
    monkeypatch.setattr(bus, "only_loopback", lambda: False)
    with pytest.raises(BusError, match="hil_udp_multicast sends IP multicast"):
        open_bus(resolve_profile("udp_multicast", "x.yaml"), [(0x110, False)])


def test_the_entry_point_is_declared_under_the_interface_name():
    import tomllib
    from tests.procs import ROOT
    points = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["can.interface"]
    assert points == {udp_bus.INTERFACE: "hil.transport.udp_multicast.bus:UdpMulticastBus"}


# ------------------------------------------------------------------ on the wire (private network namespace)


@pytest.fixture
def group():
    """A multicast group of this test's own (tests in parallel processes would otherwise see each other)."""
    require_private_netns()
    return f"239.74.163.{next(_groups)}"


@pytest.fixture
def buses(group):
    made = []

    def make(cls=UdpMulticastBus, **kw):
        bus = cls(channel=group, hop_limit=0, **kw)
        made.append(bus)
        return bus
    yield make
    for bus in made:
        bus.shutdown()


def below(bus: UdpMulticastBus, timeout: float = 0.2) -> list[tuple[tuple[int, bool], bool]]:
    """What reaches the bus below python-can's filtering: ((ID, extended), already filtered) per datagram."""
    got = []
    while (res := bus._recv_internal(timeout))[0] is not None:
        got.append(((res[0].arbitration_id, res[0].is_extended_id), res[1]))
        timeout = 0.05
    return got


SAMPLES = [frame(0x5A, False, b""), frame(0x7FF, False), frame(0x1ABCDEF, True, b"\x01\x02\x03"),
           can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=4),
           can.Message(arbitration_id=0x4, is_extended_id=True, is_error_frame=True, dlc=8, data=bytes(8)),
           can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True, bitrate_switch=True, data=bytes(64)),
           can.Message(arbitration_id=0x101, is_extended_id=False, channel="vcan7", data=b"\x05")]


def test_interop_both_ways_with_python_cans_own_interface(buses):
    ours, theirs = buses(), buses(StockBus)
    for sender, receiver in ((theirs, ours), (ours, theirs)):
        for msg in SAMPLES:
            sender.send(msg)
        got = [receiver.recv(1.0) for _ in SAMPLES]
        assert all(g is not None for g in got)
        for sent, g in zip(SAMPLES, got):
            assert g.equals(sent, timestamp_delta=None, check_direction=False), (sent, g)
        assert receiver.recv(0.05) is None
        assert len(below(sender)) == len(SAMPLES)   # no filters: each got its own frames back, as python-can's


def test_python_cans_common_configuration_keys_are_accepted_and_ignored(group):
    # python-can hands an interface the whole config: what can.Bus passes from can.rc or a tool's --bitrate
    bus = can.Bus(interface=udp_bus.INTERFACE, channel=group, hop_limit=0, bitrate=500_000,
                  data_bitrate=2_000_000, single_handle=True)
    other = can.Bus(interface="udp_multicast", channel=group, hop_limit=0, bitrate=500_000)
    try:
        assert isinstance(bus, UdpMulticastBus)
        other.send(frame(0x5A, False, b"\x01"))
        got = bus.recv(1.0)
        assert got is not None and got.arbitration_id == 0x5A and bytes(got.data) == b"\x01"
    finally:
        bus.shutdown()
        other.shutdown()


def test_a_bus_profile_still_refuses_an_unknown_key():
    with pytest.raises(ConfigError, match="bitrate"):
        resolve_profile({"interface": udp_bus.INTERFACE, "channel": "239.74.163.2", "hop_limit": 0,
                         "bitrate": 500_000}, "x.yaml")


def test_kernel_filter_passes_exactly_the_wanted_ids(buses):
    rx, tx = buses(can_filters=exact(WANTED)), buses(StockBus)
    for can_id, ext in OTHERS + WANTED + OTHERS:
        tx.send(frame(can_id, ext))
    assert below(rx) == [(pair, True) for pair in WANTED]   # already filtered: python-can skips its own pass


def test_own_frames_never_come_back(buses):
    node, peer = buses(can_filters=exact([(0x110, False)])), buses(StockBus)
    for _ in range(20):
        node.send(frame(0x100, False))
    peer.send(frame(0x110, False))
    assert below(node) == [((0x110, False), True)]
    assert len(below(peer)) == 21      # the stock peer, unfiltered, got all of them


def test_a_frame_in_another_key_order_is_not_judged_by_the_kernel(buses, group):
    """A peer packing the same map in another order (valid for python-can): the program must not read its bytes
    35 and 51 as ID and flag (here they would say ID 0, standard) but leave it to the receiver."""
    rx = buses(can_filters=exact([(0x110, False)]))
    fields = msgpack.unpackb(pack_message(frame(0x110, False)))
    order = ["bitrate_switch", "timestamp", "is_extended_id", "channel", "error_state_indicator", "is_error_frame",
             "arbitration_id", "is_remote_frame", "dlc", "data", "is_fd"]
    datagram = msgpack.packb({k: fields[k] for k in order}, use_bin_type=True)
    assert datagram[35] == 0 and datagram[51] == 0xC2
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    try:
        raw.sendto(datagram, (group, 43113))
    finally:
        raw.close()
    assert below(rx) == [((0x110, False), False)]      # python-can's decode, python-can's filter


def test_a_filter_change_filters_what_was_queued_before_it_in_python(buses):
    """SO_ATTACH_FILTER does not judge datagrams already queued: until the queue was empty python-can filters."""
    rx, tx = buses(), buses(StockBus)
    tx.send(frame(0x200, False))         # loopback delivers within sendto: both are queued when send returns
    tx.send(frame(0x110, False))
    rx.set_filters(exact([(0x110, False)]))
    assert below(rx) == [((0x200, False), False), ((0x110, False), False)]
    tx.send(frame(0x200, False))
    tx.send(frame(0x110, False))
    assert below(rx) == [((0x110, False), True)]   # after an empty queue: the kernel's word again


def test_masks_fail_open_logged_once_and_python_can_filters(buses, caplog):
    rx, tx = buses(), buses(StockBus)
    with caplog.at_level(logging.DEBUG, logger="hil.transport.udp_multicast.bus"):
        rx.set_filters([{"can_id": 0x100, "can_mask": 0x700}])
        rx.set_filters([{"can_id": 0x100, "can_mask": 0x700, "extended": False}])
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "no kernel receive filter" in warnings[0].getMessage()
    for can_id in (0x200, 0x1AB, 0x2AB, 0x100):
        tx.send(frame(can_id, False))
    got = [rx.recv(0.5) for _ in range(3)]
    assert [m.arbitration_id for m in got if m is not None] == [0x1AB, 0x100]
    tx.send(frame(0x200, False))
    assert below(rx) == [((0x200, False), False)]   # nothing dropped in the kernel, nothing claimed filtered


def test_too_many_ids_for_the_program_fail_open(buses, caplog):
    rx, tx = buses(), buses(StockBus)
    with caplog.at_level(logging.WARNING, logger="hil.transport.udp_multicast.bus"):
        rx.set_filters(exact([(i, False) for i in range(300)]))
    assert "cannot be attached" in caplog.text
    tx.send(frame(0x500, False))
    tx.send(frame(0x12, False))
    assert below(rx) == [((0x500, False), False), ((0x12, False), False)]
    tx.send(frame(0x500, False))
    tx.send(frame(0x12, False))
    assert rx.recv(0.5).arbitration_id == 0x12 and rx.recv(0.05) is None


def test_removing_the_filters_removes_the_kernel_filter(buses):
    rx = buses(can_filters=exact([(0x110, False)]))
    rx.send(frame(0x100, False))
    assert below(rx) == []
    rx.set_filters(None)
    rx.send(frame(0x100, False))
    assert below(rx) == [((0x100, False), True)]      # its own frame again: no filter, nothing to filter


def test_malformed_datagrams_raise_and_the_next_frame_still_arrives(buses, group):
    rx = buses(can_filters=exact([(0x110, False)]))
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    bad = [b"", b"\x8b\xa9timest", bytes(range(200)), _datagram(arbitration_id="0x110"), _datagram(dlc=3),
           pack_message(frame(0x110, False))[:-1]]
    try:
        for datagram in bad:
            raw.sendto(datagram, (group, 43113))
        raw.sendto(pack_message(frame(0x110, False)), (group, 43113))
        errors = 0
        for _ in bad:
            with pytest.raises(can.CanOperationError, match="could not unpack a received datagram"):
                rx.recv(1.0)
            errors += 1
        assert errors == len(bad)
        assert rx.recv(1.0).arbitration_id == 0x110
    finally:
        raw.close()


def test_timeouts_return_none(buses):
    rx = buses(can_filters=exact([(0x110, False)]))
    assert rx.recv(0) is None
    assert rx.recv(0.05) is None
    masked = buses(can_filters=[{"can_id": 0x100, "can_mask": 0x700}])   # python-can's loop: the same contract
    rx.send(frame(0x200, False))
    assert masked.recv(0) is None and masked.recv(0.05) is None


def test_fd_frames_are_dropped_on_a_bus_without_fd_as_python_can_does(buses):
    rx, tx = buses(fd=False), buses(StockBus)
    tx.send(can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True, data=bytes(12)))
    tx.send(frame(0x101, False))
    assert rx.recv(1.0).arbitration_id == 0x101
    with pytest.raises(can.CanOperationError, match="FD"):
        rx.send(can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True, data=bytes(12)))


def test_shutdown_closes_and_later_calls_say_so(buses):
    rx = buses(can_filters=exact([(0x110, False)]))
    rx.shutdown()
    rx.shutdown()                                   # twice is fine, as python-can's
    assert rx.fileno() == -1
    with pytest.raises(can.CanOperationError, match="cannot receive"):
        rx.recv(0.01)
    with pytest.raises(can.CanOperationError):
        rx.send(frame(0x110, False))


def test_open_bus_builds_ours_without_the_entry_point_and_drops_own_frames():
    require_private_netns()
    bus = open_bus(resolve_profile("udp_multicast", "x.yaml"), [(0x110, False)])
    try:
        assert type(bus) is UdpMulticastBus and bus._kernel_exact
        bus.send(frame(0x100, False))
        assert below(bus) == []
    finally:
        bus.shutdown()


def test_the_timestamp_is_the_kernels_receive_time(buses):
    rx, tx = buses(), buses(StockBus)
    tx.send(can.Message(timestamp=1.0, arbitration_id=0x100, is_extended_id=False, data=b"\x01"))
    msg = rx.recv(1.0)
    assert math.isfinite(msg.timestamp) and abs(msg.timestamp - time.time()) < 60.0   # wall clock, not the sender's


def test_the_transport_benchmark_measures_both_interfaces():
    require_private_netns()
    from hil.tools.bench import udp as bench_udp
    figures = bench_udp.transport_us(calls=200)
    assert set(figures) == {"udp_multicast", udp_bus.INTERFACE}
    for per_call in figures.values():
        assert set(per_call) == {"recv", "send", "unpack", "pack"}
        assert all(0.0 < us < 10_000.0 and math.isfinite(us) for us in per_call.values())


def test_python_m_hil_netns_runs_a_command_with_loopback_alone():
    import subprocess
    import sys
    shell = "ip -o link show | wc -l; ip route show 224.0.0.0/4"
    out = subprocess.run([sys.executable, "-m", "hil.transport.netns", "sh", "-c", shell],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    count, route = out.stdout.splitlines()[:2]
    assert count.strip() == "1" and route.startswith("224.0.0.0/4 dev lo"), out.stdout
