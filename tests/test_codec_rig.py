"""hil.codec.Codec on dbc/rig_example.dbc: Motorola signals, 29-bit IDs, per-message E2E names.

Cross-checked with plain cantools both ways and on random payloads.
"""
from __future__ import annotations

import math
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.codec import Codec
from hil.codec.e2e import frame_crc
from hil.codec.signals import load_signal_map

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "rig_example.dbc"
DB = cantools.database.load_file(DBC, strict=True)
MAP = load_signal_map("signals.yaml", ROOT / "config" / "rig_example" / "daemon.yaml")
E2E = {name: (e.crc, e.counter) for name, e in MAP.e2e.items()}
NAMES = [m.name for m in DB.messages]


def rig_codec() -> Codec:
    return MAP.make_codec(DBC)


def plain_codec() -> Codec:
    """E2E off everywhere: every signal, CRC and counter included, is a plain signal."""
    return Codec(DBC, e2e=dict.fromkeys(NAMES, False))


#: one of each for the property tests (a codec per example would load the DBC hundreds of times)
TX, RX, PLAIN = rig_codec(), rig_codec(), plain_codec()


def _raw_bounds(s: cantools.database.Signal) -> tuple[int, int]:
    """The raw values inside the DBC min/max that the signal's bits can hold."""
    lo, hi = sorted(((s.minimum - s.offset) / s.scale, (s.maximum - s.offset) / s.scale))
    bits = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
    return max(bits[0], math.ceil(lo - 1e-6)), min(bits[1], math.floor(hi + 1e-6))


def raw_values(name: str, *, skip: tuple[str, ...] = ()) -> st.SearchStrategy[dict]:
    """In-range raw values for the signals of ``name`` (not those in ``skip``)."""
    return st.fixed_dictionaries({s.name: st.integers(*_raw_bounds(s))
                                  for s in DB.get_message_by_name(name).signals if s.name not in skip})


def physical(name: str, raw: dict) -> dict:
    sig = {s.name: s for s in DB.get_message_by_name(name).signals}
    return {k: v * sig[k].scale + sig[k].offset for k, v in raw.items()}


message_and_raw = st.sampled_from(NAMES).flatmap(
    lambda n: st.tuples(st.just(n), raw_values(n, skip=E2E.get(n, ()))))


def test_the_rig_dbc_has_what_the_test_is_for():
    """Motorola and Intel messages, 29-bit and 11-bit IDs, E2E on some and off on others, other signal names."""
    orders = {m.name: {s.byte_order for s in m.signals} for m in DB.messages}
    assert {"big_endian"} in orders.values() and {"little_endian"} in orders.values()
    assert {m.is_extended_frame for m in DB.messages} == {True, False}
    codec = rig_codec()
    on = {n for n in NAMES if codec.e2e_enabled(n)}
    assert on == {"RIG_CMD", "RIG_ENC_POS", "RIG_P_ROD"} and len(on) < len(NAMES)
    assert not {"Crc", "Counter"} & {s.name for m in DB.messages for s in m.signals}


@settings(max_examples=300, deadline=None)
@given(message_and_raw)
def test_codec_encode_matches_cantools_decode(nr):
    name, raw = nr
    msg = TX.encode(name, physical(name, raw))
    m = DB.get_message_by_name(name)
    assert (msg.arbitration_id, msg.is_extended_id, msg.dlc) == (m.frame_id, m.is_extended_frame, m.length)
    got = DB.decode_message(m.frame_id, msg.data, decode_choices=False, scaling=False)
    assert {k: got[k] for k in raw} == raw
    if name in E2E:
        assert msg.data[0] == frame_crc(m.frame_id, msg.data, extended=m.is_extended_frame)


@settings(max_examples=300, deadline=None)
@given(message_and_raw, st.integers(0, 255))
def test_cantools_encode_accepted_by_codec(nr, counter):
    name, raw = nr
    m = DB.get_message_by_name(name)
    values = physical(name, raw)
    if name in E2E:
        crc, cnt = E2E[name]
        values.update({crc: 0, cnt: counter % (1 << m.get_signal_by_name(cnt).length)})
    data = bytearray(m.encode(values, strict=True))
    if name in E2E:
        data[0] = frame_crc(m.frame_id, data, extended=m.is_extended_frame)
    RX.reset_counters()  # any counter is the first of its stream
    result = RX.decode(can.Message(arbitration_id=m.frame_id, is_extended_id=m.is_extended_frame, data=data))
    assert result is not None and result[0] == name
    assert all(result[1][k] == pytest.approx(v, abs=1e-9) for k, v in values.items() if k in raw)


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(NAMES), st.binary(min_size=8, max_size=8))
def test_decode_matches_cantools_on_random_payloads(name, payload):
    """Any payload: cantools' values, or a range rejection exactly where those leave the DBC range."""
    m = DB.get_message_by_name(name)
    data = payload[:m.length]
    before = PLAIN.rejected.get((name, "range"), 0)
    result = PLAIN.decode(can.Message(arbitration_id=m.frame_id, is_extended_id=m.is_extended_frame, data=data))
    plain = DB.decode_message(m.frame_id, data, decode_choices=False)
    outside = [s.name for s in m.signals if not s.minimum - 1e-9 <= plain[s.name] <= s.maximum + 1e-9]
    if outside:
        assert result is None and PLAIN.rejected[(name, "range")] == before + 1, outside
    else:
        assert result is not None
        assert all(result[1][k] == pytest.approx(v, abs=1e-9) for k, v in plain.items())


