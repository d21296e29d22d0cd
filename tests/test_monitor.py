"""`hil monitor` in process on a virtual bus: what it decodes and shows, and that it never sends."""
from __future__ import annotations

import json
import threading
import time

import can
import pytest
from can.interfaces.virtual import VirtualBus
from rich.console import Console

from hil.cli.main import main
from tests.procs import ROOT
from hil.cli.monitor_cmd import render
from hil.codec import Codec
from hil.process_config import load_daemon_config


@pytest.fixture
def bus_profile(tmp_path):
    path = tmp_path / "virtual.yaml"
    path.write_text(f"interface: virtual\nchannel: monitor-{id(path)}\n")
    return path


def _play(profile_path, stop: threading.Event, sent: dict) -> None:
    """A daemon and a rig on the bus: sensor frames at 1 kHz, commands, status (active) and valve status."""
    channel = profile_path.read_text().split("channel: ")[1].strip()
    bus = can.Bus(interface="virtual", channel=channel)
    codec = Codec(load_daemon_config().dbc_path)
    frames = [("CylinderPressures", {"P1": 30.0, "P2": 60.0, "P1Valid": 1, "P2Valid": 1}),
              ("EncoderPosition", {"Position": 0.0125, "PositionValid": 1, "Referenced": 1}),
              ("ValveCommand", {"SpoolCommand": 1.5, "Enable": 1, "EncoderCounterEcho": 0}),
              ("ControllerStatus", {"LifecycleState": 2, "FaultCode": 0, "TrackingError": 0.0005, "OverrunCount": 3}),
              ("ValveStatus", {"SpoolFeedback": 1.4, "Saturated": 1})]
    while not stop.is_set():
        for name, sig in frames:
            bus.send(codec.encode(name, sig))
            sent[name] = sent.get(name, 0) + 1
        time.sleep(0.001)
    bus.shutdown()


def test_monitor_decodes_every_message_and_never_sends(bus_profile, capsys, monkeypatch):
    main_thread = threading.get_ident()
    original = VirtualBus.send

    def send(self, msg, timeout=None):
        assert threading.get_ident() != main_thread, "hil monitor called send"
        return original(self, msg, timeout)

    monkeypatch.setattr(VirtualBus, "send", send)
    stop, sent = threading.Event(), {}
    snap = _monitor(bus_profile, capsys, 0.5, lambda: _play(bus_profile, stop, sent), stop.set)
    assert snap["controller"] == {"state": "active", "fault": "none", "tracking_error_mm": 0.5, "overruns": 3}
    assert snap["position_mm"] == 12.5 and snap["reference_mm"] == 12.0  # position minus tracking error
    assert snap["pressures"] == {"p1_bar": pytest.approx(30.0), "p2_bar": pytest.approx(60.0), "valid": True}
    assert snap["command"] == {"spool_V": pytest.approx(1.5), "enable": True}
    assert snap["valve"]["saturated"] is True and snap["valve"]["spool_feedback_V"] == pytest.approx(1.4)
    for name, f in snap["frames"].items():
        assert 0 < f["count"] <= sent[name] and f["rate_hz"] > 50 and f["gap_ms"]["p50"] > 0, (name, f)
    assert snap["rejected"] == {} and snap["states_seen"] == ["active"]
    text = _text(render(snap))
    assert "active" in text and "12.500 mm" in text and "EncoderPosition" in text and "saturated" in text


def test_monitor_counts_rejected_frames_as_seen(bus_profile, capsys):
    channel = bus_profile.read_text().split("channel: ")[1].strip()
    sender = can.Bus(interface="virtual", channel=channel)
    codec = Codec(load_daemon_config().dbc_path)

    def noise():
        _wait_for_listener(channel)
        good = codec.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1})
        sender.send(good)
        sender.send(can.Message(arbitration_id=good.arbitration_id, data=bytes(8), is_extended_id=False))  # bad CRC
        sender.send(can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False))  # not in the DBC: filtered

    snap = _monitor(bus_profile, capsys, 0.6, noise, sender.shutdown)
    assert snap["controller"] is None and snap["frames"]["EncoderPosition"]["count"] == 1
    assert snap["rejected"] == {"EncoderPosition/crc": 1}, snap["rejected"]
    assert "no ControllerStatus yet" in _text(render(snap))


