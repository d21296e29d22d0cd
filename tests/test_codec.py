"""hil.codec.Codec: encode/decode, cross-check with plain cantools, rejections, fuzz."""

from __future__ import annotations

import functools
import math
import random
from pathlib import Path
from types import SimpleNamespace

import can
import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.codec import REJECT_REASONS, Codec
from hil.codec.e2e import CRC8_ALGORITHMS, CounterMonitor, CounterStatus, E2EProfile, crc8, frame_crc
from tests.dbcs import E2E_INTEL, E2E_MOTOROLA, PREAMBLE

DBC = Path(__file__).resolve().parents[1] / "dbc" / "vccs.dbc"
DB = cantools.database.load_file(DBC, strict=True)
NAMES = [m.name for m in DB.messages]
IDS = [m.frame_id for m in DB.messages]
E2E_SIGNALS = ("Crc", "Counter")


@pytest.fixture
def codec() -> Codec:
    return Codec(DBC)


def values_strategy(name: str) -> st.SearchStrategy[dict]:
    """In-range physical values for every non-E2E signal of ``name``."""
    fields = {}
    for s in DB.get_message_by_name(name).signals:
        if s.name in E2E_SIGNALS:
            continue
        if s.scale == 1 and s.offset == 0:
            fields[s.name] = st.integers(int(s.minimum), int(s.maximum))
        else:
            fields[s.name] = st.floats(s.minimum, s.maximum, allow_nan=False, allow_infinity=False)
    return st.fixed_dictionaries(fields)


message_and_values = st.sampled_from(NAMES).flatmap(lambda n: st.tuples(st.just(n), values_strategy(n)))


def frame(arb_id: int, data, **kw) -> can.Message:
    data = bytearray(data)
    return can.Message(arbitration_id=arb_id, is_extended_id=kw.pop("is_extended_id", False), data=data, **kw)


def cantools_frame(name: str, values: dict, counter: int = 0, *, fix_crc: bool = True) -> can.Message:
    """A frame built with plain cantools, CRC computed with hil.codec.e2e."""
    m = DB.get_message_by_name(name)
    data = bytearray(m.encode(dict(values, Crc=0, Counter=counter), strict=True))
    if fix_crc:
        data[0] = frame_crc(m.frame_id, data)
    return frame(m.frame_id, data)


def total_frames(c: Codec) -> int:
    return sum(c.accepted.values()) + c.rejected_total()


# ------------------------------------------------------------ construction


def test_unknown_keyword_is_type_error():
    with pytest.raises(TypeError):
        Codec(DBC, e2e_enabled=True)  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        Codec(DBC, {"ValveCommand": False})  # type: ignore[misc]  # keyword-only


def test_unknown_e2e_message_name():
    with pytest.raises(ValueError) as info:
        Codec(DBC, e2e={"ValveComand": True})
    assert "ValveComand" in str(info.value)
    assert str(DBC) in str(info.value)


def test_lookups(codec):
    assert codec.names == tuple(NAMES)
    assert codec.frame_id("EncoderPosition") == 0x110
    assert codec.message("CylinderPressures") is not None
    assert codec.message("CylinderPressures").frame_id == 0x111
    assert codec.cycle_time_s("ValveCommand") == pytest.approx(0.001)
    assert codec.cycle_time_s("ControllerStatus") == pytest.approx(0.010)
    assert all(codec.e2e_enabled(n) for n in NAMES)
    assert codec.accepted == dict.fromkeys(NAMES, 0)
    assert codec.rejected == {} and codec.rejected_total() == 0
    with pytest.raises(KeyError, match="NoSuchMessage"):
        codec.frame_id("NoSuchMessage")
    assert not hasattr(codec, "decode_unchecked")


# ------------------------------------------------------------------ encode


def test_encode_frame_properties(codec):
    msg = codec.encode("ValveCommand", {"SpoolCommand": 1.5, "Enable": 1})
    assert isinstance(msg, can.Message)
    assert msg.arbitration_id == 0x100
    assert msg.is_extended_id is False
    assert msg.is_fd is False
    assert msg.is_remote_frame is False and msg.is_error_frame is False
    assert msg.dlc == 8 and len(msg.data) == 8
    decoded = DB.decode_message(0x100, msg.data, decode_choices=False)
    assert decoded["SpoolCommand"] == pytest.approx(1.5)
    assert decoded["Enable"] == 1
    assert decoded["EncoderCounterEcho"] == 0  # not given -> 0
    assert decoded["Counter"] == 0
    assert decoded["Crc"] == frame_crc(0x100, msg.data)


def test_encode_counter_per_message_and_wrap(codec):
    counters = [DB.decode_message(0x110, codec.encode("EncoderPosition", {}).data)["Counter"] for _ in range(18)]
    assert counters == [i % 16 for i in range(18)]
    # Another message has its own counter, and so has another codec of the same DBC.
    assert DB.decode_message(0x111, codec.encode("CylinderPressures", {}).data)["Counter"] == 0
    assert DB.decode_message(0x110, Codec(DBC).encode("EncoderPosition", {}).data)["Counter"] == 0
    assert DB.decode_message(0x110, codec.encode("EncoderPosition", {}).data)["Counter"] == 2


