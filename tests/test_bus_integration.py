"""The real emulator and the real daemon as two processes over udp_multicast in a private network namespace."""
from __future__ import annotations

import json
import re
import signal
import socket
import threading
import time

import pytest

from hil.transport.bus import open_bus, resolve_profile
from hil.codec import Codec
from hil.process_config import load_daemon_config
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.tools.sim import run_offline
from tests.procs import ROOT, assert_rejections_explained, demo_json, longest_stall_ms, require_private_netns, start

pytestmark = pytest.mark.netns


@pytest.fixture(autouse=True)
def _netns():
    require_private_netns()


def _inside(band, lo, hi):
    return lo <= band["e_min_mm"] and band["e_max_mm"] <= hi


STALE_S = load_daemon_config(DEFAULT_DAEMON_CONFIG).daemon.stale_timeout_s
#: the emulated amplifier's command timeout, as the daemon config states it (a test of tests/test_emulator.py
#: holds the two profiles' pairs equal)
VALVE_TIMEOUT_S = load_daemon_config(DEFAULT_DAEMON_CONFIG).daemon.valve_command_timeout_s


def _clean(run):
    """A run that lost nothing: in lock-step, not a frame; in real time, nothing beyond what a late emulator
    skipped (it catches up and publishes the current instant, the daemon counts the samples it did not get)
    and the counter rejections that the gap explains, counted apart."""
    assert run["exit_status"] == {"daemon": 0, "emulator": 0}
    assert run["final_state"] == "finalized" and run["faults"] == []
    lost = dict(run["frames_lost"])
    missed = lost.pop("EncoderPosition")
    assert sum(lost.values()) == 0, run["frames_lost"]
    assert run["emulator"]["frames"]["rejected"] == {}
    assert run["emulator"]["stale_commands"] == 0 and run["emulator"]["resends"] == 0
    if run["lockstep"]:
        assert missed == 0 and run["frames"]["rejected"] == {}
    else:
        assert missed <= run["emulator"]["late_periods"], (missed, run["emulator"]["late_periods"])
        assert_rejections_explained(run)


def test_lockstep_paper_gains_match_offline_sim(sim_config):
    run = demo_json("--lockstep", "--controller", "ardsc", "--case", "2", "--duration", "15")
    _clean(run)
    assert _inside(run["steady"], -0.5, 0.5), run["steady"]
    sim = run_offline(*sim_config, law="ardsc", case=2, duration_s=15.0).summary()["steady"]
    # same model and law; quantised sensors, estimated velocity, a smooth start: close, not equal
    for key in ("e_min_mm", "e_max_mm"):
        assert abs(run["steady"][key] - sim[key]) < 0.05, (run["steady"], sim)
    assert abs(run["steady"]["e_rms_mm"] - sim["e_rms_mm"]) < 0.1 * sim["e_rms_mm"]


def test_lockstep_tuned_gains_within_a_tenth_of_a_millimetre():
    run = demo_json("--lockstep", "--gains", "tuned", "--duration", "15")
    _clean(run)
    assert _inside(run["steady"], -0.1, 0.1), run["steady"]


def test_lockstep_is_bit_identical_run_to_run():
    first = demo_json("--lockstep", "--duration", "6")
    again = demo_json("--lockstep", "--duration", "6")
    assert first["commands_sha256"] == again["commands_sha256"]
    assert first["steady"] == again["steady"] and first["theta_hat_final"] == again["theta_hat_final"]
    other = demo_json("--lockstep", "--duration", "6", "--controller", "rc")
    assert other["commands_sha256"] != first["commands_sha256"]


#: the rig profile's bound on the daemon not being scheduled (a rig would latch scheduling_stall beyond it), ms
RIG_STALL_MS = load_daemon_config(ROOT / "config" / "rig_example" / "daemon.yaml").daemon.stall_timeout_s * 1e3


def test_real_time_paper_gains():
    run = demo_json("--duration", "15")
    _clean(run)
    if not _inside(run["steady"], -0.5, 0.5):
        # the band is what the loop holds while it runs; on a machine that stalled a process longer than a
        # rig tolerates (where the rig profile would have faulted) the excursion is the machine's, counted in
        # the summary, and only then excused (docs/reliability.md; the success rate: python -m hil.tools.bench.realtime)
        stalled = longest_stall_ms(run)
        print(f"steady band {run['steady']} after a stall of {stalled:.1f} ms")
        assert stalled > RIG_STALL_MS, (run["steady"], run["stalls"], run["emulator"].get("stalls"))
    # every period stepped: a command sent, or superseded in a stall, or a sample the emulator skipped
    assert run["latency_us"]["n"] + run["superseded_commands"] + run["missed_samples"] >= 15_000


