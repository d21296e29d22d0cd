"""Traces: record every run, replay recorded CAN traces as regression tests, report them as pictures.

Golden traces in tests/data/ were recorded by the project itself (see
tests/data/README.md); every one must replay bit-exactly through a fresh
daemon core.  The process tests (udp_multicast) need a private network
namespace: run them through scripts/test.
"""
from __future__ import annotations

import copy
import json
import re
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import can
import pytest
import yaml

from hil.transport.bus import open_bus
from hil.cli.main import main
from hil.cli.replay_cmd import mismatch_text
from hil.codec import Codec
from hil.schema import load_yaml
from hil.control import make_controller
from hil.daemon.core import DaemonCore
from hil.daemon.runner import BusRunner
from hil.trace.reader import FORMATS, TraceStream, meta_path, read_meta, read_trace
from hil.trace.recorder import TraceRecorder
from hil.trace.replay import run_core
from hil.trace.settings import replay_settings
from hil.trace.play import live_match, play_to_bus, recorded_commands
from hil.trace.compare import compare, result
from tests.procs import ROOT, hil, require_private_netns

DATA = ROOT / "tests" / "data"
LAWS, CASES, GOLDEN_SUFFIXES = ("pid", "rc", "ardsc"), (1, 2), (".log", ".blf")
GOLDEN = sorted(p for p in DATA.iterdir() if p.suffix in GOLDEN_SUFFIXES)
REFERENCE = DATA / "lockstep_ardsc_case2.blf"
COMMANDS = 2520   # 2.5 s lock-step: 19 inactive + 2501 active control steps (t = 0 ... 2.5 s)

def replay_file(path: Path, **overrides) -> dict:
    return result(run_core(read_trace(path), replay_settings(path, **overrides)))


def run_main(capsys, *argv: str) -> tuple[int, str, str]:
    status = main(list(argv))
    out, err = capsys.readouterr()
    assert "Traceback" not in err, err
    return status, out, err


def write_trace(path: Path, frames: list[can.Message]) -> None:
    """Frames to a file as recorded: TraceRecorder.rx keeps each frame's timestamp and direction."""
    rec = TraceRecorder(path)
    for m in frames:
        rec.rx(m)
    rec.close()


def copy_meta(src: Path, dst: Path) -> None:
    meta = read_meta(src)
    meta["config_relative"] = os.path.relpath(ROOT / "config" / "daemon.yaml", dst.parent)
    meta_path(dst).write_text(json.dumps(meta))


# --------------------------------------------------------------- formats

def odd_frames(t: float) -> list[can.Message]:
    """One of each kind the daemon refuses: unknown ID, error, remote, CAN FD, extended ID."""
    return [
        can.Message(timestamp=t, arbitration_id=0x7AB, is_extended_id=False, data=bytes(8)),
        can.Message(timestamp=t, is_error_frame=True, arbitration_id=0, is_extended_id=False, dlc=0),
        can.Message(timestamp=t, arbitration_id=0x110, is_extended_id=False, is_remote_frame=True, dlc=8),
        can.Message(timestamp=t, arbitration_id=0x123, is_extended_id=False, is_fd=True, bitrate_switch=True,
                    data=bytes(range(12))),
        can.Message(timestamp=t, arbitration_id=0x110, is_extended_id=True, data=bytes(8)),
    ]


# what each writer of python-can keeps: error frames, remote frames, CAN FD frames ("fd": as FD, "classic":
# the frame without its FD flag, "dropped"), direction
KEEPS = {".log": (1, 1, "fd", 1), ".asc": (1, 1, "fd", 1), ".blf": (1, 1, "fd", 1), ".csv": (1, 1, "classic", 0),
         ".trc": (0, 0, "dropped", 1), ".db": (1, 1, "classic", 0), ".mf4": (1, 1, "fd", 1)}


def test_python_can_has_the_claimed_formats():
    from can.io.logger import MESSAGE_WRITERS
    from can.io.player import MESSAGE_READERS
    for suffix in FORMATS:
        assert suffix in MESSAGE_READERS and suffix in MESSAGE_WRITERS, suffix


# .mf4 needs asammdf (the test extra installs it; tests/test_mf4.py checks the message a user without it gets)
@pytest.mark.parametrize("suffix", FORMATS)
def test_round_trip_of_every_format(tmp_path, suffix):
    path = tmp_path / f"t{suffix}"
    frames = [can.Message(timestamp=100.0 + 0.001 * i, arbitration_id=0x110, is_extended_id=False,
                          data=bytes([i] * 8), is_rx=i % 2 == 0) for i in range(10)] + odd_frames(100.02)
    write_trace(path, frames)
    trace = read_trace(path)
    err, rtr, fd, direction = KEEPS[suffix]
    assert len(trace.frames) == 10 + 2 + err + rtr + (fd != "dropped")
    assert [bytes(m.data) for m in trace.frames[:10]] == [bytes([i] * 8) for i in range(10)]
    assert trace.has_direction == bool(direction)
    if direction:
        assert [m.is_rx for m in trace.frames[:10]] == [i % 2 == 0 for i in range(10)]
    assert sum(m.is_error_frame for m in trace.frames) == err
    assert sum(m.is_remote_frame for m in trace.frames) == rtr
    assert sum(m.is_fd for m in trace.frames) == (fd == "fd")
    assert any(m.is_extended_id and m.arbitration_id == 0x110 for m in trace.frames)
    assert not trace.fatal_problems