def test_encode_ignores_given_crc_and_counter_under_e2e(codec):
    msg = codec.encode("EncoderPosition", {"Position": 0.1, "Crc": 7, "Counter": 9})
    decoded = DB.decode_message(0x110, msg.data)
    assert decoded["Counter"] == 0
    assert decoded["Crc"] == frame_crc(0x110, msg.data)


@pytest.mark.parametrize(
    ("name", "signal", "value"),
    [
        ("ValveCommand", "SpoolCommand", 10.0001),
        ("ValveCommand", "SpoolCommand", -10.5),
        ("ValveCommand", "SpoolCommand", math.nan),
        ("ValveCommand", "SpoolCommand", math.inf),
        ("ValveCommand", "Enable", 2),
        ("EncoderPosition", "Position", 0.6),
        ("CylinderPressures", "P1", -0.01),
        ("CylinderPressures", "P2", 250.01),
        ("ControllerStatus", "LifecycleState", 5),
        ("ControllerStatus", "TrackingError", -8.1),
    ],
)
def test_encode_out_of_range_raises(codec, name, signal, value):
    with pytest.raises(ValueError) as info:
        codec.encode(name, {signal: value})
    assert name in str(info.value) and signal in str(info.value)


def test_encode_limits_are_accepted(codec):
    for name, sig, lo, hi in [
        ("ValveCommand", "SpoolCommand", -10, 10),
        ("EncoderPosition", "Position", -0.5, 0.5),
        ("CylinderPressures", "P1", 0, 250),
        ("ControllerStatus", "TrackingError", -8, 8),
    ]:
        rx = Codec(DBC)
        for v in (lo, hi):
            result = rx.decode(codec.encode(name, {sig: v}))
            assert result is not None, (name, sig, v, rx.rejected)
            assert result[1][sig] == pytest.approx(v)


def test_encode_unknown_signal_and_message(codec):
    with pytest.raises(ValueError, match="SpoolComand"):
        codec.encode("ValveCommand", {"SpoolComand": 1.0})
    with pytest.raises(KeyError, match="NoSuchMessage"):
        codec.encode("NoSuchMessage", {})


def test_a_message_encoder_is_encode_of_that_message(codec):
    """Codec.encoder(name): the same frames as encode(name, ...), on the same alive counter."""
    encode = codec.encoder("ValveCommand")
    values = {"SpoolCommand": -2.5, "Enable": 1, "EncoderCounterEcho": 9}
    twin = Codec(DBC)
    frames = [encode(values) if k % 2 else codec.encode("ValveCommand", values) for k in range(4)]
    assert [m.data for m in frames] == [twin.encode("ValveCommand", values).data for _ in range(4)]
    with pytest.raises(ValueError, match="SpoolComand"):
        encode({"SpoolComand": 1.0})
    with pytest.raises(KeyError, match="NoSuchMessage.*not in"):
        codec.encoder("NoSuchMessage")


def test_encode_builds_what_the_message_constructor_builds(codec):
    """Every slot of the frame as ``can.Message(...)`` sets it, and a new object (and buffer) per call."""
    a = codec.encode("ValveCommand", {"SpoolCommand": 1.5, "Enable": 1})
    b = codec.encode("ValveCommand", {"SpoolCommand": 1.5, "Enable": 1})
    ref = can.Message(arbitration_id=0x100, is_extended_id=False, dlc=8, data=bytearray(a.data), is_fd=False,
                      is_rx=False)
    slots = [s for s in can.Message.__slots__ if s != "__weakref__"]
    assert {s: getattr(a, s) for s in slots} == {s: getattr(ref, s) for s in slots}
    assert {s: type(getattr(a, s)) for s in slots} == {s: type(getattr(ref, s)) for s in slots}
    assert a.equals(ref) and type(a) is can.Message
    assert a is not b and a.data is not b.data
    b.data[3] ^= 0xFF  # a caller changing one frame (the fault injector) leaves the others alone
    assert a.data[3] != b.data[3]


# ------------------------------------------------ cross-check with cantools

# Hypothesis runs many examples per test; build these once (a sender and a
# receiver whose counter state is reset per example).
_SHARED_TX = Codec(DBC)
_SHARED_RX = Codec(DBC)


@settings(max_examples=300, deadline=None)
@given(message_and_values)
def test_codec_encode_matches_cantools_decode(nv):
    name, values = nv
    msg = _SHARED_TX.encode(name, values)
    m = DB.get_message_by_name(name)
    decoded = m.decode(msg.data, decode_choices=False)
    for sig_name, v in values.items():
        step = m.get_signal_by_name(sig_name).scale
        assert abs(decoded[sig_name] - v) <= step / 2 + 1e-9, (sig_name, v, decoded[sig_name])
    assert decoded["Crc"] == frame_crc(m.frame_id, msg.data)


@settings(max_examples=300, deadline=None)
@given(message_and_values, st.integers(0, 15))
def test_cantools_encode_accepted_by_codec(nv, counter):
    name, values = nv
    rx = _SHARED_RX
    rx.reset_counters()
    msg = cantools_frame(name, values, counter)
    result = rx.decode(msg)
    assert result is not None, rx.rejected
    got_name, got = result
    assert got_name == name
    assert got == DB.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
    assert got["Counter"] == counter


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(NAMES), st.binary(min_size=8, max_size=8))
def test_decode_matches_cantools_on_random_payloads(name, payload):
    """Bit extraction and sign extension equal cantools for any bit pattern (CRC fixed)."""
    rx = _SHARED_RX
    rx.reset_counters()
    m = DB.get_message_by_name(name)
    data = bytearray(payload)
    data[0] = frame_crc(m.frame_id, data)
    before = dict(rx.rejected)
    result = rx.decode(frame(m.frame_id, data))
    reference = m.decode(data, decode_choices=False)
    out_of_range = [
        s.name for s in m.signals if not s.minimum - 1e-9 <= reference[s.name] <= s.maximum + 1e-9
    ]
    if out_of_range:
        assert result is None
        assert rx.rejected[(name, "range")] == before.get((name, "range"), 0) + 1
    else:
        assert result == (name, reference)


