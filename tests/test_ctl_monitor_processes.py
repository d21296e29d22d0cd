"""`hil ctl` and `hil monitor` against the real processes: plant-emulator and hil run over udp_multicast.

Lock-step (deterministic, no real-time flakes) inside a private network
namespace; the control socket lives in tmp_path.  A listen-only daemon is
checked by another process counting what reaches the bus.
"""
from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from hil.cli.ctl_cmd import request
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.trace.reader import TraceStream, read_trace
from hil.trace.replay import run_core
from hil.trace.settings import replay_settings
from tests.procs import hil, require_private_netns, start

pytestmark = pytest.mark.netns


@pytest.fixture(autouse=True)
def _netns():
    require_private_netns()


def _config(tmp_path: Path, **daemon: object) -> Path:
    """The shipped daemon config with ``daemon`` keys changed, written to tmp_path (DBC path made absolute)."""
    data = yaml.safe_load(DEFAULT_DAEMON_CONFIG.read_text())
    data["dbc"] = str((DEFAULT_DAEMON_CONFIG.parent / data["dbc"]).resolve())
    data["daemon"].update(daemon)
    path = tmp_path / "daemon.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _wait_for(path: Path, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None:
            pytest.fail(f"the daemon exited {proc.returncode} before creating {path}:\n{proc.stderr.read()[-3000:]}")
        if time.monotonic() > end:
            pytest.fail(f"no control socket at {path} within {timeout_s:g} s")
        time.sleep(0.05)


class Pair:
    """plant-emulator and hil run, started in lock-step; stopped daemon first (its last frames reach the emulator)."""

    def __init__(self, tmp_path: Path, config: Path, *daemon_args: str, emulator_args: tuple[str, ...] = ("--lockstep",)):
        self.sock = tmp_path / "ctl.sock"
        self.dae_json, self.emu_json = tmp_path / "daemon.json", tmp_path / "emulator.json"
        self.emu = start("plant_emulator.cli", *emulator_args, "--summary", str(self.emu_json))
        self.dae = start("hil.cli.main", "run", "--config", str(config), "--control-socket", str(self.sock),
                         "--summary", str(self.dae_json), *daemon_args)
        _wait_for(self.sock, self.dae)

    def ctl(self, *args: str) -> tuple[int, dict, str]:
        """`hil ctl --json ARGS`: exit status, the reply, stderr."""
        proc = hil("ctl", "--socket", str(self.sock), "--json", *args, timeout=60)
        return proc.returncode, json.loads(proc.stdout) if proc.stdout.strip() else {}, proc.stderr

    def ask(self, command: str, **arguments: object) -> dict:
        """The same request through hil ctl's client function, in this process (quicker than a process)."""
        return request(str(self.sock), command, timeout_s=30.0, **arguments)

    def status_until(self, ok, timeout_s: float = 30.0) -> dict:
        end = time.monotonic() + timeout_s
        while True:
            status = self.ask("status")
            if ok(status):
                return status
            if time.monotonic() > end:
                pytest.fail(f"status never got there: {status}")
            time.sleep(0.1)

    def stop(self) -> tuple[int, int]:
        self.dae.send_signal(signal.SIGTERM)
        dae = self.dae.wait(30)
        time.sleep(0.3)
        self.emu.send_signal(signal.SIGTERM)
        return dae, self.emu.wait(30)

    def kill(self) -> None:
        for p in (self.dae, self.emu):
            if p.poll() is None:
                p.kill()
                p.wait(10)


