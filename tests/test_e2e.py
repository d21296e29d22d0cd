"""CRC-8 SAE J1850, frame CRC (ID as data ID) and the alive counter."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.codec import Codec
from hil.codec.e2e import (
    AliveCounter,
    CounterMonitor,
    CounterStatus,
    classify_counter,
    crc8,
    crc8_weights,
    data_id_bytes,
    frame_crc,
    frame_crc_chunks,
    CRC8_ALGORITHMS,
)

DBC = Path(__file__).resolve().parents[1] / "dbc" / "vccs.dbc"

OK, REP, SKIP = CounterStatus.OK, CounterStatus.REPEATED, CounterStatus.SKIPPED


def crc8_bitwise(data: bytes, poly: int = 0x1D) -> int:
    """Reference: CRC-8 bit by bit, not reflected, init 0xFF, xorout 0xFF (poly 0x1D: SAE J1850, 0x2F: 8H2F)."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


# ------------------------------------------------------------------- CRC-8


def test_crc8_check_value():
    assert crc8(b"123456789") == 0x4B
    assert crc8(bytearray(b"123456789")) == 0x4B
    assert crc8(memoryview(b"123456789")) == 0x4B


def test_crc8_reference_vectors():
    # Values from the reference bitwise implementation of the published parameters.
    assert crc8(b"") == 0x00
    assert crc8(b"\x00") == crc8_bitwise(b"\x00")
    assert crc8(b"\xff" * 8) == crc8_bitwise(b"\xff" * 8)


@given(st.binary(max_size=64))
def test_crc8_table_matches_bitwise(data):
    assert crc8(data) == crc8_bitwise(data)


@given(st.binary(max_size=16), st.binary(max_size=16))
def test_crc8_chaining(a, b):
    assert crc8(b, start=crc8(a) ^ 0xFF) == crc8(a + b)


@given(st.binary(max_size=12), st.integers(0, 255))
def test_crc8_is_the_crc_of_zeros_plus_one_weight_per_byte(data, start):
    """The affine decomposition the codec's table look-ups rely on."""
    weights = crc8_weights(len(data))
    crc = crc8(bytes(len(data)), start)
    for w, byte in zip(weights, data, strict=True):
        crc ^= w[byte]
    assert crc == crc8(data, start)


def test_crc8_weights_shape():
    assert crc8_weights(0) == ()
    assert [len(w) for w in crc8_weights(7)] == [256] * 7
    assert crc8_weights(7) is crc8_weights(7)  # cached
    with pytest.raises(ValueError, match="length"):
        crc8_weights(-1)


# -------------------------------------------------------------- frame CRC


def test_data_id_bytes_little_endian():
    assert data_id_bytes(0x110) == b"\x10\x01"
    assert data_id_bytes(0x7FF) == b"\xff\x07"
    assert data_id_bytes(0x1234567, extended=True) == b"\x67\x45\x23\x01"
    with pytest.raises(ValueError):
        data_id_bytes(0x800)
    with pytest.raises(ValueError):
        data_id_bytes(-1)
    with pytest.raises(ValueError):
        data_id_bytes(0x20000000, extended=True)


@given(st.integers(0, 0x7FF), st.binary(min_size=1, max_size=8))
def test_frame_crc_definition(arb_id, payload):
    expected = crc8(bytes([arb_id & 0xFF, arb_id >> 8]) + payload[1:])
    assert frame_crc(arb_id, payload) == expected
    # Byte 0 (where the CRC goes) is not covered.
    other = bytes([payload[0] ^ 0xA5]) + payload[1:]
    assert frame_crc(arb_id, other) == expected


@settings(max_examples=500)
@given(st.integers(1, 8).flatmap(lambda n: st.binary(min_size=n, max_size=n)), st.sampled_from(["little", "big"]),
       st.integers(0, 0x1FFFFFFF), st.booleans())