def test_values_are_numbers_not_choice_strings(codec):
    rx = Codec(DBC)
    result = rx.decode(codec.encode("ControllerStatus", {"LifecycleState": 3, "FaultCode": 255}))
    assert result is not None
    assert result[1]["LifecycleState"] == 3 and type(result[1]["LifecycleState"]) is int
    assert result[1]["FaultCode"] == 255 and type(result[1]["FaultCode"]) is int


# --------------------------------------------------------------- rejections


def _crafted(reason: str, rx: Codec, tx: Codec) -> tuple[list[can.Message], str]:
    """Frames whose last one must be rejected for ``reason``; returns (frames, message name)."""
    good = tx.encode("EncoderPosition", {"Position": 0.01, "PositionValid": 1})
    data = bytes(good.data)
    if reason == "unknown_id":
        return [frame(0x7FF, data)], "unknown"
    if reason == "error_frame":
        return [can.Message(arbitration_id=0x110, is_extended_id=False, is_error_frame=True, data=data)], "unknown"
    if reason == "remote_frame":
        return [can.Message(arbitration_id=0x110, is_extended_id=False, is_remote_frame=True, dlc=8)], (
            "EncoderPosition"
        )
    if reason == "fd_frame":
        return [frame(0x110, data, is_fd=True)], "EncoderPosition"
    if reason == "id_type":
        return [frame(0x110, data, is_extended_id=True)], "EncoderPosition"
    if reason == "dlc":
        return [frame(0x110, data[:7])], "EncoderPosition"
    if reason == "crc":
        bad = bytearray(data)
        bad[3] ^= 0x10
        return [frame(0x110, bad)], "EncoderPosition"
    if reason == "counter_repeat":
        return [frame(0x110, data), frame(0x110, data)], "EncoderPosition"
    if reason == "counter_skip":
        tx.encode("EncoderPosition", {})  # lost
        third = tx.encode("EncoderPosition", {})
        return [frame(0x110, data), third], "EncoderPosition"
    if reason == "range":
        return [cantools_frame("ControllerStatus", _STATUS_ZERO, 0), _raw_status_lifecycle(7)], (
            "ControllerStatus"
        )
    if reason == "internal":
        broken = SimpleNamespace(
            arbitration_id=0x110,
            is_extended_id=False,
            is_error_frame=False,
            is_remote_frame=False,
            is_fd=False,
            dlc=8,
            data=None,
        )
        return [broken], "EncoderPosition"
    raise AssertionError(reason)


_STATUS_ZERO = {"LifecycleState": 0, "FaultCode": 0, "TrackingError": 0.0, "OverrunCount": 0}


def _raw_status_lifecycle(state: int, counter: int = 1) -> can.Message:
    data = bytearray(8)
    data[1] = counter | (state << 4)
    data[0] = frame_crc(0x210, data)
    return frame(0x210, data)


@pytest.mark.parametrize("reason", REJECT_REASONS)
def test_each_rejection_reason(reason):
    rx, tx = Codec(DBC), Codec(DBC)
    frames, name = _crafted(reason, rx, tx)
    results = [rx.decode(f) for f in frames]
    assert results[-1] is None
    assert all(r is not None for r in results[:-1])
    assert rx.rejected == {(name, reason): 1}
    assert sum(rx.accepted.values()) == len(frames) - 1
    assert total_frames(rx) == len(frames)


def test_dlc_field_and_data_length_both_checked(codec):
    good = Codec(DBC).encode("EncoderPosition", {"Position": 0.01})
    claims_8_has_7 = can.Message(arbitration_id=0x110, is_extended_id=False, dlc=8, data=good.data[:7])
    claims_7_has_8 = can.Message(arbitration_id=0x110, is_extended_id=False, dlc=7, data=good.data)
    assert codec.decode(claims_8_has_7) is None
    assert codec.decode(claims_7_has_8) is None
    assert codec.rejected == {("EncoderPosition", "dlc"): 2}
    assert codec.decode(good) is not None


def test_decode_of_garbage_object_is_internal(codec):
    assert codec.decode(None) is None  # type: ignore[arg-type]
    assert codec.decode(object()) is None  # type: ignore[arg-type]
    assert codec.rejected == {("unknown", "internal"): 2}


def test_range_position_out_of_dbc_limits(codec):
    data = bytearray(8)
    data[2:5] = (600_000).to_bytes(3, "little")  # 0.6 m > 0.5 m
    data[0] = frame_crc(0x110, data)
    assert codec.decode(frame(0x110, data)) is None
    assert codec.rejected == {("EncoderPosition", "range"): 1}


def test_masquerade_rejected_as_crc(codec):
    tx = Codec(DBC)
    pos = tx.encode("EncoderPosition", {"Position": 0.2})
    assert codec.decode(frame(0x111, pos.data)) is None  # EncoderPosition payload on the pressure ID
    assert codec.rejected == {("CylinderPressures", "crc"): 1}