def _wait_for_listener(channel: str, timeout_s: float = 10.0) -> None:
    """Until the monitor's bus has joined the virtual channel (a frame sent before that reaches no one)."""
    from can.interfaces import virtual
    end = time.monotonic() + timeout_s
    while len(virtual.channels.get(channel, ())) < 2 and time.monotonic() < end:  # the sender's and the monitor's
        time.sleep(0.005)


def _monitor(bus_profile, capsys, duration_s, background, finish) -> dict:
    """`hil monitor --duration S --json` with ``background`` running on the bus; the one snapshot printed."""
    thread = threading.Thread(target=background)
    thread.start()
    try:
        assert main(["monitor", "--bus", str(bus_profile), "--duration", str(duration_s), "--json"]) == 0
    finally:
        finish()
        thread.join()
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 1, lines
    return json.loads(lines[0])


def _text(renderable) -> str:
    console = Console(record=True, width=140)
    console.print(renderable)
    return console.export_text()


def test_monitor_reads_a_rig_dbc_through_its_signal_map():
    """config/rig_example: other names, Motorola, counts, MPa, percent, mA - the same snapshot in SI at the edges."""
    from hil.tools.monitor import BusWatch
    cfg = load_daemon_config(ROOT / "config" / "rig_example" / "daemon.yaml")
    sender, watch = cfg.make_codec(), BusWatch(cfg.make_codec(), cfg.signals)
    m = cfg.signals

    def frame(*entries):
        values = {ref.signal: ref.to_dbc(v) for ref, v in entries}
        return sender.encode(entries[0][0].message, values)

    watch.feed(frame((m.sensors.position_m, 0.0125), (m.sensors.position_valid, 1), (m.sensors.position_referenced, 1)))
    watch.feed(frame((m.sensors.p1_Pa, 3.0e6), (m.sensors.p1_valid, 1)))
    watch.feed(frame((m.sensors.p2_Pa, 6.0e6), (m.sensors.p2_valid, 1)))
    watch.feed(frame((m.command.valve_V, 1.5), (m.command.enable, 1)))
    watch.feed(frame((m.valve.spool_feedback_V, 1.25), (m.valve.disabled, 0)))
    watch.feed(frame((m.status.lifecycle_state, 2), (m.status.fault_code, 0)))
    snap = watch.snapshot()
    assert snap["rejected"] == {}
    assert snap["position_mm"] == pytest.approx(12.5, abs=1e-3)
    assert snap["pressures"] == {"p1_bar": pytest.approx(30.0, abs=0.01), "p2_bar": pytest.approx(60.0, abs=0.01),
                                 "valid": True}
    assert snap["command"] == {"spool_V": pytest.approx(1.5, abs=0.01), "enable": True}
    assert snap["valve"]["spool_feedback_V"] == pytest.approx(1.25, abs=0.01) and snap["valve"]["saturated"] is None
    assert snap["controller"] == {"state": "active", "fault": "none", "tracking_error_mm": None, "overruns": None}
    assert snap["reference_mm"] is None   # this status frame carries no tracking error
    assert "active" in _text(render({"bus": "virtual", "elapsed_s": 0.0, **snap}))


def test_monitor_shows_no_flag_the_rig_does_not_report():
    """config/rig_minimal: no valid, referenced or sensor error flags in its map: the
    snapshot says null (not reported), not true, and the view does not call the pressures invalid."""
    from hil.tools.monitor import BusWatch
    cfg = load_daemon_config(ROOT / "config" / "rig_minimal" / "daemon.yaml")
    sender, watch = cfg.make_codec(), BusWatch(cfg.make_codec(), cfg.signals)
    m = cfg.signals
    watch.feed(sender.encode(m.encoder_message, {m.sensors.position_m.signal: 0.01}))
    watch.feed(sender.encode("PRESS_DATA", {"PCap": 30.0, "PRod": 60.0}))
    snap = watch.snapshot()
    assert snap["encoder"] == {"valid": None, "referenced": None, "sensor_error": None}
    assert snap["pressures"]["valid"] is None and snap["controller"] is None
    assert "invalid" not in _text(render({"bus": "virtual", "elapsed_s": 0.0, **snap}))


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _encoder_frames(codec: Codec, n: int, clock: _Clock, watch, period_s: float = 0.001) -> None:
    for _ in range(n):
        clock.t += period_s
        msg = codec.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1})
        msg.timestamp = clock.t
        watch.feed(msg)