def test_operator_session_over_the_socket(tmp_path):
    pair = Pair(tmp_path, _config(tmp_path, auto_start=False), "--lockstep")
    try:
        assert stat.S_IMODE(os.stat(pair.sock).st_mode) == 0o660
        code, reply, err = pair.ctl("start")
        assert code == 1 and reply["state"] == "inactive"
        assert reply["reason"] == "not armed: run `hil ctl arm` first" and "not armed" in err
        pair.status_until(lambda s: s["sensors"]["fresh"])
        code, reply, _ = pair.ctl("arm")
        assert code == 0 and reply["armed"] and reply["state"] == "inactive"
        reply = pair.ask("start")
        assert reply["ok"] and reply["state"] == "active", reply
        tracking = pair.status_until(lambda s: s["reference_mm"] is not None and s["counts"]["sent"]["ValveCommand"] > 0
                                     and abs(s["reference_mm"] - s["position_mm"]) < 1.0 and s["enabled"])
        assert tracking["state"] == "active" and abs(tracking["error_mm"]) < 1.0
        reply = pair.ask("stop")
        assert reply["ok"] and "stopping" in reply["message"]
        rest = pair.status_until(lambda s: s["state"] == "inactive")
        assert rest["armed"] is False and rest["enabled"] is False and rest["command_V"] == 0.0
        first = rest["position_mm"]
        time.sleep(0.5)
        assert abs(pair.ask("status")["position_mm"] - first) < 0.5  # at rest, valve off: it stays
        # estop from active: latched fault, zero command; start refused naming the fault; reset
        assert pair.ask("arm")["ok"] and pair.ask("start")["state"] == "active"
        code, reply, _ = pair.ctl("estop")
        assert code == 0 and reply["state"] == "fault" and reply["fault"] == "operator_estop"
        status = pair.ask("status")
        assert status["enabled"] is False and status["command_V"] == 0.0
        assert status["fault_reason"] == "operator emergency stop (hil ctl estop)"
        code, reply, err = pair.ctl("start")
        assert code == 1 and "in fault operator_estop" in reply["reason"] and "hil ctl reset" in err
        assert not pair.ask("arm")["ok"]
        reply = pair.ask("reset")
        assert reply["ok"] and reply["state"] == "inactive" and not reply["armed"]
        code, reply, _ = pair.ctl("reset")
        assert code == 1 and reply["reason"] == "not in fault (inactive): nothing to reset"
        readable = hil("ctl", "--socket", str(pair.sock), "status", timeout=60)
        assert readable.returncode == 0 and readable.stdout.startswith("state inactive\nsensors fresh")
        assert pair.stop() == (0, 0)  # reset: not ended in a fault
    finally:
        pair.kill()
    assert not pair.sock.exists()
    summary = json.loads(pair.dae_json.read_text())
    assert [f["code"] for f in summary["faults"]] == ["operator_estop"]
    emulator = json.loads(pair.emu_json.read_text())
    assert emulator["frames"]["received"]["ValveCommand"] == summary["frames"]["sent"]["ValveCommand"]


def test_no_daemon_exit_2_naming_the_path(tmp_path):
    proc = hil("ctl", "--socket", str(tmp_path / "none.sock"), "status", timeout=60)
    assert proc.returncode == 2 and f"no daemon answers at {tmp_path / 'none.sock'}" in proc.stderr


def test_a_second_daemon_on_the_same_socket_refuses_to_start(tmp_path):
    pair = Pair(tmp_path, _config(tmp_path, auto_start=False), "--lockstep")
    try:
        second = hil("run", "--config", str(tmp_path / "daemon.yaml"), "--control-socket", str(pair.sock),
                     "--lockstep", timeout=60)
        assert second.returncode == 2 and "another daemon is listening" in second.stderr
        assert pair.ask("status")["ok"]  # the first one's socket still works
        assert pair.stop() == (0, 0)
    finally:
        pair.kill()