def test_rejected_frames_do_not_disturb_counter_state(codec):
    tx = Codec(DBC)
    f0, f1 = tx.encode("EncoderPosition", {}), tx.encode("EncoderPosition", {"Position": 0.1})
    assert codec.decode(f0) is not None  # counter 0
    # Counter 1 but corrupted / out of range: rejected before the counter check.
    bad_crc = frame(0x110, f1.data)
    bad_crc.data[5] ^= 0x01
    out_of_range = bytearray(f1.data)
    out_of_range[2:5] = (-600_000 & 0xFFFFFF).to_bytes(3, "little")
    out_of_range[0] = frame_crc(0x110, out_of_range)
    short = frame(0x110, f1.data[:6])
    for bad in (bad_crc, frame(0x110, out_of_range), short):
        assert codec.decode(bad) is None
    # If any of those had updated the state to 1, this would be a repeat.
    assert codec.decode(f1) is not None
    assert codec.rejected == {
        ("EncoderPosition", "crc"): 1,
        ("EncoderPosition", "range"): 1,
        ("EncoderPosition", "dlc"): 1,
    }


def test_counter_resync_after_skip_and_repeat(codec):
    tx = Codec(DBC)
    frames = [tx.encode("ValveCommand", {}) for _ in range(6)]
    feed = [frames[0], frames[2], frames[3], frames[3], frames[4], frames[5]]
    results = [codec.decode(f) is not None for f in feed]
    assert results == [True, False, True, False, True, True]
    assert codec.rejected == {("ValveCommand", "counter_skip"): 1, ("ValveCommand", "counter_repeat"): 1}


@pytest.mark.parametrize("max_delta", [1, 3])
def test_the_first_good_frame_after_corrupt_ones_is_accepted(max_delta):
    """AUTOSAR's growing window: k corrupt frames (CRC, range, DLC) cost k rejections, not k + 1 - whatever
    the configured step; a frame lost unseen still steps beyond max_delta and is a skip."""
    tx, rx = Codec(DBC), Codec(DBC, max_counter_delta=max_delta)
    frames = [tx.encode("CylinderPressures", {"P1": 10.0, "P2": 5.0}) for _ in range(12)]

    def corrupt(f: can.Message) -> can.Message:
        return frame(0x111, bytes([f.data[0] ^ 0x55]) + bytes(f.data[1:]))
    feed = [frames[0], corrupt(frames[1]), frames[2],                    # one corrupt: the next accepted
            corrupt(frames[3]), frame(0x111, frames[4].data[:7]), corrupt(frames[5]), frames[6],  # three in a row
            frames[7], frames[8 + max_delta]]                            # unseen losses beyond max_delta: a skip
    accepted = [rx.decode(f) is not None for f in feed]
    assert accepted == [True, False, True, False, False, False, True, True, False]
    assert rx.rejected == {("CylinderPressures", "crc"): 3, ("CylinderPressures", "dlc"): 1,
                           ("CylinderPressures", "counter_skip"): 1}


_POSITION_ZERO = {"Position": 0.0, "PositionValid": 0, "Referenced": 0, "SensorError": 0}
_COUNTER_REASON = {CounterStatus.REPEATED: "counter_repeat", CounterStatus.SKIPPED: "counter_skip"}


@functools.cache
def _codec_with_delta(max_delta: int) -> Codec:
    return Codec(DBC, max_counter_delta=max_delta)


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 15), st.lists(st.one_of(st.integers(0, 15), st.sampled_from(["reset", "crc", "dlc"])),
                                    min_size=1, max_size=40))
def test_counter_check_is_the_counter_monitor(max_delta, feed):
    """The codec's inline counter check gives CounterMonitor's verdicts, resets and corrupt frames included."""
    rx, monitor = _codec_with_delta(max_delta), CounterMonitor(max_delta=max_delta)
    rx.reset_counters()
    for item in feed:
        if item == "reset":
            rx.reset_counters()
            monitor.reset()
            continue
        if item in ("crc", "dlc"):
            good = cantools_frame("EncoderPosition", _POSITION_ZERO, counter=7)
            bad = frame(0x110, bytes([good.data[0] ^ 0xFF]) + bytes(good.data[1:])) if item == "crc" \
                else frame(0x110, good.data[:7])
            assert rx.decode(bad) is None and rx.last_rejection == ("EncoderPosition", item)
            monitor.note_lost()
            continue
        before = dict(rx.rejected)
        result = rx.decode(cantools_frame("EncoderPosition", _POSITION_ZERO, counter=item))
        status = monitor.check(item)
        if status is CounterStatus.OK:
            assert result is not None and rx.rejected == before
        else:
            assert result is None
            key = ("EncoderPosition", _COUNTER_REASON[status])
            assert rx.rejected == {**before, key: before.get(key, 0) + 1}