def test_motorola_layout_by_hand():
    """SpoolDemand -12.34 % = raw -1234 = 0xFB2E, MSB at bit 23: bytes 2, 3 = FB 2E; AmpEnable: bit 39 = byte 4 bit 7."""
    msg = plain_codec().encode("RIG_CMD", {"SpoolDemand": -12.34, "AmpEnable": 1, "CMD_ECHO": 0x5, "CMD_ALIVE": 0xA})
    assert bytes(msg.data) == bytes([0x00, 0xA5, 0xFB, 0x2E, 0x80, 0x00])
    msg = plain_codec().encode("RIG_ENC_POS", {"ENC_COUNTS": 0x0A1B2C, "ENC_POS_OK": 1})
    assert bytes(msg.data)[1:5] == bytes([0x08, 0x0A, 0x1B, 0x2C])


def test_extended_ids_and_the_id_type_check():
    codec, rx = rig_codec(), rig_codec()
    msg = codec.encode("RIG_ENC_POS", {"ENC_COUNTS": 640000, "ENC_POS_OK": 1})
    assert msg.is_extended_id and msg.arbitration_id == 0x18FF1021 and codec.key("RIG_ENC_POS") == (0x18FF1021, True)
    assert rx.decode(msg) is not None
    std = can.Message(arbitration_id=0x18FF1021 & 0x7FF, is_extended_id=False, data=msg.data)
    assert rx.decode(std) is None and rx.rejected == {("unknown", "unknown_id"): 1}
    as_std = can.Message(arbitration_id=0x3A1, is_extended_id=True, data=bytes(4))  # RigPressCap is 11-bit
    assert rx.decode(as_std) is None and rx.rejected[("RigPressCap", "id_type")] == 1


def test_e2e_off_frames_need_neither_crc_nor_counter():
    """RigPressCap (no E2E): the same payload again and again, any byte 0, is accepted every time."""
    rx = rig_codec()
    for first in (0x00, 0x00, 0x7F, 0xFF, 0xFF):
        data = bytes([first, 0x30, 0x01, 0x00])
        assert rx.decode(can.Message(arbitration_id=0x3A1, is_extended_id=False, data=data)) == (
            "RigPressCap", {"CapAdc": 0x3000 + first, "CapAdcOk": 1})
    assert rx.accepted["RigPressCap"] == 5 and rx.rejected == {}


def test_e2e_on_frames_with_their_own_names_are_checked():
    tx, rx = rig_codec(), rig_codec()
    enc = tx.encode("RIG_ENC_POS", {"ENC_COUNTS": 1000})
    assert rx.decode(enc) is not None
    assert rx.decode(enc) is None and rx.rejected == {("RIG_ENC_POS", "counter_repeat"): 1}
    bad = bytearray(tx.encode("RIG_P_ROD", {"RodPressure": 3.0}).data)
    bad[2] ^= 0x01
    assert rx.decode(can.Message(arbitration_id=0x18FF1022, is_extended_id=True, data=bad)) is None
    assert rx.rejected[("RIG_P_ROD", "crc")] == 1


def test_eight_bit_counter_wraps_at_256():
    tx, rx = rig_codec(), rig_codec()
    counters = []
    for _ in range(300):
        msg = tx.encode("RIG_P_ROD", {"RodPressure": 1.0, "RodOk": 1})
        counters.append(tx.sent_counter(msg))
        assert rx.decode(msg) is not None, rx.rejected
    assert counters[255] == 255 and counters[256] == 0 and tx.counter_modulus("RIG_P_ROD") == 256
    assert tx.counter_modulus("RigPressCap") is None


def test_counter_of_an_e2e_off_message_is_refused():
    msg = rig_codec().encode("RigPressCap", {"CapAdc": 1})
    with pytest.raises(ValueError, match="RigPressCap: E2E is off"):
        rig_codec().sent_counter(msg)