# ---------------------------------------------------------------- golden

def test_golden_set_is_complete_and_small():
    for law in LAWS:
        for case in CASES:
            for suffix in GOLDEN_SUFFIXES:
                path = DATA / f"lockstep_{law}_case{case}{suffix}"
                assert path.is_file(), f"missing golden trace {path.name}: see tests/data/README.md"
                assert path.stat().st_size < 1_000_000, path
                meta = read_meta(path)
                assert (meta["controller"], meta["lockstep"], meta["duration_s"]) == (law, True, 2.5)


@pytest.mark.parametrize("path", GOLDEN, ids=[p.name for p in GOLDEN])
def test_golden_trace_replays_bit_exact(path):
    out = replay_file(path)
    assert out["commands_compared"] == COMMANDS
    assert out["mismatches"] == 0, (f"{path.name}: {out['first_mismatch']} (if the change is intended, "
                                    f"re-record the golden traces: tests/data/README.md)")
    assert out["recorded_run"] == {"commands_sha256_equal": True, "metrics_equal": True}
    assert out["view"] == "daemon" and out["read_problems"] == [] and out["final_state"] == "finalized"


def test_golden_formats_carry_the_same_commands():
    for law in LAWS:
        for case in CASES:
            sha = {read_meta(DATA / f"lockstep_{law}_case{case}{s}")["result"]["commands_sha256"]
                   for s in GOLDEN_SUFFIXES}
            assert len(sha) == 1, (law, case)


def changed_gain_config(tmp_path: Path, gain: str, factor: float) -> Path:
    raw = yaml.safe_load((ROOT / "config" / "daemon.yaml").read_text())
    raw["dbc"] = str((ROOT / "dbc" / "vccs.dbc").resolve())
    sets = raw["controller"]["gain_sets"]["paper"]
    sets["ardsc"] = copy.deepcopy(sets["ardsc"])   # rc and ardsc share one YAML anchor
    sets["ardsc"][gain] *= factor
    path = tmp_path / "changed.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def test_a_changed_gain_is_caught_at_the_first_active_command(tmp_path, capsys):
    """k3 doubled: the first command after activation differs, every one before it is equal.

    The core answers the first activate_after_frames - 1 encoder samples inactive (zero, disabled: no
    gain involved); on sample number activate_after_frames it activates and runs the law at t = 0 in
    the same step, so command index activate_after_frames - 1 is the first one a gain can change.
    k3 shows there at once: it multiplies s3 (pressure force minus the filtered virtual control),
    which is not zero at activation; k1 and k2 act through s1, s2, which start at ~0 (reference from
    the measured position, at rest), so their changes show some steps later.
    """
    config = changed_gain_config(tmp_path, "k3_m_per_s_sqrtPa", 2.0)
    trace = read_trace(REFERENCE)
    settings = replay_settings(REFERENCE, config=config)
    first_active = settings.cfg.daemon.activate_after_frames - 1
    replayed = run_core(trace, settings)
    out = compare(replayed)
    m = out["first_mismatch"]
    assert out["mismatches"] > 0 and m["command_index"] == first_active == 19
    cmd_id = Codec(settings.cfg.dbc_path).frame_id("ValveCommand")
    commands = [i for i, f in enumerate(trace.frames) if not f.is_rx and f.arbitration_id == cmd_id]
    encoders = [i for i, f in enumerate(trace.frames) if f.is_rx and f.arbitration_id == 0x110]
    assert m["frame_index"] == commands[first_active] and m["position"] == f"frame {commands[first_active]}"
    assert m["trigger_frame_index"] == encoders[first_active]
    assert m["t_control_s"] == 0.0 and m["expected"]["Enable"] == m["computed"]["Enable"] == 1
    assert m["expected"]["SpoolCommand"] != m["computed"]["SpoolCommand"]
    # the same commands within a tolerance wide enough for any difference: accepted
    assert compare(replayed, tolerance_V=20.0)["mismatches"] == 0
    status, stdout, _ = run_main(capsys, "replay", str(REFERENCE), "--config", str(config), "--json")
    cli = json.loads(stdout)
    assert status == 1 and cli["first_mismatch"]["command_index"] == 19 and cli["exit_status"] == 1


def test_replay_cli_json_and_text(capsys):
    status, stdout, _ = run_main(capsys, "replay", str(DATA / "lockstep_pid_case1.log"), "--json")
    out = json.loads(stdout)
    assert status == 0
    assert out["frames"]["EncoderPosition"] == out["frames"]["ValveCommand"] == COMMANDS
    assert out["frames"]["unknown"] == 0 and out["rejected"] == {}
    assert (out["commands_compared"], out["mismatches"], out["first_mismatch"]) == (COMMANDS, 0, None)
    assert set(out["steady"]) == set(out["total"]) == {"e_min_mm", "e_max_mm", "e_rms_mm"}
    status, stdout, _ = run_main(capsys, "replay", str(DATA / "lockstep_pid_case1.log"), "--gains", "tuned")
    assert status == 1 and "first divergence at command" in stdout
    assert re.search(r"recorded: Counter \d+, SpoolCommand \S+, Enable 1, EncoderCounterEcho \d+ \(data ", stdout)