def _all_dlcs_dbc(tmp_path: Path) -> Path:
    """E2E messages of every DLC 2..8 in both byte orders, with 11- and 29-bit IDs."""
    text = PREAMBLE
    for dlc in range(2, 9):
        for motorola, ext in ((False, False), (True, True), (False, True), (True, False)):
            frame_id = 0x100 + 16 * dlc + 2 * motorola + ext + (0x80000000 | 0x18FF0000 if ext else 0)
            name = f"M{dlc}{'m' if motorola else 'i'}{'x' if ext else 's'}"
            x_bits = 8 * dlc - 12
            x = f"{11 if motorola else 12}|{x_bits}@{0 if motorola else 1}+ (1,0) [0|{(1 << x_bits) - 1}]"
            text += f"BO_ {frame_id} {name}: {dlc} A\n" + (E2E_MOTOROLA if motorola else E2E_INTEL)
            text += f' SG_ X : {x} "-" B\n'
    path = tmp_path / "dlcs.dbc"
    path.write_text(text)
    return path


def test_crc_of_every_dlc_and_byte_order(tmp_path):
    """The table look-ups on the frame's integer give frame_crc for any payload, on encode and decode."""
    path = _all_dlcs_dbc(tmp_path)
    db = cantools.database.load_file(path, strict=True)
    tx, rx = Codec(path), Codec(path)
    rng = random.Random(7)
    for cm in db.messages:
        ext = bool(cm.is_extended_frame)
        x_max = (1 << (8 * cm.length - 12)) - 1
        for _ in range(50):
            msg = tx.encode(cm.name, {"X": rng.randint(0, x_max)})
            assert msg.data[0] == frame_crc(cm.frame_id, msg.data, extended=ext), cm.name
            data = bytearray(rng.randbytes(cm.length))
            data[0] = frame_crc(cm.frame_id, data, extended=ext)
            rx.reset_counters()
            assert rx.decode(can.Message(arbitration_id=cm.frame_id, is_extended_id=ext, data=data)) is not None
            data[0] ^= 1 << rng.randrange(8)
            assert rx.decode(can.Message(arbitration_id=cm.frame_id, is_extended_id=ext, data=data)) is None
        assert rx.rejected[(cm.name, "crc")] == 50 and rx.accepted[cm.name] == 50


def test_counter_wrap_accepted(codec):
    tx = Codec(DBC)
    for _ in range(40):
        assert codec.decode(tx.encode("CylinderPressures", {"P1": 1.0})) is not None
    assert codec.accepted["CylinderPressures"] == 40 and codec.rejected == {}


def test_max_counter_delta():
    tx = Codec(DBC)
    rx = Codec(DBC, max_counter_delta=2)
    frames = [tx.encode("EncoderPosition", {}) for _ in range(8)]
    assert rx.decode(frames[0]) is not None
    assert rx.decode(frames[2]) is not None  # one frame lost: tolerated
    assert rx.decode(frames[5]) is None  # two lost: skip
    assert rx.rejected == {("EncoderPosition", "counter_skip"): 1}
    with pytest.raises(ValueError):
        Codec(DBC, max_counter_delta=0)
    with pytest.raises(ValueError):
        Codec(DBC, max_counter_delta=16)


def test_reset_counters(codec):
    tx = Codec(DBC)
    f = tx.encode("EncoderPosition", {})
    assert codec.decode(f) is not None
    assert codec.decode(f) is None  # repeat
    codec.reset_counters()
    assert codec.decode(f) is not None  # accepted again after the reset
    assert codec.rejected == {("EncoderPosition", "counter_repeat"): 1}
    assert codec.accepted["EncoderPosition"] == 2  # statistics are not reset


def test_counter_state_is_per_instance_and_per_message():
    tx = Codec(DBC)
    rx_a, rx_b = Codec(DBC), Codec(DBC)
    f_pos = tx.encode("EncoderPosition", {})
    f_p = tx.encode("CylinderPressures", {})
    assert rx_a.decode(f_pos) is not None
    assert rx_b.decode(f_pos) is not None  # rx_b has its own state
    assert rx_a.decode(f_p) is not None  # own state per message ID
    assert rx_a.rejected == {} and rx_b.rejected == {}


def test_e2e_off_for_a_message():
    rx = Codec(DBC, e2e={"ValveStatus": False})
    assert not rx.e2e_enabled("ValveStatus") and rx.e2e_enabled("ValveCommand")
    # Sender without E2E: Crc/Counter are ordinary signals.
    tx = Codec(DBC, e2e={"ValveStatus": False})
    msg = tx.encode("ValveStatus", {"Crc": 0x55, "Counter": 3, "Saturated": 1})
    assert msg.data[0] == 0x55 and msg.data[1] & 0x0F == 3
    for _ in range(3):  # bad CRC and repeated counter: not checked
        result = rx.decode(msg)
        assert result is not None
        assert result[1]["Crc"] == 0x55 and result[1]["Saturated"] == 1
    # ...while E2E stays on for the others.
    assert rx.decode(frame(0x100, bytes(8))) is None
    assert rx.rejected == {("ValveCommand", "crc"): 1}


def test_mixed_sequence_counts_add_up():
    tx, rx = Codec(DBC), Codec(DBC)
    fed = 0
    for i in range(200):
        name = NAMES[i % len(NAMES)]
        msg = tx.encode(name, {})
        if i % 7 == 0:
            msg.data[4] ^= 0x20  # crc
        if i % 11 == 0:
            msg = frame(0x123, msg.data)  # unknown id
        rx.decode(msg)
        fed += 1
        if i % 13 == 0:
            rx.decode(msg)  # repeat (or another rejection)
            fed += 1
    assert sum(rx.accepted.values()) > 0 and rx.rejected_total() > 0
    assert sum(rx.accepted.values()) + rx.rejected_total() == fed
    assert set(reason for _, reason in rx.rejected) <= set(REJECT_REASONS)