#: Linux's SO_RCVBUFFORCE (asm-generic/socket.h); Python's socket module does not name it
SO_RCVBUFFORCE = 33


class Listener:
    """A passive node on the bus: every frame with its kernel arrival time (wall clock, s), decoded."""

    def __init__(self) -> None:
        # an observer, not a receiver: a frame after counter values it did not see (a sender's stall) is still
        # what was on the bus, only a repeat is not (the codec's largest counter step: modulus - 1)
        self.codec = Codec(DEFAULT_DAEMON_CONFIG.parent.parent / "dbc" / "vccs.dbc", max_counter_delta=15)
        self.bus = open_bus(resolve_profile("udp_multicast", "test"),
                            [(self.codec.frame_id(n), False) for n in self.codec.names])
        # an instrument must not drop what it measures: a socket buffer for seconds of the bus's ~3 kHz of
        # datagrams, so a loaded machine that holds this thread off for a while loses none (the default ~60 ms
        # did: a lost tail of commands made the valve's timeout look 4x late)
        sock = self.bus._sock
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 16 << 20)  # root: beyond net.core.rmem_max
        except OSError:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
        self.frames: list[tuple[float, str, dict]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                decoded = self.codec.decode(msg)
                if decoded is not None:  # the kernel's receive time: this thread's own lateness left out
                    self.frames.append((msg.timestamp, *decoded))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.bus.shutdown()

    def of(self, name: str) -> list[tuple[float, dict]]:
        return [(t, sig) for t, n, sig in list(self.frames) if n == name]


def _wait_active(listener: Listener, timeout_s: float = 20.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if any(sig["LifecycleState"] == 2 for _, sig in listener.of("ControllerStatus")):
            return
        time.sleep(0.05)
    pytest.fail("the daemon did not go active")


def _kill_then_stop(listener, *, killed, survivor, after_s: float) -> int:
    """Once the loop is active: after_s later SIGKILL ``killed``, 0.3 s on SIGTERM ``survivor``; its exit status."""
    try:
        _wait_active(listener)
        time.sleep(after_s)
        killed.send_signal(signal.SIGKILL)
        killed.wait(5)
        time.sleep(0.3)
        survivor.send_signal(signal.SIGTERM)
        return survivor.wait(10)
    finally:
        for p in (killed, survivor):
            if p.poll() is None:
                p.kill()
        listener.close()


def test_emulator_killed_daemon_faults_within_stale_timeout_and_commands_zero(tmp_path):
    listener = Listener()
    emu = start("plant_emulator.cli", "--config", "config/emulator.yaml")
    dae = start("hil.cli.main", "run", "--summary", str(tmp_path / "daemon.json"))
    assert _kill_then_stop(listener, killed=emu, survivor=dae, after_s=0.5) == 1  # ended in a latched fault
    summary = json.loads((tmp_path / "daemon.json").read_text())
    # The emulator sends CylinderPressures, then EncoderPosition, each period: both go silent within
    # microseconds, and which watchdog fires first depends on where the SIGKILL and the daemon's tick land.
    silent_first = {"stale_encoder": "EncoderPosition", "stale_pressure": "CylinderPressures"}
    codes = [f["code"] for f in summary["faults"]]
    assert len(codes) == 1 and codes[0] in silent_first, summary["faults"]
    assert f"limit {STALE_S * 1e3:g} ms, daemon.stale_timeout_s" in summary["faults"][0]["reason"]
    # in the daemon's own clock the watchdog fired within one 1 ms tick of the stale timeout, or as late as the
    # daemon's own longest stall (it counts them) held the tick off
    age_ms = float(re.search(r"for ([0-9.]+) ms", summary["faults"][0]["reason"]).group(1))
    stalled_ms = summary["stalls"]["longest_ms"] or 0.0
    assert STALE_S * 1e3 < age_ms <= STALE_S * 1e3 + 1.0 + stalled_ms + 1.0, (age_ms, stalled_ms)
    # and on the bus every command after the last sample is zero and disabled from the first zero on; the wall
    # figure is reported (a machine shared with the TCG VM holds processes off longer than any of them counts)
    last_sample = listener.of(silent_first[codes[0]])[-1][0]
    after = [(t, sig) for t, sig in listener.of("ValveCommand") if t > last_sample]
    assert after, "no command after the emulator died"
    first_zero = next(t for t, sig in after if sig["SpoolCommand"] == 0 and sig["Enable"] == 0)
    assert all(sig["SpoolCommand"] == 0 and sig["Enable"] == 0 for t, sig in after if t >= first_zero)
    print(f"zero command {1e3 * (first_zero - last_sample):.1f} ms (wall) after the last sample; fault at "
          f"{age_ms} ms in the daemon's clock, its longest stall {stalled_ms} ms")
    assert "Traceback" not in dae.stderr.read()


def test_daemon_killed_emulator_spool_to_zero_within_command_timeout(tmp_path):
    listener = Listener()
    emu = start("plant_emulator.cli", "--config", "config/emulator.yaml", "--summary", str(tmp_path / "emu.json"))
    dae = start("hil.cli.main", "run")
    assert _kill_then_stop(listener, killed=dae, survivor=emu, after_s=1.0) == 0
    emulator = json.loads((tmp_path / "emu.json").read_text())
    # in the amplifier's own clock the watchdog strikes within a sub-step of the timeout: exact, whatever the load
    assert emulator["valve_timeouts"] >= 1
    age_ms = emulator["last_valve_timeout"]["after_command_ms"]
    assert VALVE_TIMEOUT_S * 1e3 < age_ms <= VALVE_TIMEOUT_S * 1e3 + 1.0, emulator["last_valve_timeout"]
    # and an observer on the bus sees the spool at zero with CommandTimeout set after the daemon's last command;
    # in wall time that is the timeout + one 10 ms status period + whatever the machine held the emulator off
    # (reported, not asserted: CI once saw 156 ms on a machine shared with the TCG VM, stalls measured 6 ms)
    last_command = listener.of("ValveCommand")[-1][0]
    status_after = [(t, sig) for t, sig in listener.of("ValveStatus") if t > last_command]
    timed_out = next((t for t, sig in status_after if sig["CommandTimeout"] and sig["SpoolFeedback"] == 0), None)
    assert timed_out is not None, (status_after[-3:], listener.codec.rejected_counts())
    print(f"spool zero {1e3 * (timed_out - last_command):.1f} ms (wall) after the last command, "
          f"emulator stalls {emulator['stalls']}, observer rejected {listener.codec.rejected_counts()}")


@pytest.mark.parametrize("module, args", [
    ("hil.cli.main", ["run", "--config"]),
    ("plant_emulator.cli", ["--config"]),
])
def test_bad_config_refuses_to_start(tmp_path, module, args):
    bad = tmp_path / "bad.yaml"
    bad.write_text("lockstep: maybe\n")
    proc = start(module, *args, str(bad))
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 2
    assert f"{bad}: " in err and "refusing to start" in err and "Traceback" not in err


def test_garbage_datagrams_on_the_group_are_counted_and_change_nothing():
    """Anyone on an IP multicast group can send bytes that are no CAN frame: both processes count and drop
    them (frames.rejected "unknown/malformed"), no fault, and the lock-step commands are those of a clean run."""
    import socket

    clean = demo_json("--lockstep", "--duration", "3")
    stop = threading.Event()
    sent = []

    def spray() -> None:
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        try:
            while not stop.is_set():
                raw.sendto(b"\x8b\xa9timestamp not a frame", ("239.74.163.2", 43113))
                sent.append(1)
                time.sleep(0.005)
        finally:
            raw.close()

    thread = threading.Thread(target=spray, daemon=True)
    thread.start()
    try:
        run = demo_json("--lockstep", "--duration", "3")
    finally:
        stop.set()
        thread.join(2)
    assert run["exit_status"] == {"daemon": 0, "emulator": 0} and run["faults"] == []
    assert run["frames"]["rejected"].get("unknown/malformed", 0) > 0, run["frames"]["rejected"]
    assert run["emulator"]["frames"]["rejected"].get("unknown/malformed", 0) > 0, run["emulator"]["frames"]
    assert {k for k in run["frames"]["rejected"]} == {"unknown/malformed"}
    assert run["commands_sha256"] == clean["commands_sha256"] and run["steady"] == clean["steady"]
    assert sent