def test_monitor_beside_a_running_pair_sees_states_and_sends_nothing(tmp_path):
    pair = Pair(tmp_path, _config(tmp_path), "--lockstep")  # auto_start: goes active by itself
    try:
        pair.status_until(lambda s: s["state"] == "active")
        mon = hil("monitor", "--duration", "2", "--json", timeout=60)
        assert mon.returncode == 0, mon.stderr
        assert pair.stop() == (0, 0)
    finally:
        pair.kill()
    lines = mon.stdout.splitlines()
    assert len(lines) == 1, mon.stdout
    snap = json.loads(lines[0])
    assert snap["controller"]["state"] == "active" and "active" in snap["states_seen"]
    assert snap["position_mm"] is not None and snap["reference_mm"] is not None and snap["pressures"]["valid"]
    assert snap["command"]["enable"] is True and snap["valve"]["disabled"] is False
    # every message decoded; a monitor starved of CPU loses frames, and says so: the frame after a gap
    # is a counter_skip reject as seen from here (the daemon and the emulator lose none, checked below)
    for name in ("EncoderPosition", "CylinderPressures", "ValveCommand", "ValveStatus", "ControllerStatus"):
        assert snap["frames"][name]["count"] > 0, (name, snap["frames"][name], snap["rejected"])
    assert set(snap["rejected"]) <= {f"{n}/{r}" for n in snap["frames"] for r in ("counter_skip", "counter_repeat")}
    timing = snap["frames"]["EncoderPosition"]
    # live, or (a monitor starved at the very end, a lock-step pair slowed by the machine) saying it is stale
    assert (timing["rate_hz"] > 0) != bool(timing["stale"]), timing
    assert 0 < timing["gap_ms"]["p50"] <= timing["gap_ms"]["p99"] <= timing["gap_ms"]["max"]
    # nothing extra on the bus: the emulator got exactly what the daemon sent, nothing rejected
    daemon, emulator = json.loads(pair.dae_json.read_text()), json.loads(pair.emu_json.read_text())
    for name in ("ValveCommand", "ControllerStatus"):
        assert emulator["frames"]["received"][name] == daemon["frames"]["sent"][name], name
    assert emulator["frames"]["rejected"] == {} and daemon["frames"]["rejected"] == {}


def test_listen_only_daemon_sends_zero_frames_counted_by_another_process(tmp_path):
    record = tmp_path / "emulator.log"
    pair = Pair(tmp_path, _config(tmp_path), "--listen-only", emulator_args=("--record", str(record)))
    try:
        status = pair.status_until(lambda s: s["counts"]["received"]["EncoderPosition"] > 500)
        assert status["listen_only"] is True and status["state"] in ("inactive", "fault")
        code, reply, _ = pair.ctl("arm")
        assert code == 1 and reply["reason"].startswith("listen-only")
        pair.stop()
    finally:
        pair.kill()
    emulator = json.loads(pair.emu_json.read_text())
    assert emulator["frames"]["sent"]["EncoderPosition"] > 500
    assert emulator["frames"]["received"] == {"ValveCommand": 0, "ControllerStatus": 0}, emulator["frames"]
    trace = read_trace(record)
    assert trace.has_direction and len(trace.frames) > 500
    assert not [f for f in trace.frames if f.is_rx], "the emulator's recorder saw frames from the daemon"
    assert not [f for f in trace.frames if f.arbitration_id in (0x100, 0x210)]  # ValveCommand, ControllerStatus
    daemon = json.loads(pair.dae_json.read_text())
    assert daemon["frames"]["sent"] == {} and daemon["suppressed"] > 0