# ------------------------------------------------------------- unsupported


_TEMPLATE = PREAMBLE + "BO_ 256 M1: 8 A\n" + E2E_INTEL + """{extra}
BO_ 257 Plain: 2 A
 SG_ X : 0|16@1+ (1,0) [0|65535] "-" B
"""


def _tmp_dbc(tmp_path, extra: str) -> Path:
    path = tmp_path / "t.dbc"
    path.write_text(_TEMPLATE.format(extra=extra))
    return path


def test_default_e2e_off_without_e2e_signals(tmp_path):
    path = _tmp_dbc(tmp_path, ' SG_ Y : 16|16@1+ (1,0) [0|65535] "-" B')
    c = Codec(path)
    assert c.e2e_enabled("M1") and not c.e2e_enabled("Plain")
    assert c.cycle_time_s("Plain") is None
    result = c.decode(c.encode("Plain", {"X": 513}))
    assert result == ("Plain", {"X": 513})
    with pytest.raises(ValueError, match="Plain"):
        Codec(path, e2e={"Plain": True})


def test_limit_off_the_scale_grid(tmp_path):
    """max 3.9 with step 0.5: 3.9 is in range but the nearest raw (8 -> 4.0) is not."""
    path = _tmp_dbc(tmp_path, ' SG_ Y : 16|8@1- (0.5,0) [-3.9|3.9] "-" B')
    tx, rx = Codec(path), Codec(path)
    for v, expected in ((3.9, 3.5), (-3.9, -3.5), (3.7, 3.5), (1.2, 1.0)):
        result = rx.decode(tx.encode("M1", {"Y": v}))
        assert result is not None, (v, rx.rejected)
        assert result[1]["Y"] == expected
    raw_8 = bytearray(8)
    raw_8[2] = 8  # 4.0 > 3.9
    raw_8[1] = 4  # next counter
    raw_8[0] = frame_crc(0x100, raw_8)
    assert rx.decode(frame(0x100, raw_8)) is None
    assert rx.rejected == {("M1", "range"): 1}


def test_limit_with_float_rounding(tmp_path):
    """0.3 / 0.1 == 2.9999999999999996: raw 3 must still count as in range."""
    path = _tmp_dbc(tmp_path, ' SG_ Y : 16|8@1+ (0.1,0) [0|0.3] "-" B')
    tx, rx = Codec(path), Codec(path)
    result = rx.decode(tx.encode("M1", {"Y": 0.3}))
    assert result is not None, rx.rejected
    assert result[1]["Y"] == pytest.approx(0.3)


def test_unsupported_dbc_features_refused(tmp_path):
    mixed_orders = _tmp_dbc(tmp_path, ' SG_ Y : 23|16@0+ (1,0) [0|65535] "-" B')  # Motorola beside Intel
    with pytest.raises(ValueError, match="M1.*one byte order"):
        Codec(mixed_orders)
    float_signal = _tmp_dbc(tmp_path, ' SG_ Y : 16|32@1- (1,0) [0|0] "-" B\nSIG_VALTYPE_ 256 Y : 1;')
    with pytest.raises(ValueError, match="float"):
        Codec(float_signal)
    crc_across_bytes = tmp_path / "crc.dbc"
    crc_across_bytes.write_text(
        _TEMPLATE.format(extra="").replace("Crc : 0|8@1+", "Crc : 20|8@1+")
    )
    with pytest.raises(ValueError, match="'Crc' must be an unscaled 8 bit unsigned signal filling one byte"):
        Codec(crc_across_bytes)
    Codec(crc_across_bytes, e2e={"M1": False})  # fine without E2E


# ------------------------------------------------ alive counter without a CRC

#: A rig's valve frame: a 4-bit alive counter in the low nibble of byte 0, no CRC (issue 14's first rule).
_COUNTER_ONLY = PREAMBLE + """BO_ 512 Cmd: 4 A
 SG_ Alive : 0|4@1+ (1,0) [0|15] "-" B
 SG_ Demand : 8|16@1- (0.001,0) [-10|10] "V" B
"""


def _counter_only(tmp_path, **kw) -> Codec:
    path = tmp_path / "counter_only.dbc"
    path.write_text(_COUNTER_ONLY)
    return Codec(path, e2e={"Cmd": (None, "Alive")}, **kw)


def test_counter_without_crc_is_filled_by_the_sender_and_checked_by_the_receiver(tmp_path):
    tx, rx = _counter_only(tmp_path), _counter_only(tmp_path)
    assert tx.e2e_enabled("Cmd") and not tx.has_crc("Cmd") and tx.counter_modulus("Cmd") == 16
    frames = [tx.encode("Cmd", {"Demand": 1.5}) for _ in range(40)]
    assert [f.data[0] & 0x0F for f in frames] == [k % 16 for k in range(40)]   # it cycles, 15 -> 0
    assert all(rx.decode(f) == ("Cmd", {"Alive": k % 16, "Demand": 1.5}) for k, f in enumerate(frames))
    assert rx.decode(frames[-1]) is None                                       # the same frame again
    assert rx.decode(tx.encode("Cmd", {"Demand": 0.0})) is not None            # the next: accepted
    tx.encode("Cmd", {"Demand": 0.0})                                          # one lost
    assert rx.decode(tx.encode("Cmd", {"Demand": 0.0})) is None
    assert rx.rejected == {("Cmd", "counter_repeat"): 1, ("Cmd", "counter_skip"): 1}
    with pytest.raises(ValueError, match="Cmd: E2E is off"):
        Codec(tmp_path / "counter_only.dbc").resealed(frames[0], 3)


