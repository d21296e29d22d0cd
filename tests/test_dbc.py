"""The VCCS CAN database: layout, scaling, attributes and comments."""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import pytest

DBC = Path(__file__).resolve().parents[1] / "dbc" / "vccs.dbc"

NODES = {"Controller", "ValveAmp", "Encoder", "PressureNode"}

# name: (frame id, sender, receivers, cycle time ms)
MESSAGES = {
    "ValveCommand": (0x100, "Controller", {"ValveAmp"}, 1),
    "EncoderPosition": (0x110, "Encoder", {"Controller"}, 1),
    "CylinderPressures": (0x111, "PressureNode", {"Controller"}, 1),
    "ValveStatus": (0x200, "ValveAmp", {"Controller"}, 10),
    "ControllerStatus": (0x210, "Controller", {"ValveAmp", "Encoder", "PressureNode"}, 10),
}

# (message, signal): (start, length, signed, scale, offset, minimum, maximum, unit)
SIGNALS = {
    ("ValveCommand", "SpoolCommand"): (16, 16, True, 0.001, 0, -10, 10, "V"),
    ("ValveCommand", "Enable"): (32, 1, False, 1, 0, 0, 1, None),
    ("ValveCommand", "EncoderCounterEcho"): (36, 4, False, 1, 0, 0, 15, None),
    ("EncoderPosition", "PositionValid"): (12, 1, False, 1, 0, 0, 1, None),
    ("EncoderPosition", "Referenced"): (13, 1, False, 1, 0, 0, 1, None),
    ("EncoderPosition", "SensorError"): (14, 1, False, 1, 0, 0, 1, None),
    ("EncoderPosition", "Position"): (16, 24, True, 1e-6, 0, -0.5, 0.5, "m"),
    ("CylinderPressures", "P1Valid"): (12, 1, False, 1, 0, 0, 1, None),
    ("CylinderPressures", "P2Valid"): (13, 1, False, 1, 0, 0, 1, None),
    ("CylinderPressures", "P1"): (16, 16, False, 0.005, 0, 0, 250, "bar"),
    ("CylinderPressures", "P2"): (32, 16, False, 0.005, 0, 0, 250, "bar"),
    ("CylinderPressures", "PressureState"): (48, 8, False, 1, 0, 0, 255, "-"),
    ("ValveStatus", "SpoolFeedback"): (16, 16, True, 0.001, 0, -10, 10, "V"),
    ("ValveStatus", "CommandTimeout"): (32, 1, False, 1, 0, 0, 1, None),
    ("ValveStatus", "CommandInvalid"): (33, 1, False, 1, 0, 0, 1, None),
    ("ValveStatus", "Saturated"): (34, 1, False, 1, 0, 0, 1, None),
    ("ValveStatus", "Disabled"): (35, 1, False, 1, 0, 0, 1, None),
    ("ValveStatus", "CommandsRejected"): (48, 16, False, 1, 0, 0, 65535, "-"),
    ("ControllerStatus", "LifecycleState"): (12, 4, False, 1, 0, 0, 4, None),
    ("ControllerStatus", "FaultCode"): (16, 8, False, 1, 0, 0, 255, None),
    ("ControllerStatus", "TrackingError"): (24, 24, True, 1e-6, 0, -8, 8, "m"),
    ("ControllerStatus", "OverrunCount"): (48, 16, False, 1, 0, 0, 65535, "-"),
}

LIFECYCLE = {0: "unconfigured", 1: "inactive", 2: "active", 3: "fault", 4: "finalized"}
FAULT_CODES = {
    12: "valve_feedback",
    0: "none",
    1: "stale_encoder",
    2: "stale_pressure",
    3: "position_limit",
    4: "pressure_limit",
    5: "e2e_errors",
    6: "tracking_error",
    7: "bus_error",
    8: "estimator_disagreement",
    9: "command_slew",
    10: "operator_estop",
    11: "sensor_status",
    13: "command_limit",
    14: "scheduling_stall",
    255: "internal",
}


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(DBC, strict=True)


def test_loads_strict(db):
    assert isinstance(db, cantools.database.can.Database)
    assert {n.name for n in db.nodes} == NODES
    assert {m.name for m in db.messages} == set(MESSAGES)