def test_mismatch_text_names_the_signals_of_any_dbc():
    """A rig map's command frame has other signal names than vccs.dbc's: the text names what the frame has."""
    m = {"command_index": 4, "reason": "payload differs", "frame_index": 17, "position": "line 18", "time_s": 0.004,
         "expected": {"SpoolDemand": 12.5, "AmpEnable": 1, "CMD_ECHO": 3, "data": "00"},
         "computed": {"SpoolDemand": -2.25, "AmpEnable": 0, "CMD_ECHO": 3, "data": "01"}}
    text = mismatch_text(m)
    assert "recorded: SpoolDemand 12.5, AmpEnable 1, CMD_ECHO 3 (data 00)" in text
    assert "replayed core: SpoolDemand -2.25, AmpEnable 0, CMD_ECHO 3 (data 01)" in text


def test_report_says_why_a_map_without_an_echo_has_no_latency():
    from hil.daemon.build import build_daemon
    from hil.process_config import load_daemon_config
    from hil.trace.report_data import ReportSeries
    series = ReportSeries()
    series.begin(build_daemon(load_daemon_config(ROOT / "config" / "rig_minimal" / "daemon.yaml")))
    assert series.latency_unmeasurable == \
        "the signal map has no command.encoder_counter_echo:\nno command names the frame it answers"
    series.begin(build_daemon(load_daemon_config(ROOT / "config" / "daemon.yaml")))
    assert series.latency_unmeasurable is None


def test_report_draws_the_picture(tmp_path, capsys):
    png = tmp_path / "report.png"
    status, stdout, _ = run_main(capsys, "report", str(REFERENCE), "--plot", str(png), "--json", "--gains", "tuned")
    out = json.loads(stdout)
    assert status == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 50_000
    assert out["mismatches"] > 0 and out["lifecycle"] == ["inactive", "active", "finalized"]
    assert out["loop_period_ms"]["n"] == COMMANDS - 1 and out["latency_us"]["n"] == COMMANDS


# ------------------------------------------------------------ robustness

@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv", ".trc", ".db"])
def test_odd_frames_and_timestamps_are_counted(tmp_path, suffix):
    src = DATA / "lockstep_rc_case2.log"
    frames = read_trace(src).frames
    rx = [i for i, m in enumerate(frames) if m.is_rx]
    a, b, c = rx[1000], rx[1500], rx[2000]
    frames[b].timestamp = frames[rx[1499]].timestamp            # duplicated
    frames[c].timestamp = frames[rx[1999]].timestamp - 0.001    # backwards
    frames[a + 1:a + 1] = odd_frames(frames[a].timestamp)
    path = tmp_path / f"odd{suffix}"
    write_trace(path, frames)
    copy_meta(src, path)
    out = replay_file(path)
    err, rtr, fd, _direction = KEEPS[suffix]
    assert out["mismatches"] == 0 and out["commands_compared"] == COMMANDS, out["first_mismatch"]
    assert out["view"] == ("daemon" if _direction else "ids")
    # the live receive filters pass the daemon's IDs (a remote frame on one too) and error frames: the codec
    # sees those; the unknown ID, the FD frame on an unknown ID and the extended 0x110 never reach the core
    assert out["rejected"] == {k: n for k, n in (("error_frame", err), ("remote_frame", rtr)) if n}, out["rejected"]
    assert out["filtered"] == 1 + (fd != "dropped") + 1
    # unknown: the unknown ID, the error frame, the FD frame (an unknown ID too) and the extended 0x110
    assert out["frame_kinds"]["extended"] == 1 and out["frames"]["unknown"] == 1 + err + (fd != "dropped") + 1
    ts = out["timestamps"]["received"]
    assert ts["duplicated"] >= 1 and ts["backwards"] == 1


def _still_cylinder(n: int, period_s: float = 0.001) -> list[can.Message]:
    """A real-time recording of the sensors alone (no direction: the ids view): a cylinder at rest, 1 kHz."""
    codec, frames = Codec(ROOT / "dbc" / "vccs.dbc"), []
    for k in range(n):
        for name, values in (("CylinderPressures", {"P1": 29.593, "P2": 60.407, "P1Valid": 1, "P2Valid": 1}),
                             ("EncoderPosition", {"Position": 0.0, "PositionValid": 1, "Referenced": 1})):
            msg = codec.encode(name, values)
            msg.timestamp, msg.is_rx = 1000.0 + k * period_s, True
            frames.append(msg)
    return frames


def _replay_frames(tmp_path: Path, frames: list[can.Message]) -> dict:
    path = tmp_path / "rt.log"
    write_trace(path, frames)
    return replay_file(path, lockstep=False, duration_s=None)