def test_a_gain_tuned_live_ramps_in_without_a_jump_and_the_replay_follows_it(tmp_path):
    """hil ctl set on a running lock-step daemon: refused outside the config's range or for a gain it does not mark
    tunable; accepted, ramped in over controller.tuning.ramp_s, shown by get, list and status, and logged in the
    recording's sidecar at its control step, so that hil replay computes the same commands bit for bit."""
    record = tmp_path / "run.log"
    pair = Pair(tmp_path, _config(tmp_path), "--lockstep", "--duration", "20", "--record", str(record))
    try:
        code, listing, _ = pair.ctl("list")
        assert code == 0 and listing["ramp_s"] == 0.5 and listing["changes"] == []
        assert listing["parameters"]["law.k1_per_s"] == {"value": 20.0, "min": 5.0, "max": 100.0, "ramping_to": None}
        assert "law.kp_V_per_m" not in listing["parameters"]  # PID's gain, not ARDSC's
        code, reply, err = pair.ctl("set", "law.k1_per_s", "500")
        assert code == 1 and "law.k1_per_s = 500 is outside its range [5, 100]" in reply["reason"] and "refused" in err
        code, reply, _ = pair.ctl("set", "law.tau2_s", "0.02")
        assert code == 1 and "'law.tau2_s' is not tunable in this daemon (ardsc)" in reply["reason"]
        bad = pair.ask("set", name="law.k1_per_s")  # a request without its value: the socket refuses it
        assert not bad["ok"] and 'expected {"cmd": "set", "name": ..., "value": ...}' in bad["reason"]
        pair.status_until(lambda s: s["state"] == "active" and s["counts"]["sent"]["ValveCommand"] > 1000)
        code, reply, _ = pair.ctl("set", "law.k1_per_s", "50")
        assert code == 0 and "ramped over 0.5 s from 20" in reply["message"], reply
        status = pair.status_until(lambda s: s["tuning"]["gains"]["law.k1_per_s"] == 50.0)
        assert status["tuning"]["changes"] == 1 and status["auto_start"] is True  # tuning takes no control over
        code, got, _ = pair.ctl("get", "law.k1_per_s")
        assert code == 0 and (got["value"], got["ramping_to"]) == (50.0, None)
        assert pair.dae.wait(120) == 0
        pair.emu.send_signal(signal.SIGTERM)
        pair.emu.wait(30)
    finally:
        pair.kill()
    meta = json.loads(record.with_name(record.name + ".meta.json").read_text())
    (change,) = meta["tuning"]
    assert (change["name"], change["value"], change["ramp"]) == ("law.k1_per_s", 50.0, True) and change["step"] > 1000
    settings = replay_settings(record)
    followed = run_core(TraceStream(record), settings, keep=True)
    assert followed.comparison()["mismatches"] == 0 and followed.core.controller.gains.k1_per_s == 50.0
    # without the change the replay parts from the recording from that step on: the change took effect, smoothly
    untuned = run_core(TraceStream(record), replace(settings, tuning=[]), keep=True)
    assert untuned.comparison()["mismatches"] > 1000
    step, u_tuned, u_untuned = change["step"], followed.core.u_V, untuned.core.u_V
    assert u_tuned[:step] == u_untuned[:step]
    instant = run_core(TraceStream(record), replace(settings, tuning=[{**change, "ramp": False}]), keep=True).core.u_V

    def apart(u: list[float], first: int, last: int) -> float:  # how far the command is from the untuned run's
        return max(abs(a - b) for a, b in zip(u[step + first:step + last], u_untuned[step + first:step + last]))
    print(f"command apart from the untuned run over the first 5 steps: ramped {apart(u_tuned, 0, 5) * 1e3:.4f} mV, "
          f"applied at once {apart(instant, 0, 5) * 1e3:.4f} mV; over the ramp's last 50 steps: ramped "
          f"{apart(u_tuned, 450, 500) * 1e3:.3f} mV, applied at once {apart(instant, 450, 500) * 1e3:.3f} mV")
    # no jump: in the first steps the ramped change moves the command by a sliver of what the whole change at once
    # does from the same state (about 1/500 at first); by the end of the ramp it has taken effect, as the change at
    # once has by then (compared over the same steps: how much a gain moves the command depends on where the
    # reference is when the operator changed it, which the live run's timing decides)
    assert apart(u_tuned, 0, 5) <= 0.05 * apart(instant, 0, 5) + 1e-6
    assert apart(u_tuned, 450, 500) >= 0.25 * apart(instant, 450, 500)