def test_frame_crc_chunks_look_up_the_frame_crc(payload, byteorder, arb_id, extended):
    arb_id = arb_id if extended else arb_id & 0x7FF
    v = int.from_bytes(payload, byteorder)
    crc = frame_crc(arb_id, bytes(len(payload)), extended=extended)
    for shift, mask, table in frame_crc_chunks(len(payload), byteorder):
        crc ^= table[(v >> shift) & mask]
    assert crc == frame_crc(arb_id, payload, extended=extended)


@settings(max_examples=300)
@given(st.integers(1, 8).flatmap(lambda n: st.tuples(st.binary(min_size=n, max_size=n), st.integers(0, n - 1))),
       st.sampled_from(["little", "big"]), st.integers(0, 0x7FF), st.sampled_from(sorted(CRC8_ALGORITHMS.values())),
       st.one_of(st.none(), st.integers(0, 0xFFFF)))
def test_frame_crc_chunks_for_any_crc_byte_algorithm_and_data_id(payload_at, byteorder, arb_id, poly, data_id):
    payload, crc_byte = payload_at
    v = int.from_bytes(payload, byteorder)
    kw = {"crc_byte": crc_byte, "data_id": data_id, "poly": poly}
    crc = frame_crc(arb_id, bytes(len(payload)), **kw)
    for shift, mask, table in frame_crc_chunks(len(payload), byteorder, crc_byte, poly):
        crc ^= table[(v >> shift) & mask]
    assert crc == frame_crc(arb_id, payload, **kw)
    ids = bytes([arb_id & 0xFF, arb_id >> 8]) if data_id is None else data_id.to_bytes(2, "little")
    assert crc == crc8_bitwise(ids + payload[:crc_byte] + payload[crc_byte + 1:], poly)  # the CRC's own byte: not


def test_crc8h2f_check_value_and_chunk_count():
    assert crc8(b"123456789", poly=CRC8_ALGORITHMS["crc8h2f"]) == 0xDF  # AUTOSAR Crc_CalculateCRC8H2F
    assert crc8_bitwise(b"123456789", 0x2F) == 0xDF
    # the CRC in byte 3 of 8 splits the other 56 bits in two runs: 24 and 32 bits, in 2 and 2 chunks
    assert [m.bit_length() for _, m, _ in frame_crc_chunks(8, "little", 3)] == [12, 12, 16, 16]


def test_frame_crc_chunks_limits():
    assert [len(t) for _, _, t in frame_crc_chunks(8, "little")] == [2**19, 2**19, 2**18]
    assert [(s, m) for s, m, _ in frame_crc_chunks(8, "big")] == [(0, 2**19 - 1), (19, 2**19 - 1), (38, 2**18 - 1)]
    for dlc, order in ((0, "little"), (65, "big"), (8, "middle")):
        with pytest.raises(ValueError, match="1..64 bytes"):
            frame_crc_chunks(dlc, order)
    # a 16-byte CAN FD frame: the 120 bits after the CRC byte in 7 chunks of at most 19 bits
    assert [m.bit_length() for _, m, _ in frame_crc_chunks(16, "little")] == [18, 17, 17, 17, 17, 17, 17]


def test_frame_crc_empty_payload_rejected():
    with pytest.raises(ValueError):
        frame_crc(0x100, b"")


def test_frame_crc_masquerade_detected():
    """The same payload under another DBC ID has a different CRC (ID acts as data ID)."""
    ids = [0x100, 0x110, 0x111, 0x200, 0x210]
    payloads = [bytes(8), bytes(range(8)), b"\x00\x0f\xff\x7f\x80\x01\x02\x03"]
    for payload in payloads:
        crcs = {i: frame_crc(i, payload) for i in ids}
        assert len(set(crcs.values())) == len(ids), crcs


@pytest.fixture
def codec() -> Codec:
    return Codec(DBC)


SAMPLE_VALUES = {
    "ValveCommand": {"SpoolCommand": -3.25, "Enable": 1, "EncoderCounterEcho": 9},
    "EncoderPosition": {"Position": 0.123456, "PositionValid": 1, "Referenced": 1},
    "CylinderPressures": {"P1": 120.5, "P2": 60.25, "P1Valid": 1, "P2Valid": 1},
    "ValveStatus": {"SpoolFeedback": 2.5, "Saturated": 1, "CommandsRejected": 513},
    "ControllerStatus": {"LifecycleState": 2, "FaultCode": 0, "TrackingError": -0.0012, "OverrunCount": 3},
}