def test_resealed_frames_carry_the_counter_asked_for_and_a_valid_crc(tmp_path):
    tx, rx = _counter_only(tmp_path), _counter_only(tmp_path)
    first = tx.encode("Cmd", {"Demand": -2.0})
    assert rx.decode(first) is not None
    again = frame(0x200, tx.resealed(first, 0))                             # stuck at 0
    ahead = frame(0x200, tx.resealed(first, 17))                            # modulo 16: 1, the next
    assert rx.decode(again) is None and rx.decode(ahead) == ("Cmd", {"Alive": 1, "Demand": -2.0})
    e2e_tx, e2e_rx = Codec(DBC), Codec(DBC)
    msg = e2e_tx.encode("EncoderPosition", {"Position": 0.01})
    assert e2e_rx.decode(msg) is not None and e2e_tx.has_crc("EncoderPosition")
    resealed = frame(msg.arbitration_id, e2e_tx.resealed(msg, e2e_tx.counter_in(msg) + 1))
    assert e2e_rx.decode(resealed) is not None, e2e_rx.rejected                # CRC recomputed
    stale = frame(msg.arbitration_id, e2e_tx.resealed(msg, e2e_tx.counter_in(msg) + 1))
    assert e2e_rx.decode(stale) is None and e2e_rx.rejected == {("EncoderPosition", "counter_repeat"): 1}


def test_a_counter_without_crc_may_sit_in_byte_0_but_must_be_unsigned(tmp_path):
    _counter_only(tmp_path)
    signed = tmp_path / "signed.dbc"
    signed.write_text(_COUNTER_ONLY.replace("Alive : 0|4@1+", "Alive : 0|4@1-").replace("[0|15]", "[-8|7]"))
    with pytest.raises(ValueError, match="'Alive' must be an unscaled unsigned signal of >= 2 bits$"):
        Codec(signed, e2e={"Cmd": (None, "Alive")})


# --------------------------------------------------------- E2E profiles

#: A frame whose CRC-8H2F sits in its last byte over a Data ID of its own, with a counter in byte 0.
_PROFILED = PREAMBLE + """BO_ 768 Tail: 6 A
 SG_ Seq : 0|4@1+ (1,0) [0|15] "-" B
 SG_ Level : 8|16@1+ (0.01,0) [0|600] "bar" B
 SG_ Flags : 24|8@1+ (1,0) [0|255] "-" B
 SG_ Check : 40|8@1+ (1,0) [0|255] "-" B
BO_ 769 Motor: 4 A
 SG_ Value : 7|16@0+ (1,0) [0|65535] "-" B
 SG_ Sum : 31|8@0+ (1,0) [0|255] "-" B
"""


def _profiled(tmp_path) -> Codec:
    path = tmp_path / "profiled.dbc"
    path.write_text(_PROFILED)
    return Codec(path, e2e={"Tail": E2EProfile("Check", "Seq", "crc8h2f", 0x1234),
                            "Motor": E2EProfile("Sum", None)})


def test_crc_in_any_byte_with_its_algorithm_and_data_id(tmp_path):
    tx, rx = _profiled(tmp_path), _profiled(tmp_path)
    msg = tx.encode("Tail", {"Level": 12.34, "Flags": 0xA5})
    data = bytes(msg.data)
    expected = crc8(bytes([0x34, 0x12]) + data[:5], poly=CRC8_ALGORITHMS["crc8h2f"])  # Data ID low byte first
    assert data[5] == expected and tx.crc_byte("Tail") == 5 and tx.has_counter("Tail")
    assert rx.decode(msg) == ("Tail", {"Seq": 0, "Level": 12.34, "Flags": 0xA5, "Check": expected})
    bad = bytearray(tx.encode("Tail", {"Level": 1.0}).data)
    bad[3] ^= 0x10
    assert rx.decode(frame(0x300, bad)) is None and rx.rejected == {("Tail", "crc"): 1}
    nxt = tx.encode("Tail", {"Level": 1.0})                           # after the corrupt one: two steps, accepted
    assert rx.decode(nxt) is not None, rx.rejected
    other_id = Codec(tmp_path / "profiled.dbc", e2e={"Tail": E2EProfile("Check", "Seq", "crc8h2f", 0x1235)})
    assert other_id.decode(tx.encode("Tail", {"Level": 1.0})) is None  # another Data ID: another CRC


def test_crc_without_a_counter_checks_the_payload_and_takes_repeats(tmp_path):
    """Motorola, the CRC in the last byte, no counter: a repeated frame is new data, a damaged one is rejected."""
    tx, rx = _profiled(tmp_path), _profiled(tmp_path)
    assert tx.has_crc("Motor") and not tx.has_counter("Motor") and tx.counter_modulus("Motor") is None
    msg = tx.encode("Motor", {"Value": 4660})
    assert bytes(msg.data)[:2] == b"\x12\x34" and tx.crc_byte("Motor") == 3
    assert rx.decode(msg) is not None and rx.decode(msg) is not None and rx.decode(msg) is not None
    bad = bytearray(msg.data)
    bad[0] ^= 0x01
    assert rx.decode(frame(0x301, bad)) is None and rx.rejected == {("Motor", "crc"): 1}
    with pytest.raises(ValueError, match="Motor: its E2E profile has no counter"):
        tx.resealed(msg, 1)