def test_rate_and_age_follow_the_clock_and_decay_when_frames_stop():
    """1 kHz for 3 s, then silence: the rate falls within the window and the message turns stale."""
    from hil.tools.monitor import RATE_WINDOW_S, STALE_S, BusWatch
    cfg = load_daemon_config()
    clock = _Clock()
    watch = BusWatch(cfg.make_codec(), cfg.signals, clock=clock)
    sender = Codec(cfg.dbc_path)
    snap = watch.snapshot()["frames"]["EncoderPosition"]
    assert snap == {"count": 0, "rate_hz": None, "age_ms": None, "stale": None, "gap_ms": None}
    _encoder_frames(sender, 300, clock, watch)                          # 0.3 s: less than the window
    f = watch.snapshot()["frames"]["EncoderPosition"]
    assert f["rate_hz"] == pytest.approx(1000.0, rel=0.01) and f["age_ms"] == 0.0 and f["stale"] is False
    _encoder_frames(sender, 2700, clock, watch)                         # 3 s in all
    f = watch.snapshot()["frames"]["EncoderPosition"]
    assert f["count"] == 3000 and f["rate_hz"] == pytest.approx(1000.0, rel=0.01)
    assert f["gap_ms"]["p50"] == pytest.approx(1.0) and f["gap_ms"]["max"] == pytest.approx(1.0)
    clock.t += 0.5 * RATE_WINDOW_S                                      # silence: half the window
    f = watch.snapshot()["frames"]["EncoderPosition"]
    assert f["age_ms"] == pytest.approx(500.0) and f["stale"] is False
    assert f["rate_hz"] == pytest.approx(500.0, rel=0.01)               # half the window still holds frames
    clock.t += STALE_S                                                  # 1.5 s after the last frame
    f = watch.snapshot()["frames"]["EncoderPosition"]
    assert f["stale"] is True and f["rate_hz"] == 0.0 and f["age_ms"] == pytest.approx(1500.0)
    assert f["count"] == 3000                                           # the count stays, the rate does not
    clock.t += 10.0
    f = watch.snapshot()["frames"]["EncoderPosition"]
    assert f["rate_hz"] == 0.0 and f["age_ms"] == pytest.approx(11500.0)
    text = _text(render({"bus": "virtual", "elapsed_s": 14.0, **watch.snapshot()}))
    assert "stale" in text and "age [ms]" in text and "gap p99 [ms]" in text
    _encoder_frames(sender, 1, clock, watch)                            # back: fresh, no longer stale
    f = watch.snapshot()["frames"]["EncoderPosition"]
    assert f["stale"] is False and f["age_ms"] == 0.0 and f["rate_hz"] == pytest.approx(1.0)


def test_rate_of_a_message_that_began_and_stopped_inside_the_window():
    from hil.tools.monitor import BusWatch
    cfg = load_daemon_config()
    clock = _Clock()
    watch = BusWatch(cfg.make_codec(), cfg.signals, clock=clock)
    _encoder_frames(Codec(cfg.dbc_path), 101, clock, watch)   # 100 gaps of 1 ms
    assert watch.snapshot()["frames"]["EncoderPosition"]["rate_hz"] == pytest.approx(1000.0)
    clock.t += 0.1                                            # silent for as long again: half the rate
    assert watch.snapshot()["frames"]["EncoderPosition"]["rate_hz"] == pytest.approx(500.0, rel=0.01)


def test_monitor_warns_and_fails_when_no_frame_arrives(bus_profile, capsys):
    assert main(["monitor", "--bus", str(bus_profile), "--duration", "0.3", "--json"]) == 1
    out = capsys.readouterr()
    snap = json.loads(out.out.splitlines()[-1])
    assert snap["frames_received"] == 0
    assert "warning: no frame received in 0.3 s" in out.err and "hil demo --monitor" in out.err


def test_monitor_refuses_ip_multicast_outside_a_namespace_and_names_hil_demo_monitor(capsys, monkeypatch):
    from hil.cli import monitor_cmd
    monkeypatch.setattr(monitor_cmd, "only_loopback", lambda: False)
    assert main(["monitor", "--bus", "udp_multicast", "--once", "--json"]) == 3
    err = capsys.readouterr().err
    assert "hil demo --monitor" in err and "unshare" in err