@pytest.mark.parametrize("name", list(SAMPLE_VALUES))
def test_every_single_bit_flip_is_detected(codec, name):
    """Exhaustive: each of the 64 single-bit errors of an encoded frame fails the CRC."""
    sender = Codec(DBC)
    msg = sender.encode(name, SAMPLE_VALUES[name])
    good = bytes(msg.data)
    assert frame_crc(msg.arbitration_id, good) == good[0]
    n_bits = 8 * len(good)
    for bit in range(n_bits):
        corrupted = bytearray(good)
        corrupted[bit // 8] ^= 1 << (bit % 8)
        assert frame_crc(msg.arbitration_id, corrupted) != corrupted[0], bit
        msg.data = corrupted
        assert codec.decode(msg) is None, bit
    assert codec.rejected == {(name, "crc"): n_bits}
    # Corrupted frames did not touch the counter state: the good frame is accepted.
    msg.data = bytearray(good)
    assert codec.decode(msg) is not None
    assert codec.accepted[name] == 1


# ------------------------------------------------------------ alive counter


@pytest.mark.parametrize(
    ("received", "last", "max_delta", "expected"),
    [
        (0, None, 1, OK),
        (7, None, 1, OK),
        (1, 0, 1, OK),
        (0, 15, 1, OK),  # wrap 15 -> 0
        (15, 15, 1, REP),
        (0, 0, 1, REP),
        (2, 0, 1, SKIP),
        (1, 15, 1, SKIP),  # skipped 0 across the wrap
        (14, 15, 1, SKIP),  # going backwards is a (large) skip
        (1, 15, 2, OK),
        (2, 15, 2, SKIP),
        (3, 0, 3, OK),
        (14, 15, 15, OK),
        (15, 15, 15, REP),
    ],
)
def test_classify_counter(received, last, max_delta, expected):
    assert classify_counter(received, last, max_delta) is expected


def test_alive_counter_wraps():
    c = AliveCounter()
    assert [c.next() for _ in range(40)] == [i % 16 for i in range(40)]
    c.reset(14)
    assert [next(c) for _ in range(3)] == [14, 15, 0]
    with pytest.raises(ValueError):
        AliveCounter(start=16)
    with pytest.raises(ValueError):
        c.reset(-1)


def test_monitor_resynchronises_after_repeat_and_skip():
    mon = CounterMonitor()
    seq = [0, 1, 1, 2, 5, 6, 15, 0, 0, 3, 4]
    exp = [OK, OK, REP, OK, SKIP, OK, SKIP, OK, REP, SKIP, OK]
    assert [mon.check(c) for c in seq] == exp
    assert mon.last == 4
    mon.reset()
    assert mon.last is None
    assert mon.check(4) is OK  # would be a repeat without the reset


def test_monitor_parameters_validated():
    for bad in (0, 16, -1):
        with pytest.raises(ValueError):
            CounterMonitor(max_delta=bad)
    CounterMonitor(max_delta=15)


@settings(max_examples=200)
@given(
    start=st.integers(0, 15),
    steps=st.lists(st.integers(0, 20), min_size=1, max_size=40),
    max_delta=st.integers(1, 15),
)
def test_sender_receiver_property(start, steps, max_delta):
    """Sender counter into receiver: a frame is OK iff it advanced by 1..max_delta."""
    tx = AliveCounter(start=start)
    rx = CounterMonitor(max_delta=max_delta)
    assert rx.check(tx.next()) is OK
    for lost in steps:  # `lost` frames are dropped before the next one arrives
        for _ in range(lost):
            tx.next()
        status = rx.check(tx.next())
        delta = (lost + 1) % 16
        if delta == 0:
            assert status is REP
        elif delta <= max_delta:
            assert status is OK
        else:
            assert status is SKIP