@pytest.mark.parametrize("name", list(MESSAGES))
def test_message_layout(db, name):
    frame_id, sender, receivers, cycle_ms = MESSAGES[name]
    m = db.get_message_by_name(name)
    assert m.frame_id == frame_id
    assert not m.is_extended_frame
    assert not m.is_fd
    assert m.length == 8
    assert m.senders == [sender]
    assert set(m.receivers) == receivers
    assert m.cycle_time == cycle_ms
    assert m.dbc.attributes["GenMsgCycleTime"].value == cycle_ms
    assert m.comment
    assert not m.is_multiplexed()


def test_cycle_time_attribute_definition(db):
    definition = db.dbc.attribute_definitions["GenMsgCycleTime"]
    assert definition.kind == "BO_"
    assert definition.type_name == "INT"
    assert (definition.minimum, definition.maximum) == (0, 65535)
    assert definition.default_value == 0


@pytest.mark.parametrize("name", list(MESSAGES))
def test_e2e_signals(db, name):
    m = db.get_message_by_name(name)
    crc = m.get_signal_by_name("Crc")
    cnt = m.get_signal_by_name("Counter")
    assert (crc.start, crc.length, crc.is_signed, crc.byte_order) == (0, 8, False, "little_endian")
    assert (crc.scale, crc.offset, crc.minimum, crc.maximum, crc.unit) == (1, 0, 0, 255, "-")
    assert "CRC-8" in crc.comment and "J1850" in crc.comment
    assert (cnt.start, cnt.length, cnt.is_signed, cnt.byte_order) == (8, 4, False, "little_endian")
    assert (cnt.scale, cnt.offset, cnt.minimum, cnt.maximum) == (1, 0, 0, 15)


def test_every_signal_has_unit_and_comment_and_is_intel(db):
    for m in db.messages:
        for s in m.signals:
            assert s.unit, (m.name, s.name)
            assert s.comment and s.comment.strip(), (m.name, s.name)
            assert s.byte_order == "little_endian", (m.name, s.name)
            assert not s.is_float, (m.name, s.name)


def test_signal_set_is_complete(db):
    specified = {(m, s) for m, s in SIGNALS} | {(m, s) for m in MESSAGES for s in ("Crc", "Counter")}
    actual = {(m.name, s.name) for m in db.messages for s in m.signals}
    assert actual == specified


@pytest.mark.parametrize(("msg_name", "sig_name"), list(SIGNALS))
def test_signal_scaling_and_range(db, msg_name, sig_name):
    start, length, signed, scale, offset, lo, hi, unit = SIGNALS[(msg_name, sig_name)]
    s = db.get_message_by_name(msg_name).get_signal_by_name(sig_name)
    assert (s.start, s.length, s.is_signed) == (start, length, signed)
    assert math.isclose(s.scale, scale, rel_tol=1e-12)
    assert s.offset == offset
    assert (s.minimum, s.maximum) == (lo, hi)
    if unit is not None:
        assert s.unit == unit
    # The DBC range must be representable by the raw bits.
    raw_lo = -(1 << (length - 1)) if signed else 0
    raw_hi = (1 << (length - 1)) - 1 if signed else (1 << length) - 1
    assert raw_lo * scale + offset <= lo
    assert raw_hi * scale + offset >= hi


def test_no_velocity_signal(db):
    for m in db.messages:
        for s in m.signals:
            lowered = s.name.lower()
            assert "velocity" not in lowered and "speed" not in lowered, s.name


def test_value_tables(db):
    status = db.get_message_by_name("ControllerStatus")
    assert {int(k): str(v) for k, v in status.get_signal_by_name("LifecycleState").choices.items()} == LIFECYCLE
    assert {int(k): str(v) for k, v in status.get_signal_by_name("FaultCode").choices.items()} == FAULT_CODES
    pressures = db.get_message_by_name("CylinderPressures").get_signal_by_name("PressureState")
    assert {int(k): str(v) for k, v in pressures.choices.items()} == {
        0: "OK", 1: "OVERRANGE", 2: "UNDERRANGE", 3: "OPEN_CIRCUIT", 4: "SHORT_CIRCUIT", 5: "DRIFT"}
    with_choices = {(m.name, s.name) for m in db.messages for s in m.signals if s.choices}
    assert with_choices == {("ControllerStatus", "LifecycleState"), ("ControllerStatus", "FaultCode"),
                            ("CylinderPressures", "PressureState")}


def test_physical_units(db):
    units = {s.unit for m in db.messages for s in m.signals}
    assert units == {"-", "V", "m", "bar"}
