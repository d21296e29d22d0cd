"""plant-emulator: config, physics timing, lock-step and real-time loops on a virtual bus, one netns run.

The in-process tests put the emulator on python-can's ``virtual`` bus (a fresh
channel per test) and play the controller with a second Bus object and an own
Codec on the same channel.  The cross-process test runs the console script and
a fake controller over udp_multicast inside a private network namespace.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from pathlib import Path

import can
import pytest
import yaml

from hil.codec import Codec
from hil.config import Disturbance
from hil.jit import array
from hil.schema import ConfigError, load_yaml
from plant_emulator.cli import main as cli_main
from plant_emulator.physics.ode3 import ode3_step
from plant_emulator.config import DEFAULT_EMULATOR_CONFIG, load_emulator_config
from hil.transport.bus import open_bus
from plant_emulator.emulator import Emulator
from plant_emulator.loops import RealtimeLoop, StartupTimeout
from plant_emulator.link import BusLink, LatencyTracker
from plant_emulator.physics.core import PlantCore
from plant_emulator.physics.plant import Plant

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "vccs.dbc"
CFG = load_emulator_config(DEFAULT_EMULATOR_CONFIG)
PERIOD = CFG.emulator.encoder_period_s


# ----------------------------------------------------------------- helpers

def virtual_cfg(*, emulator: dict | None = None, sensors: dict | None = None, valve: dict | None = None, **top):
    """The shipped config on a fresh virtual channel, with changes per section."""
    channel = f"emu-{uuid.uuid4().hex[:12]}"
    cfg = dataclasses.replace(CFG, bus={"interface": "virtual", "channel": channel}, **top)
    if emulator:
        cfg = dataclasses.replace(cfg, emulator=dataclasses.replace(cfg.emulator, **emulator))
    if sensors:
        cfg = dataclasses.replace(cfg, sensors=dataclasses.replace(cfg.sensors, **sensors))
    if valve:
        cfg = dataclasses.replace(cfg, valve=dataclasses.replace(cfg.valve, **valve))
    return cfg


class FakeController:
    """The controller's side of the bus: its own Codec and Bus object on the emulator's virtual channel."""

    def __init__(self, channel: str) -> None:
        # the widest counter step accepted: a real-time emulator that was not scheduled for a few periods
        # catches up and its frames of those instants are lost (their counters skipped), by design
        self.codec = Codec(DBC, max_counter_delta=15)
        #: the same frames with their CRC checked but not their counter: after a stall of 16 periods or more the
        #: 4-bit counter has wrapped to the step the codec reads as a repeat (the emulator catches up by design)
        self._wrapped = Codec(DBC, e2e={n: ("Crc", None) for n in ("EncoderPosition", "CylinderPressures", "ValveStatus")})
        self._last_s: dict[int, float] = {}
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.order: list[str] = []

    def close(self) -> None:
        self.bus.shutdown()

    def status(self) -> None:
        self.bus.send(self.codec.encode("ControllerStatus", {"LifecycleState": 1}))

    def command(self, u: float, echo: int, enable: int = 1) -> can.Message:
        """Send a ValveCommand; the frame sent (to send it again)."""
        msg = self.codec.encode("ValveCommand", {"SpoolCommand": u, "Enable": enable, "EncoderCounterEcho": echo})
        self.bus.send(msg)
        return msg

    def recv(self, timeout: float):
        """(name, signals, payload bytes) of the next frame, or None."""
        msg = self.bus.recv(timeout)
        if msg is None:
            return None
        decoded = self.codec.decode(msg)
        gap_s = msg.timestamp - self._last_s.get(msg.arbitration_id, msg.timestamp)
        self._last_s[msg.arbitration_id] = msg.timestamp
        if decoded is None and self.codec.last_rejection[1] in ("counter_repeat", "counter_skip") \
                and gap_s >= 15.5 * PERIOD:
            decoded = self._wrapped.decode(msg)  # a stall of the emulator (or of this test) wrapped the counter
        assert decoded is not None, (msg, self.codec.rejected, f"{gap_s * 1e3:.1f} ms after the last one")
        self.order.append(decoded[0])
        return decoded[0], decoded[1], bytes(msg.data)

    def instant(self, timeout: float = 2.0) -> dict:
        """Frames up to and including the next EncoderPosition: name -> (signals, payload)."""
        got = {}
        end = time.monotonic() + timeout
        while True:
            frame = self.recv(max(0.0, end - time.monotonic()))
            assert frame is not None, f"no EncoderPosition within {timeout} s (got {list(got)})"
            got[frame[0]] = frame[1:]
            if frame[0] == "EncoderPosition":
                return got


class EmulatorRun:
    """The emulator in a thread with a fake controller on its virtual bus; ``summary`` once the block ends.

    ``with EmulatorRun(emu) as run:`` ... ``run.fake`` talks to it; leaving the block stops the
    emulator, re-raises what its loop raised and closes the fake controller.
    """

    def __init__(self, emu: Emulator, duration_s: float | None = None) -> None:
        self.emu, self.duration_s = emu, duration_s
        self.fake = FakeController(emu.cfg.bus["channel"])
        self.summary: dict = {}
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.summary = self.emu.run(duration_s=self.duration_s)
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            self._error = exc

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def wait(self, timeout_s: float) -> None:
        """Give a run with a duration the time to end by itself."""
        self._thread.join(timeout_s)

    def __enter__(self) -> EmulatorRun:
        self._thread.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        try:
            self.emu.stop.set()
            self._thread.join(5.0)
            assert not self._thread.is_alive(), "the emulator loop did not stop"
            if self._error is not None:
                raise self._error
        finally:
            self.fake.close()


def counter(signals: dict) -> int:
    return int(signals["Counter"])


# ------------------------------------------------------------------ config

def _mutated(tmp_path: Path, mutate) -> Path:
    data = load_yaml(DEFAULT_EMULATOR_CONFIG)
    data["dbc"] = str(DBC)
    mutate(data)
    path = tmp_path / "emulator.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("profile", ["", "rig_example"])
def test_the_daemon_config_states_its_amplifiers_timeout(profile):
    """hil doctor checks a machine against daemon.valve_command_timeout_s: the shipped pairs state the
    amplifier their emulator plays (100 ms beside an ordinary computer's daemon profile, a rig's 20 ms)."""
    from hil.process_config import load_daemon_config
    emulator = load_emulator_config(ROOT / "config" / profile / "emulator.yaml")
    daemon = load_daemon_config(ROOT / "config" / profile / "daemon.yaml").daemon
    assert emulator.valve.command_timeout_s == daemon.valve_command_timeout_s
    assert daemon.valve_command_timeout_s >= daemon.stall_timeout_s  # the daemon's own bound answers first


def test_shipped_config_loads_with_its_defaults():
    assert CFG.lockstep is False and CFG.seed == 1
    assert CFG.bus["interface"] == "hil_udp_multicast" and CFG.bus["hop_limit"] == 0
    assert CFG.dbc_path == DBC.resolve()
    assert CFG.sensors.pressure_noise_std_Pa == 0.0 and CFG.sensor_model_config().seed == 1
    assert CFG.valve.spool_time_constant_s == 0.0 and CFG.valve.command_timeout_s == 0.1
    e = CFG.emulator
    assert (e.encoder_period_s, e.pressure_period_s, e.status_period_s, e.lockstep_resend_s, e.startup_wait_s) == \
        (0.001, 0.001, 0.01, 10.0, 120.0)
    assert (e.pressure_every, e.status_every, CFG.steps_per_period) == (1, 10, 1)
    assert CFG.plant.mass_kg == 600.0 and CFG.disturbance.amplitude_N == 60.0


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d["sensors"].__setitem__("pressure_noise_std_Pa", -1),
     "sensors.pressure_noise_std_Pa: expected a number >= 0, got -1"),
    (lambda d: d["emulator"].__setitem__("status_period_s", 0.0015),
     "emulator.status_period_s: expected a whole multiple of encoder_period_s (0.001), got 0.0015"),
    (lambda d: d["sensors"].__setitem__("seed", 3), "sensors.seed: expected one of the known keys"),
    (lambda d: d.__setitem__("lockstep", "yes"), "lockstep: expected true or false, got 'yes'"),
    (lambda d: d.pop("bus"), "bus: expected this key to be set, got nothing"),
    (lambda d: d.__setitem__("bus", "nope"), "bus: expected a bus profile name"),
    (lambda d: d.__setitem__("dbc", "missing.dbc"), "dbc: expected a DBC file"),
    (lambda d: d["valve"].__setitem__("command_timeout_s", 0), "valve.command_timeout_s: expected a positive number"),
    (lambda d: d["emulator"].__setitem__("encoder_period_s", 0.0005),
     "emulator.encoder_period_s: expected a whole multiple of plant.step_s"),
])
def test_bad_config_names_file_and_dotted_key(tmp_path, mutate, message):
    path = _mutated(tmp_path, mutate)
    with pytest.raises(ConfigError) as info:
        load_emulator_config(path)
    assert str(info.value).startswith(f"{path}: "), str(info.value)
    assert message in str(info.value)


def test_cli_refuses_bad_config_with_exit_2(tmp_path, capsys):
    path = _mutated(tmp_path, lambda d: d["valve"].__setitem__("u_max_V", -3))
    assert cli_main(["--config", str(path), "--duration", "0.01"]) == 2
    err = capsys.readouterr().err
    assert f"plant-emulator: refusing to start: {path}: valve.u_max_V: expected a positive number, got -3" in err
    assert "Traceback" not in err
    assert cli_main(["--bus", "no-such-profile", "--duration", "0.01"]) == 2
    assert "command line: --bus: expected a bus profile name" in capsys.readouterr().err


def test_cli_help_has_an_example(capsys):
    with pytest.raises(SystemExit) as info:
        cli_main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "--lockstep" in out and "example" in out and "plant-emulator --lockstep --duration" in out


def test_cli_lockstep_without_controller_exits_4(tmp_path, capsys):
    path = _mutated(tmp_path, lambda d: d["emulator"].__setitem__("startup_wait_s", 0.1))
    assert cli_main(["--config", str(path), "--lockstep", "--bus", "virtual", "--duration", "1", "--json"]) == 4
    captured = capsys.readouterr()
    assert "no ControllerStatus frame" in captured.err
    summary = json.loads(captured.out)
    assert summary["steps"] == 0 and summary["frames"]["sent"]["EncoderPosition"] == 0


# ------------------------------------------------------------- physics/time

def test_inputs_changing_within_a_step_are_the_reference_ode3_sub_steps():
    """step_with_inputs: sub-step k under inputs[k], bit for bit the pure-Python ode3 over the derivatives."""
    plant = Plant(CFG.plant, disturbance=CFG.disturbance)
    h = plant.substep_s
    for k in range(300):
        inputs = [4.0 * math.sin((k * CFG.plant.substeps + j) / 17.0) for j in range(CFG.plant.substeps)]
        y, t0 = plant.state, plant.t_s
        for j, u in enumerate(inputs):
            y = ode3_step(lambda t, z, u=u: plant.derivatives(t, z, u), t0 + j * h, y, h)
        plant.step_with_inputs(array(inputs))
        assert plant.state == y and plant.t_s == pytest.approx((k + 1) * CFG.plant.step_s, rel=1e-12)


def test_command_applies_from_the_first_substep_after_its_arrival():
    h = CFG.plant.step_s / CFG.plant.substeps
    core = PlantCore(CFG)
    core.apply_command(1.2 * h, True, 2.0)          # after sub-step 1 started: applies from sub-step 2
    core.apply_command(3.5 * h, True, -1.0)         # after the last sub-step started: next period
    core.advance()
    ref = Plant(CFG.plant, disturbance=CFG.disturbance)
    ref.step_with_inputs(array([0.0, 0.0, 2.0, 2.0]))
    assert core.plant.state == ref.state
    core.advance()
    ref.step(-1.0)
    assert core.plant.state == ref.state and core.steps == 2 and core.t_s == 2 * PERIOD


def test_valve_watchdog_runs_on_emulator_time():
    core = PlantCore(CFG)
    core.apply_command(0.0, True, 3.0)
    for _ in range(round(CFG.valve.command_timeout_s / CFG.emulator.encoder_period_s)):  # exactly as old: valid
        core.advance()
    assert core.valve.spool_V == 3.0 and core.valve_timeouts == 0
    core.advance()
    assert core.valve.spool_V == 0.0 and core.valve.timed_out and core.valve_timeouts == 1
    struck_s, age_s = core.last_valve_timeout  # the first sub-step past the timeout
    assert CFG.valve.command_timeout_s < age_s <= CFG.valve.command_timeout_s + core.substep_s and struck_s == age_s
    core.apply_command(core.t_s, True, 1.0)
    core.advance()
    assert core.valve.spool_V == 1.0 and not core.valve.timed_out


def test_latency_percentiles():
    lat = LatencyTracker()
    for i in range(1000):
        lat.sent(i % 16, 0)
        assert lat.answered(i % 16, (i + 1) * 1000)
        assert not lat.answered(i % 16, 5_000_000)    # a second answer to the same frame is not a sample
    s = lat.summary()
    assert (s["p50"], s["p99"], s["p99.9"], s["max"], s["n"]) == (500, 990, 999, 1000.0, 1000)


# ---------------------------------------------------------------- lock-step

def test_lockstep_protocol_on_a_virtual_bus():
    cfg = virtual_cfg(lockstep=True, emulator={"lockstep_resend_s": 30.0})
    emu = Emulator(cfg)
    with EmulatorRun(emu) as run:
        fake = run.fake
        assert fake.recv(0.3) is None, "published before a controller was seen"
        assert sum(emu.link.sent.values()) == 0
        fake.command(5.0, 0)                          # a command before the controller status: ignored
        fake.status()
        first = fake.instant()
        assert fake.order == ["ValveStatus", "CylinderPressures", "EncoderPosition"]
        assert emu.core.steps == 0
        x0 = first["EncoderPosition"][0]["Position"]
        p1_0 = first["CylinderPressures"][0]["P1"]
        assert first["EncoderPosition"][0]["PositionValid"] == 1 and first["EncoderPosition"][0]["Referenced"] == 1
        assert p1_0 == pytest.approx(CFG.plant.initial_p1_Pa / 1e5, abs=0.005)
        echo = counter(first["EncoderPosition"][0])
        for k in range(1, 61):
            fake.command(2.0, echo)
            inst = fake.instant()
            assert emu.core.steps == k and emu.core.t_s == pytest.approx(k * PERIOD, abs=1e-15)
            assert "CylinderPressures" in inst
            assert ("ValveStatus" in inst) == (k % 10 == 0)
            echo = counter(inst["EncoderPosition"][0])
        assert inst["EncoderPosition"][0]["Position"] > x0 + 1e-4        # u > 0 extends
        assert inst["ValveStatus"][0]["SpoolFeedback"] == pytest.approx(2.0)
        assert inst["ValveStatus"][0]["Disabled"] == 0
        fake.command(2.0, (echo + 7) % 16)            # stale echo: ignored
        assert fake.recv(0.2) is None and emu.core.steps == 60
        fake.command(-2.0, echo)
        fake.instant()
        assert emu.core.steps == 61
    summary = run.summary
    assert summary["mode"] == "lockstep" and summary["steps"] == 61
    assert summary["stale_commands"] == 1 and summary["resends"] == 0
    assert summary["frames"]["sent"]["EncoderPosition"] == 62
    assert summary["frames"]["received"]["ValveCommand"] == 63
    assert summary["e2e_latency_us"]["n"] == 61
    assert summary["sim_time_s"] == pytest.approx(0.061)
    assert summary["final_state"]["spool_V"] == -2.0


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_frames_queued_when_the_loop_stops_are_read_and_counted(lockstep):
    # a controller stopped first: its last frames sit in the queue of an emulator starved of CPU at the end
    emu = Emulator(virtual_cfg(lockstep=lockstep))
    fake = FakeController(emu.cfg.bus["channel"])
    try:
        for _ in range(3):
            fake.status()
        fake.command(0.0, 0, enable=0)
        fake.command(0.0, 1, enable=0)
        emu.stop.set()
        summary = emu.run()
    finally:
        fake.close()
    assert summary["frames_read_at_stop"] == 5
    assert summary["frames"]["received"] == {"ValveCommand": 2, "ControllerStatus": 3}
    assert summary["frames"]["rejected"] == {}


def _raw_instant(fake) -> dict[str, bytes]:
    """The payloads of the frames up to the next EncoderPosition, read raw: the controller's codec would call an
    instant sent again a repeat."""
    got: dict[str, bytes] = {}
    while "EncoderPosition" not in got:
        msg = fake.bus.recv(1.0)
        assert msg is not None, f"no EncoderPosition within 1 s (got {list(got)})"
        got[fake.codec.name_of(msg.arbitration_id)] = bytes(msg.data)
    return got


def test_lockstep_resends_the_instant_when_no_command_comes():
    cfg = virtual_cfg(lockstep=True, emulator={"lockstep_resend_s": 0.05})
    emu = Emulator(cfg)
    with EmulatorRun(emu) as run:
        fake = run.fake
        fake.status()
        first = fake.instant()
        again = _raw_instant(fake)
        # the sensor frames of instant 0 byte for byte (the same alive counters); the valve status is not resent
        assert again == {name: first[name][1] for name in ("CylinderPressures", "EncoderPosition")}
        assert emu.core.steps == 0
        fake.command(1.0, counter(first["EncoderPosition"][0]))
        fake.instant()
        assert emu.core.steps == 1
    summary = run.summary
    assert summary["resends"] >= 1


def test_a_command_sent_again_byte_for_byte_is_taken_once_not_rejected():
    """A lock-step daemon answers an instant sent again with the same command frame (hil.daemon.core): the
    emulator, which had it, counts a retransmission; its codec would have called it a repeat (CommandInvalid)."""
    cfg = virtual_cfg(lockstep=True, emulator={"lockstep_resend_s": 30.0})
    emu = Emulator(cfg)
    with EmulatorRun(emu) as run:
        fake = run.fake
        fake.status()
        cmd = fake.command(1.0, counter(fake.instant()["EncoderPosition"][0]))
        fake.instant()
        fake.bus.send(cmd)  # the same frame again
        end = time.monotonic() + 5
        while emu.link.command_retransmissions == 0 and time.monotonic() < end:
            time.sleep(0.01)
        assert emu.core.steps == 1
    assert run.summary["command_retransmissions"] == 1 and emu.link.commands_rejected == 0


def test_rejected_command_sets_command_invalid_until_the_next_status():
    cfg = virtual_cfg(lockstep=True, emulator={"lockstep_resend_s": 30.0})
    emu = Emulator(cfg)
    with EmulatorRun(emu) as run:
        fake = run.fake
        fake.status()
        inst = fake.instant()
        bad = Codec(DBC).encode("ValveCommand", {"SpoolCommand": 1.0, "Enable": 1,
                                                 "EncoderCounterEcho": counter(inst["EncoderPosition"][0])})
        bad.data[0] ^= 0x5A                                   # CRC broken
        fake.bus.send(bad)
        seen = []
        for _ in range(20):
            fake.command(1.0, counter(inst["EncoderPosition"][0]))
            inst = fake.instant()
            if "ValveStatus" in inst:
                seen.append(inst["ValveStatus"][0])
    summary = run.summary
    assert [(s["CommandInvalid"], s["CommandsRejected"]) for s in seen] == [(1, 1), (0, 1)]
    assert summary["frames"]["rejected"] == {"ValveCommand/crc": 1} and summary["steps"] == 20


def test_lockstep_startup_timeout():
    emu = Emulator(virtual_cfg(lockstep=True, emulator={"startup_wait_s": 0.1}))
    with pytest.raises(StartupTimeout):
        emu.run()
    assert emu.summary["steps"] == 0


def _without_status(**kw):
    """The shipped config with a signal map that has no controller status message (as many rigs' DBCs)."""
    cfg = virtual_cfg(**kw)
    return dataclasses.replace(cfg, signals=dataclasses.replace(cfg.signals, status=None))


def test_lockstep_without_a_status_frame_announces_instant_0_until_a_command_answers():
    emu = Emulator(_without_status(lockstep=True, emulator={"lockstep_resend_s": 30.0}))
    with EmulatorRun(emu) as run:
        fake = run.fake                                    # sends no status: the map has none
        first = fake.instant()
        for _ in range(2):                                 # instant 0, again and again, byte for byte
            again = _raw_instant(fake)
            assert again == {name: first[name][1] for name in ("CylinderPressures", "EncoderPosition")}
        assert emu.core.steps == 0
        fake.command(1.0, counter(first["EncoderPosition"][0]))
        nxt = fake.instant()
        assert emu.core.steps == 1 and nxt["EncoderPosition"][1] != first["EncoderPosition"][1]
        fake.command(1.0, counter(nxt["EncoderPosition"][0]))
        fake.instant()
        assert emu.core.steps == 2
    assert run.summary["resends"] == 0                     # the announcement is not a lost frame sent again


def test_lockstep_without_a_status_frame_gives_up_after_startup_wait():
    emu = Emulator(_without_status(lockstep=True, emulator={"startup_wait_s": 0.3}))
    with pytest.raises(StartupTimeout, match="no ValveCommand answering instant 0 from a controller within 0.3 s"):
        emu.run()
    assert emu.summary["steps"] == 0


def _lockstep_payloads(seed: int, noise_Pa: float, steps: int = 120) -> list[bytes]:
    cfg = virtual_cfg(lockstep=True, seed=seed, sensors={"pressure_noise_std_Pa": noise_Pa},
                      emulator={"lockstep_resend_s": 30.0})
    emu = Emulator(cfg)
    payloads = []
    with EmulatorRun(emu, steps * PERIOD) as run:
        fake = run.fake
        fake.status()
        for k in range(steps + 1):
            inst = fake.instant()
            payloads += [inst["CylinderPressures"][1], inst["EncoderPosition"][1]]
            if k < steps:
                enable = 0 if 40 <= k < 50 else 1
                fake.command(6.0 * math.sin(k / 9.0), counter(inst["EncoderPosition"][0]), enable)
        run.wait(5.0)
    summary = run.summary
    assert summary["steps"] == steps
    return payloads


def test_lockstep_is_reproducible_and_seeded():
    a = _lockstep_payloads(seed=1, noise_Pa=0.0)
    assert a == _lockstep_payloads(seed=1, noise_Pa=0.0)
    assert len(set(a[1::2])) > 50                     # the piston moved
    noisy = _lockstep_payloads(seed=7, noise_Pa=3000.0)
    assert noisy == _lockstep_payloads(seed=7, noise_Pa=3000.0)
    other = _lockstep_payloads(seed=8, noise_Pa=3000.0)
    assert noisy[0::2] != other[0::2]                  # pressures differ with the seed
    assert noisy[1::2] == other[1::2] == a[1::2]       # noise on pressures only (no feedback here)


SHIPPED_SETS = {"vccs": DEFAULT_EMULATOR_CONFIG, "rig_example": ROOT / "config" / "rig_example" / "emulator.yaml",
                "rig_minimal": ROOT / "config" / "rig_minimal" / "emulator.yaml",
                "can_fd": ROOT / "config" / "can_fd" / "emulator.yaml",
                "rig_minimal_fd": ROOT / "config" / "rig_minimal_fd" / "emulator.yaml"}


@pytest.mark.parametrize("name", list(SHIPPED_SETS))
def test_a_frozen_command_counter_is_rejected_and_the_valve_times_out_to_zero(name):
    """A controller whose command alive counter stopped (a hung task re-sending its last frame with new data):
    the amplifier rejects every command after the first as a repeat and drives the spool to zero after its
    timeout, on every shipped DBC (CRC and counter, Motorola, a counter without a CRC)."""
    cfg = load_emulator_config(SHIPPED_SETS[name])
    cfg = dataclasses.replace(cfg, bus={"interface": "virtual", "channel": f"emu-{uuid.uuid4().hex[:12]}"})
    emu = Emulator(cfg)
    codec, smap = cfg.make_codec(), cfg.signals
    command, encoder = smap.command, codec.key(smap.encoder_message)
    bus = can.Bus(**cfg.bus)
    summary: dict = {}
    runner = threading.Thread(target=lambda: summary.update(emu.run(duration_s=0.5)), daemon=True)
    runner.start()
    frozen = None
    try:
        while runner.is_alive():
            msg = bus.recv(0.05)
            if msg is None or (msg.arbitration_id, msg.is_extended_id) != encoder:
                continue
            values = {command.valve_V.signal: command.valve_V.to_dbc(2.0)}
            if command.enable is not None:
                values[command.enable.signal] = 1
            cmd = codec.encode(smap.command_message, values)
            if frozen is None:
                frozen = codec.counter_in(cmd)          # the first command is valid ...
            else:                                        # ... then the counter stands still
                cmd = can.Message(arbitration_id=cmd.arbitration_id, is_extended_id=cmd.is_extended_id,
                                  data=codec.resealed(cmd, frozen))
            bus.send(cmd)
    finally:
        runner.join(5.0)
        bus.shutdown()
    timeout_s = cfg.valve.command_timeout_s
    repeats = summary["frames"]["rejected"].get(f"{smap.command_message}/counter_repeat", 0)
    assert repeats > 0.5 * (0.5 - timeout_s) / PERIOD, summary["frames"]["rejected"]
    struck = summary["last_valve_timeout"]
    assert struck is not None and struck["after_command_ms"] >= timeout_s * 1e3, struck
    assert summary["final_state"]["spool_V"] == 0.0


# ---------------------------------------------------------------- real time

def test_realtime_rate_timeout_and_recovery():
    cfg = virtual_cfg(valve={"command_timeout_s": 0.02})  # a rig's amplifier: times out inside the silent 100 ms
    emu = Emulator(cfg, disturbance=Disturbance(0.0, 0.0))
    statuses = []                                     # (wall time, signals) of each ValveStatus
    with EmulatorRun(emu, 0.45) as run:
        fake = run.fake
        t0 = time.monotonic()
        phase_end = {"answer": t0 + 0.15, "silent": t0 + 0.25}
        recovered_at = None
        while run.running and time.monotonic() < t0 + 2.0:
            frame = fake.recv(0.05)
            if frame is None:
                continue
            name, sig, _ = frame
            now = time.monotonic()
            if name == "ValveStatus":
                statuses.append((now, sig))
            if name == "EncoderPosition":
                if now < phase_end["answer"]:
                    fake.command(1.0, counter(sig))
                elif now >= phase_end["silent"]:
                    if recovered_at is None:
                        recovered_at = now
                    fake.command(1.5, counter(sig))
        run.wait(3.0)
    summary = run.summary
    assert summary["mode"] == "realtime"
    expected = summary["wall_s"] / PERIOD
    sent = summary["frames"]["sent"]["EncoderPosition"]
    assert 0.6 * expected <= sent <= 1.1 * expected + 1, (sent, expected)
    assert summary["frames"]["sent"]["CylinderPressures"] == sent
    answering = [s for t, s in statuses if t0 + 0.05 < t < phase_end["answer"]]
    assert answering and all(s["CommandTimeout"] == 0 and s["SpoolFeedback"] == pytest.approx(1.0)
                             for s in answering)
    silent = [s for t, s in statuses if phase_end["answer"] + 0.05 < t < phase_end["silent"]]
    assert silent and all(s["CommandTimeout"] == 1 and s["SpoolFeedback"] == 0.0 for s in silent), silent
    after = [s for t, s in statuses if recovered_at is not None and t > recovered_at + 0.03]
    assert after and all(s["CommandTimeout"] == 0 and s["SpoolFeedback"] == pytest.approx(1.5) for s in after)
    assert summary["valve_timeouts"] == 1
    assert summary["e2e_latency_us"]["n"] > 0.5 * sent
    assert summary["final_state"]["x_m"] > 0.0


def test_realtime_integrates_missed_periods_and_publishes_the_newest_instant():
    """A fake monotonic clock (0.3 ms per reading) that jumps 5.2 ms once: the plant keeps up with the clock."""
    cfg = virtual_cfg()
    core, codec = PlantCore(cfg), Codec(DBC)
    bus = open_bus(cfg.bus, BusLink.receive_filters(codec, cfg.signals))
    now = [10**9]

    def clock() -> int:
        now[0] += 300_000
        if now[0] == 10**9 + 60 * 300_000:
            now[0] += 5_200_000
        return now[0]

    loop = RealtimeLoop(core, BusLink(codec, bus, cfg.signals), threading.Event(), duration_s=0.03, clock=clock)
    try:
        stats = loop.run()
    finally:
        bus.shutdown()
    published = loop.link.sent["EncoderPosition"]
    assert stats.late_periods >= 4 and stats.late_periods == stats.max_lateness_ns // round(PERIOD * 1e9)
    assert core.steps == published - 1 + stats.late_periods
    elapsed_s = (now[0] - loop.t0_ns) * 1e-9
    assert elapsed_s - 2 * PERIOD <= core.t_s <= elapsed_s


# ------------------------------------------------------------ cross-process

FAKE_CONTROLLER = textwrap.dedent("""\
    import sys, time
    from hil.transport.bus import open_bus, resolve_profile
    from hil.codec import Codec
    codec = Codec(sys.argv[1])
    bus = open_bus(resolve_profile("udp_multicast", "fake"),
                   receive=[(codec.frame_id(n), False) for n in ("EncoderPosition", "CylinderPressures", "ValveStatus")])
    next_status = time.monotonic()
    end = next_status + 30.0
    while time.monotonic() < end:
        now = time.monotonic()
        if now >= next_status:
            bus.send(codec.encode("ControllerStatus", {"LifecycleState": 2}))
            next_status += 0.01
        msg = bus.recv(timeout=max(0.0, next_status - now))
        decoded = codec.decode(msg) if msg is not None else None
        if decoded is not None and decoded[0] == "EncoderPosition":
            bus.send(codec.encode("ValveCommand", {"SpoolCommand": 1.0, "Enable": 1,
                                                   "EncoderCounterEcho": int(decoded[1]["Counter"])}))
""")


@pytest.mark.netns
@pytest.mark.skipif(not (shutil.which("unshare") and shutil.which("ip")), reason="needs unshare and ip")
def test_cross_process_lockstep_over_udp_multicast_in_a_netns(tmp_path):
    from hil.transport.netns import SETUP

    fake = tmp_path / "fake_controller.py"
    fake.write_text(FAKE_CONTROLLER)
    emulator = shutil.which("plant-emulator") or f"{sys.executable} -m plant_emulator.cli"
    script = (f"{SETUP} || exit 125; {sys.executable} {fake} {DBC} & F=$!; "
              f"{emulator} --config {DEFAULT_EMULATOR_CONFIG} --lockstep --duration 0.5 --json; rc=$?; "
              f"kill $F; wait $F; exit $rc")
    flags = "-n" if os.geteuid() == 0 else "-rn"
    proc = subprocess.run(["unshare", flags, "sh", "-c", script], capture_output=True, text=True, timeout=90,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    if proc.returncode == 125 or "unshare failed" in proc.stderr:
        pytest.skip(f"no private network namespace here: {proc.stderr.strip()[-200:]}")
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stdout
    summary = json.loads(lines[0])
    assert summary["role"] == "emulator" and summary["mode"] == "lockstep"
    assert summary["steps"] == 500 and summary["sim_time_s"] == 0.5
    assert summary["frames"]["sent"]["EncoderPosition"] >= 501
    assert summary["frames"]["received"]["ValveCommand"] >= 500
    assert summary["frames"]["received"]["ControllerStatus"] >= 1
    assert summary["e2e_latency_us"]["n"] == 500 and summary["final_state"]["x_m"] > 0.0