def test_a_foreign_frame_the_live_filters_drop_does_not_reach_the_core(tmp_path):
    """A frame on an ID the daemon does not receive, stamped beyond the stale timeout ahead of the sensors:
    the replayed core latched stale_encoder on it, though the live daemon's receive filters never pass it."""
    stale_s = read_config_stale_s()
    frames = _still_cylinder(500)
    ahead = can.Message(timestamp=frames[500].timestamp + stale_s + 0.010, arbitration_id=0x7AB,
                        is_extended_id=False, data=bytes(8))
    out = _replay_frames(tmp_path, frames[:501] + [ahead] + frames[501:])
    assert out["view"] == "ids" and out["frames_received"]["EncoderPosition"] == 500
    assert out["faults"] == [] and out["filtered"] == 1 and out["rejected"] == {}, out["faults"]
    assert out["gaps"] == {"count": 0, "skipped_s": 0.0}


def test_gaps_in_a_recording_are_jumped_not_computed_period_by_period(tmp_path):
    """30 one-hour gaps in an 11 KB trace made replay compute 5 million commands (1.22 GB, 22 s): now the
    watchdog runs the stale timeout and two ticks into each gap (the live daemon's fault is latched there
    too) and jumps to the next frame."""
    frames = _still_cylinder(300)
    for m in frames:  # an hour of silence after every 20 instants
        m.timestamp += 3600.0 * (round((m.timestamp - 1000.0) * 1000) // 20)
    t0 = time.monotonic()
    out = _replay_frames(tmp_path, frames)
    assert out["gaps"]["count"] == 14 and out["gaps"]["skipped_s"] > 14 * 3599, out["gaps"]
    assert [f["code"] for f in out["faults"]] == ["stale_encoder"]  # at the first gap, latched
    assert out["commands_computed"] < 2 * len(frames) and time.monotonic() - t0 < 30


def read_config_stale_s() -> float:
    return load_yaml(ROOT / "config" / "daemon.yaml")["daemon"]["stale_timeout_s"]


def _text_trace(tmp_path: Path, suffix: str, n: int = 400) -> tuple[Path, list[str]]:
    frames = read_trace(DATA / "lockstep_ardsc_case1.log").frames[:n]
    path = tmp_path / f"cut{suffix}"
    write_trace(path, frames)
    return path, path.read_text().splitlines(keepends=True)


def _frame_line(lines: list[str], after: int) -> int:
    """0-based index of a frame line (a line with the encoder's ID) at or after ``after``."""
    return next(i for i in range(after, len(lines)) if "110" in lines[i] and not lines[i].startswith(";"))


@pytest.mark.parametrize("suffix", [".log", ".asc", ".csv", ".trc"])
@pytest.mark.parametrize("damage", ["garbage line", "bad hex", "cut last line"])
def test_damaged_text_trace(tmp_path, capsys, suffix, damage):
    path, lines = _text_trace(tmp_path, suffix)
    i = _frame_line(lines, len(lines) // 2)
    if damage == "garbage line":
        lines[i] = "this is !! not a frame\n"
    elif damage == "bad hex":
        lines[i] = lines[i].replace("0", "Z", 3) if suffix != ".csv" else lines[i].replace(",", ",Z", 1)
    else:
        lines = lines[:i] + [lines[i][: len(lines[i]) // 2]]
    path.write_text("".join(lines))
    status, stdout, err = run_main(capsys, "replay", str(path), "--json", "--no-meta", "--lockstep")
    out = json.loads(stdout)
    assert status == 2 and out["exit_status"] == 2
    problems = out["read_problems"]
    assert problems and problems[0]["position"] == f"line {i + 1}", problems
    assert problems[0]["kind"] == ("truncated" if damage == "cut last line" else "garbled")
    assert f"{path}: line {i + 1}" in err


# candump -L error frames (linux/can/error.h: CAN_ERR_FLAG | class, 8 hex digits, no direction), placed after
# these 0-based lines of the golden trace; the classes 0x100 and 0x110 are the IDs of ValveCommand and EncoderPosition
CANDUMP_ERRORS = {
    10: ("20000080", "0000000000000000"),    # bus error: the one class python-can reads as an error frame
    1000: ("20000100", "0000000000000000"),  # controller restarted
    1001: ("20000110", "0004000000000000"),  # ACK | transceiver
    5000: ("20000004", "0010000000000000"),  # controller problem: error passive
}


@pytest.mark.parametrize("direction", [True, False], ids=["T-R", "candump-without-direction"])
def test_candump_error_frames_are_counted_as_error_frames(tmp_path, capsys, direction):
    """python-can 4.6 read 20000100# and 20000110# as extended data frames of 0x100 and 0x110 (counted as
    ValveCommand / EncoderPosition with the wrong ID type) and 20000080# without its class and data."""
    src = DATA / "lockstep_rc_case2.log"
    lines = src.read_text().splitlines()
    if not direction:
        lines = [line[:-2] for line in lines]    # candump -L as can-utils writes it: no T/R
    for i in sorted(CANDUMP_ERRORS, reverse=True):
        can_id, data = CANDUMP_ERRORS[i]
        lines.insert(i + 1, f"{lines[i].split()[0]} vcan0 {can_id}#{data}")
    path = tmp_path / "errors.log"
    path.write_text("\n".join(lines) + "\n")
    copy_meta(src, path)
    trace = read_trace(path)
    assert trace.problems == []
    errors = [(m.arbitration_id, m.data.hex().upper(), m.is_rx, m.is_extended_id)
              for m in trace.frames if m.is_error_frame]
    assert errors == [(int(i, 16) & 0x1FFFFFFF, d, True, False) for i, d in CANDUMP_ERRORS.values()]
    assert not any(m.is_extended_id for m in trace.frames)
    n = len(CANDUMP_ERRORS)
    for command in ("replay", "report"):
        extra = ("--plot", str(tmp_path / "r.png")) if command == "report" else ()
        status, stdout, err = run_main(capsys, command, str(path), "--json", *extra)
        out = json.loads(stdout)
        assert status == 0, err
        assert out["rejected"] == {"error_frame": n}, command
        assert out["frame_kinds"] == {"error": n, "remote": 0, "fd": 0, "extended": 0}, command
        assert out["frames"]["unknown"] == n, command
        assert out["frames"]["ValveCommand"] == out["frames"]["EncoderPosition"] == COMMANDS, command
        assert (out["commands_compared"], out["mismatches"]) == (COMMANDS, 0), command


@pytest.mark.parametrize("cut", [
    "(1700000000.123456) vcan0 10",                      # in the ID: python-can raises
    "(1797188056.007273) vcan0 110#723E",                # in the data: python-can reads a 2-byte frame
    "(1797188056.007273) vcan0 110#723E120000000000",    # before the direction: a received frame
    "(1797188056.007273) vcan0 110#723E120000000000 R",  # just before the newline
])
def test_a_cut_last_line_gives_replay_and_report_the_same_exit_status(tmp_path, capsys, cut):
    """`hil replay` exited 1 (a short trace: mismatch) and `hil report` 0 on a last line cut where python-can
    still parses it: that was a note.  Both: exit 2, one line naming the file and the line, what came before read."""
    path = tmp_path / "cut.log"
    kept = (DATA / "lockstep_ardsc_case2.log").read_text().splitlines(keepends=True)[:400]
    path.write_text("".join(kept) + cut)
    statuses = []
    for command in ("replay", "report"):
        extra = ("--plot", str(tmp_path / "r.png")) if command == "report" else ()
        status, stdout, err = run_main(capsys, command, str(path), "--json", "--no-meta", "--lockstep", *extra)
        out = json.loads(stdout)
        statuses.append((status, out["exit_status"]))
        said = [line for line in err.splitlines() if "line 401" in line]
        assert len(said) == 1 and said[0].startswith(f"hil {command}: {path}: line 401: truncated: "), err
        assert [(p["kind"], p["position"]) for p in out["read_problems"]] == [("truncated", "line 401")]
        assert sum(out["frames"].values()) == len(kept), command   # every frame before the cut, none from it
    assert statuses == [(2, 2), (2, 2)]


@pytest.mark.parametrize("damage", ["cut", "flipped bytes", "unfinished header"])
def test_damaged_blf(tmp_path, capsys, damage):
    data = bytearray(REFERENCE.read_bytes())
    path = tmp_path / "bad.blf"
    if damage == "cut":
        data = data[: len(data) * 2 // 3]
    elif damage == "flipped bytes":
        for k in range(len(data) // 2, len(data) // 2 + 64):
            data[k] ^= 0x5A
    else:
        data[16:24] = (144).to_bytes(8, "little")   # file size and object count as a killed writer
        data[32:36] = bytes(4)                       # leaves them (written at the start, never updated)
    path.write_bytes(bytes(data))
    status, stdout, err = run_main(capsys, "replay", str(path), "--json", "--no-meta", "--lockstep")
    out = json.loads(stdout)
    assert status == 2
    problem = (out.get("read_problems") or [{"position": out.get("error", ""), "kind": "garbled"}])[0]
    assert "frame" in problem["position"] or "header" in problem["position"], out
    assert str(path) in err


@pytest.mark.parametrize("content", ["", "hello\n", "\x00\x01\x02garbage"])
@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv", ".trc", ".db"])
def test_not_a_trace(tmp_path, capsys, suffix, content):
    path = tmp_path / f"x{suffix}"
    path.write_text(content)
    status, stdout, err = run_main(capsys, "replay", str(path), "--json")
    assert status == 2 and json.loads(stdout)["exit_status"] == 2 and str(path) in err


def test_missing_file_and_unknown_format(tmp_path, capsys):
    for name in ("missing.log", "trace.pcap"):
        status, _, err = run_main(capsys, "replay", str(tmp_path / name))
        assert status == 2 and name in err
    status, _, err = run_main(capsys, "report", str(tmp_path / "missing.blf"), "--plot", str(tmp_path / "x.png"))
    assert status == 2 and "no such file" in err


# ------------------------------------------------------------ to the bus

def test_to_bus_virtual_live_daemon_in_process(tmp_path):
    """The recorded sensor frames played onto a virtual bus in real time: the live daemon commands the same."""
    settings = replay_settings(REFERENCE)
    replayed = run_core(TraceStream(REFERENCE), settings, keep=False)  # the player and the match read it again
    profile = {"interface": "virtual", "channel": f"hil-traces-{os.getpid()}"}
    cfg = replace(settings.cfg, bus=profile)
    core = DaemonCore(cfg, Codec(cfg.dbc_path), make_controller(cfg.controller), duration_s=settings.duration_s)
    codec = replayed.core.codec
    player_bus = open_bus(profile, [(codec.frame_id(n), False) for n in ("ValveCommand", "ControllerStatus")])
    runner = BusRunner(core, open_bus(profile, core.receive_ids), recorder=TraceRecorder(tmp_path / "live.blf"))
    played = {}
    match = live_match(replayed)
    player = threading.Thread(target=lambda: played.update(res=play_to_bus(replayed, player_bus, match, wait_s=10.0)))
    player.start()
    try:
        assert runner.run() == 0       # main thread: the runner installs signal handlers
    finally:
        player.join(timeout=30)
        player_bus.shutdown()
    res = played["res"]
    assert res.controller_seen and res.send_errors == 0 and res.sent == sum(replayed.tally.counts()["frames_received"].values())
    live = match.summary()
    assert (live["commands_compared"], live["mismatches"], live["not_heard"]) == (COMMANDS, 0, 0), live["first_mismatch"]
    assert runner.summary()["commands_sha256"] == read_meta(REFERENCE)["result"]["commands_sha256"]


def _heard(replayed, heard, window=256):
    match = live_match(replayed, window=window)
    for data in heard:
        match.hear(data)
    return match.summary()


def test_live_comparison_tolerates_unheard_commands_not_wrong_ones():
    replayed = run_core(read_trace(REFERENCE), replay_settings(REFERENCE))
    recorded = [bytes(replayed.trace.frames[i].data) for i in replayed.recorded]
    assert [r.data for r in recorded_commands(replayed)] == recorded
    heard = [d for k, d in enumerate(recorded) if k % 7 != 3]           # a listener that missed some
    live = _heard(replayed, heard)
    assert (live["mismatches"], live["not_heard"], live["commands_recorded"]) == \
        (0, len(recorded) - len(heard), len(recorded))
    wrong = list(heard)
    wrong[500] = bytes(8)
    live = _heard(replayed, wrong)
    assert live["mismatches"] == 1 and live["first_mismatch"]["heard_index"] == 500
    k = live["first_mismatch"]["command_index"]
    assert live["first_mismatch"]["frame_index"] == replayed.recorded[k]
    assert live["first_mismatch"]["position"] == replayed.trace.where(replayed.recorded[k])
    assert _heard(replayed, [])["commands_compared"] == 0
    gap = recorded[:100] + recorded[120:]                             # 20 unheard in a row: beyond a window of 10
    assert _heard(replayed, gap, window=10)["mismatches"] > 0 and _heard(replayed, gap)["mismatches"] == 0
    extra = _heard(replayed, recorded + recorded[-1:])
    assert extra["mismatches"] == 1 and extra["first_mismatch"]["reason"] == "more commands than the recording has"


# --------------------------------------------------- processes (netns)

@pytest.mark.netns
def test_to_bus_across_processes_over_udp_multicast(tmp_path):
    require_private_netns()
    live = tmp_path / "live.log"
    log = (tmp_path / "daemon.log").open("w")
    daemon = subprocess.Popen([sys.executable, "-m", "hil.cli.main", "run", "--lockstep", "--duration", "2.5",
                               "--controller", "ardsc", "--record", str(live)], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=log)
    try:
        # half speed: the lock-step recording ran as fast as both processes could go
        proc = hil("replay", str(REFERENCE), "--to-bus", "--wait", "20", "--rate", "0.5", "--json", timeout=120)
        assert daemon.wait(timeout=60) == 0, (tmp_path / "daemon.log").read_text()
    finally:
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
            daemon.wait(timeout=20)
        log.close()
    out = json.loads(proc.stdout)
    again = replay_file(live)       # the live daemon's own recording replays bit-exactly, whatever it got
    assert again["mismatches"] == 0
    live_check = out["live"]
    # a daemon that lost sensor frames (a loaded machine) commands differently: missed_samples says so
    assert live_check["controller_seen"] and live_check["mismatches"] == 0, \
        (live_check["first_mismatch"], f"live daemon missed {again['missed_samples']} samples")
    assert proc.returncode == 0, proc.stderr
    assert again["commands_sha256"] == out["commands_sha256"] and again["missed_samples"] == 0
    # the player's listener may miss datagrams under load; most must arrive, every one heard must match
    assert live_check["commands_compared"] >= COMMANDS // 2


@pytest.mark.netns
@pytest.mark.parametrize("event", ["machine_stop", "emulator_killed"])
def test_a_real_time_recording_replays_bit_exact_through_a_stop_or_a_dead_emulator(tmp_path, event):
    """A real-time `hil run --record` through what a loaded machine or a rig does to it: both processes stopped for
    150 ms at once (3 stale timeouts: the hypervisor took the CPU away), or the emulator killed (the daemon faults
    and sends zeros). The replay sends what the live daemon sent, bit for bit, and latches the fault it had: the
    watchdog runs when the live one ran (a command in a silence), and after a stop of the whole machine the frames
    were waiting (the live daemon, stalled itself, found them in its socket)."""
    require_private_netns()
    record, ready = tmp_path / "run.log", tmp_path / "ready"
    emu = subprocess.Popen([sys.executable, "-m", "plant_emulator.cli", "--ready-file", str(ready)], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    dae = subprocess.Popen([sys.executable, "-m", "hil.cli.main", "run", "--duration", "3", "--record", str(record),
                            "--summary", str(tmp_path / "daemon.json")], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(600):
            if ready.exists() and record.exists() and record.stat().st_size > 100_000:  # active by then
                break
            time.sleep(0.05)
        if event == "machine_stop":
            for p in (emu, dae):
                p.send_signal(signal.SIGSTOP)
            time.sleep(0.15)
            for p in (dae, emu):  # the daemon wakes first: it may find no frame waiting and fault (both replay)
                p.send_signal(signal.SIGCONT)
        else:
            emu.send_signal(signal.SIGKILL)
        dae.wait(timeout=60)
    finally:
        for p in (emu, dae):
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.terminate()
                p.wait(timeout=20)
    live = json.loads((tmp_path / "daemon.json").read_text())
    out = replay_file(record)
    assert (out["mismatches"], out["commands_compared"]) == (0, live["frames"]["sent"]["ValveCommand"]), \
        (out["first_mismatch"], out["gaps"], out["faults"], live["faults"])
    if event == "machine_stop":
        assert [f["code"] for f in out["faults"]] == [f["code"] for f in live["faults"]]
    else:  # both sensors went silent 20 us apart: the live tick and the recorded command's time may fall either side
        assert [f["code"] for f in live["faults"]] in (["stale_encoder"], ["stale_pressure"])
        assert [f["code"] for f in out["faults"]] in (["stale_encoder"], ["stale_pressure"])
    print(f"{event}: live faults {live['faults']}, replay gaps {out['gaps']}")


def test_a_machine_stop_ended_by_the_daemons_own_status_frame_is_a_gap():
    """tests/data/realtime/machine_stop.log: that test's recording of a 150 ms stop, one in which the first frame
    recorded after it is the status frame the daemon sent as it woke, stamped after the sensor frames that had
    waited in its socket (recorded after it).  The gap ends at that frame: the replay found it only at a received
    frame, ran the watchdog through the silence and latched stale_encoder, 2,192 commands off, where the live
    daemon found the frames waiting and went on (to a tracking error at 0.878 s)."""
    path = DATA / "realtime" / "machine_stop.log"
    live = read_meta(path)["result"]
    out = replay_file(path)
    assert live["frames"]["sent"]["ValveCommand"] == 2866
    assert (out["mismatches"], out["commands_compared"]) == (0, 2866)
    assert out["gaps"]["count"] == 1 and 0.15 < out["gaps"]["skipped_s"] < 0.16
    assert [f["code"] for f in out["faults"]] == [f["code"] for f in live["faults"]] == ["tracking_error"]


@pytest.mark.netns
def test_plant_emulator_records_its_side(tmp_path):
    require_private_netns()
    emu_trace, ready = tmp_path / "emulator.asc", tmp_path / "ready"
    emu = subprocess.Popen([sys.executable, "-m", "plant_emulator.cli", "--lockstep", "--case", "1",
                            "--record", str(emu_trace), "--ready-file", str(ready)], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(600):
            if ready.exists() or emu.poll() is not None:
                break
            threading.Event().wait(0.05)
        proc = hil("run", "--lockstep", "--duration", "2.5", "--controller", "pid", timeout=120)
        assert proc.returncode == 0, proc.stderr
    finally:
        emu.send_signal(signal.SIGTERM)
        assert emu.wait(timeout=20) == 0, emu.stderr.read()
    out = replay_file(emu_trace, controller="pid", lockstep=True, duration_s=2.5)
    assert out["view"] == "emulator"
    assert out["frames_received"]["EncoderPosition"] >= COMMANDS and out["frames_sent"]["ValveCommand"] == COMMANDS
    assert (out["commands_compared"], out["mismatches"]) == (COMMANDS, 0), out["first_mismatch"]
    golden = read_meta(DATA / "lockstep_pid_case1.blf")["result"]["commands_sha256"]
    assert out["commands_sha256"] == golden


@pytest.mark.netns
@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_demo_record_then_replay_gives_the_same_metrics(tmp_path, capsys, suffix):
    require_private_netns()
    trace = tmp_path / f"run{suffix}"
    proc = hil("demo", "--lockstep", "--duration", "5.2", "--record", str(trace), "--json", timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    demo = json.loads(proc.stdout)
    assert meta_path(trace).is_file()
    status, stdout, err = run_main(capsys, "replay", str(trace), "--json")   # `hil replay run.log --json`
    assert status == 0, stdout[-3000:] + err[-3000:]
    out = json.loads(stdout)
    assert out["mismatches"] == 0 and out["commands_compared"] == demo["frames"]["sent"]["ValveCommand"]
    assert out["steady"] == demo["steady"] and out["total"] == demo["total"]   # to the last bit
    assert out["steady"]["e_rms_mm"] == out["steady"]["e_rms_mm"]              # not NaN: t reaches 5 s
    assert out["commands_sha256"] == demo["commands_sha256"]
    if suffix == ".log":
        png = tmp_path / "run.png"
        status, _, err = run_main(capsys, "report", str(trace), "--plot", str(png))
        assert status == 0, err
        assert png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("key, value, expected", [
    ("controller", "lqr", "expected one of pid, rc, ardsc"),
    ("lockstep", "no", "expected true or false"),
    ("duration_s", "long", "expected a finite number of seconds > 0, or null"),
    ("trigger", "bogus", "expected sensor or timer"),
    ("result", "x", "expected the recorded run's summary"),
    ("config", ["a"], "expected a path"),
])
def test_a_malformed_sidecar_is_one_line_naming_the_key(tmp_path, capsys, key, value, expected):
    """A hand-edited sidecar gave four different tracebacks ('lqr', a list path, a string duration or result) and
    lockstep "no" meant lock-step; now each is refused with the sidecar, the key and what it should hold."""
    import shutil
    trace = tmp_path / "t.log"
    shutil.copy(DATA / "lockstep_pid_case1.log", trace)
    meta = json.loads(meta_path(DATA / "lockstep_pid_case1.log").read_text())
    meta[key] = value
    meta_path(trace).write_text(json.dumps(meta))
    assert main(["replay", str(trace)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{meta_path(trace)}: key '{key}': {expected}" in err[0], err


# ------------------------------------------------------------ bounded memory

def test_commands_without_an_answer_are_given_up_on_in_order_and_counted():
    from hil.trace.matching import CommandMatch, Computed, Recorded
    core = run_core(read_trace(REFERENCE), replay_settings(REFERENCE), keep=False).core
    match = CommandMatch(core, 0.0, 0.0, "frame", max_waiting=3)
    for k in range(10):  # a trace without commands: the core's pile up
        match.computed(Computed(bytes([k]), float(k), None, None, "frame", None))
    assert len(match._computed) == 3 and match.mismatches == 7 and match.unpaired == 7
    assert match.first["command_index"] == 0 and match.first["computed"]["data"] == "00"
    match.recorded(Recorded(bytes([7]), 0, 1, 7.0))  # pairs with the oldest still waiting, as in order
    out = match.summary()
    assert (out["commands_compared"], out["mismatches"], out["commands_computed"]) == (1, 9, 10)


def test_a_trace_without_commands_replays_streamed_with_every_command_a_mismatch(tmp_path):
    frames = [m for m in read_trace(DATA / "lockstep_rc_case2.log").frames if m.is_rx]
    path = tmp_path / "sensors_only.log"
    write_trace(path, frames)
    copy_meta(DATA / "lockstep_rc_case2.log", path)
    out = result(run_core(TraceStream(path), replay_settings(path), keep=False))
    assert out["commands_recorded"] == 0 and out["commands_computed"] >= COMMANDS
    assert out["mismatches"] == out["commands_computed"] and out["first_mismatch"]["command_index"] == 0


def test_candump_lines_give_the_frames_python_can_reads_field_by_field(tmp_path):
    """hil.trace.candump builds its frames positionally (fast): every field as python-can's own reader has it,
    for each kind of line it reads the same way (error frames differ on purpose: see the module)."""
    from hil.trace.candump import candump_frames
    lines = ["(1700000000.000001) vcan0 110#0011223344556677 R\n",
             "(1700000000.000002) can1 12345678#DEAD T\n",
             "(1700000000.000003) vcan0 123#R\n",
             "(1700000000.000004) vcan0 124#R5\n",
             "(1700000000.000005) vcan0 125##3" + "AB" * 12 + "\n",
             "(1700000000.000006) 0 126#\n",
             "(1700000000.000007) vcan0 127#0102\n"]
    path = tmp_path / "kinds.log"
    path.write_text("".join(lines))
    ours = list(candump_frames(lines))
    theirs = list(can.io.CanutilsLogReader(str(path)))
    fields = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc",
              "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")
    assert len(ours) == len(theirs) == len(lines)
    for a, b in zip(ours, theirs):
        assert {f: getattr(a, f) for f in fields} == {f: getattr(b, f) for f in fields}, (a, b)


@pytest.mark.parametrize("command, jit, compiled", [("report", None, False), ("report", "1", True),
                                                     ("replay", None, False), ("replay", "1", True)],
                         ids=["report", "report-compiled", "replay", "replay-compiled"])
def test_replay_runs_the_kernels_plain_unless_asked_and_gets_the_same_bits(command, jit, compiled, tmp_path):
    """hil replay and hil report prefer the plain-Python kernels (hil.jit.prefer_plain: numba's 70 MB for a law
    stepped once per sample); VCCS_HIL_JIT=1 compiles them; the commands are the golden ones either way."""
    env = {k: v for k, v in os.environ.items() if k != "VCCS_HIL_JIT"} | ({"VCCS_HIL_JIT": jit} if jit else {})
    extra = ["--plot", str(tmp_path / "r.png")] if command == "report" else []
    code = ("import json, sys; from hil.cli.main import main; status = main(sys.argv[1:] + ['--json']); "
            "print(json.dumps({'numba': 'numba' in sys.modules, 'status': status}))")
    proc = subprocess.run([sys.executable, "-c", code, command, str(REFERENCE), *extra], capture_output=True,
                          text=True, env=env, cwd=ROOT, timeout=300)
    out, tail = proc.stdout.strip().rsplit("\n", 1)
    replayed, process = json.loads(out), json.loads(tail)
    assert process == {"numba": compiled, "status": 0}, proc.stderr
    assert replayed["mismatches"] == 0 and replayed["commands_compared"] == COMMANDS
    if command == "replay":
        assert replayed["recorded_run"]["commands_sha256_equal"]