def test_bad_profiles_are_refused(tmp_path):
    path = tmp_path / "profiled.dbc"
    path.write_text(_PROFILED)
    with pytest.raises(ValueError, match="CRC algorithm 'crc16': expected one of crc8_sae_j1850, crc8h2f"):
        Codec(path, e2e={"Tail": E2EProfile("Check", "Seq", "crc16")})
    with pytest.raises(ValueError, match="Data ID 65536: expected 16 bits"):
        Codec(path, e2e={"Tail": E2EProfile("Check", "Seq", data_id=0x10000)})
    with pytest.raises(ValueError, match="'Flags' must be an unscaled unsigned signal of >= 2 bits outside byte 3"):
        Codec(path, e2e={"Tail": E2EProfile("Flags", "Flags")})


# ---------------------------------------------------------------- CAN FD

FD_DBC = Path(__file__).resolve().parents[1] / "dbc" / "vccs_fd.dbc"


def test_can_fd_messages_go_out_as_fd_frames_and_only_fd_frames_are_taken():
    tx, rx = Codec(FD_DBC), Codec(FD_DBC)
    assert tx.fd_names == ("SensorFrame",)
    msg = tx.encode("SensorFrame", {"Position": 0.0123, "P1": 30.0, "P2": 60.0, "PressureState": 3})
    assert msg.is_fd and msg.bitrate_switch and msg.dlc == len(msg.data) == 16
    name, sig = rx.decode(msg)
    assert name == "SensorFrame" and (sig["Position"], sig["P2"], sig["PressureState"]) == (0.0123, 60.0, 3)
    classic = can.Message(arbitration_id=0x118, is_extended_id=False, data=bytes(msg.data)[:8])
    assert rx.decode(classic) is None                        # the FD message as a classical frame
    command = tx.encode("ValveCommand", {"SpoolCommand": 1.0})
    assert not command.is_fd
    as_fd = can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True, data=bytes(command.data))
    assert rx.decode(as_fd) is None                          # a classical message as an FD frame
    assert rx.rejected == {("SensorFrame", "fd_frame"): 1, ("ValveCommand", "fd_frame"): 1}
    damaged = bytearray(tx.encode("SensorFrame", {"Position": 0.0}).data)
    damaged[13] ^= 0x04                                      # beyond the 8 bytes of a classical frame
    assert rx.decode(can.Message(arbitration_id=0x118, is_fd=True, is_extended_id=False, data=damaged)) is None
    assert rx.rejected[("SensorFrame", "crc")] == 1


def test_a_can_fd_length_between_the_fd_sizes_is_refused(tmp_path):
    path = tmp_path / "fd.dbc"
    path.write_text(FD_DBC.read_text().replace("BO_ 280 SensorFrame: 16 Encoder", "BO_ 280 SensorFrame: 11 Encoder"))
    with pytest.raises(ValueError, match="11 bytes: a classical CAN message has 0..8, a CAN FD one 0, 1, .*, 64"):
        Codec(path)


# ------------------------------------------------------------------- fuzz


_FUZZ = Codec(DBC)


@st.composite
def random_frames(draw):
    ext = draw(st.booleans())
    arb = draw(st.one_of(st.sampled_from(IDS), st.integers(0, 0x7FF), st.integers(0, 0x1FFFFFFF)))
    dlc = draw(st.one_of(st.just(8), st.integers(0, 8)))  # mostly 8, to reach the deeper checks
    data = bytearray(draw(st.binary(min_size=dlc, max_size=dlc)))
    if draw(st.booleans()) and dlc >= 1 and arb <= 0x7FF:
        data[0] = frame_crc(arb, data)  # get past the CRC to reach range/counter checks
    if draw(st.integers(0, 9)) == 0:
        wrong = draw(st.integers(0, 15))  # dlc inconsistent with the data
    else:
        wrong = None
    flags = draw(st.sampled_from(["none"] * 7 + ["error", "remote", "fd"]))
    return can.Message(
        arbitration_id=arb,
        is_extended_id=ext,
        dlc=wrong if wrong is not None else dlc,
        data=data,
        is_error_frame=flags == "error",
        is_remote_frame=flags == "remote",
        is_fd=flags == "fd",
        check=False,
    )


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(random_frames(), min_size=1, max_size=4), st.booleans())
def test_fuzz_decode_never_raises_and_counts_add_up(frames, reset):
    if reset:
        _FUZZ.reset_counters()  # so that some frames with a correct CRC get accepted
    before = total_frames(_FUZZ)
    for msg in frames:
        result = _FUZZ.decode(msg)
        if result is not None:
            name, values = result
            m = DB.get_message_by_name(name)
            assert m.frame_id == msg.arbitration_id and not msg.is_extended_id
            for s in m.signals:
                assert s.minimum - 1e-9 <= values[s.name] <= s.maximum + 1e-9
    assert total_frames(_FUZZ) - before == len(frames)
    assert set(reason for _, reason in _FUZZ.rejected) <= set(REJECT_REASONS)
    assert ("unknown", "internal") not in _FUZZ.rejected
