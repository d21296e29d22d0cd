"""ASAM MDF 4 recordings (``--record run.mf4``): the raw frames as the .log of the same run holds them, read back by
python-can's MF4Reader; the daemon's physical channels beside them, with units, read back by asammdf; `hil replay
run.mf4` bit-exact.  asammdf is in the test extra: without it these tests fail, they do not skip."""
from __future__ import annotations

import json
import math
import re
import shutil
import signal
import subprocess
import sys
import tomllib

import asammdf
import can
import numpy as np
import pytest

import hil.tools.bench.replay as bench_replay
from hil.cli.main import main
from hil.codec import Codec
from hil.daemon.build import daemon_config
from hil.errors import ConfigError
from hil.lazy_mf4 import MF4_INSTALL
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.trace import mf4, mf4_frames
from hil.trace.reader import TraceError, meta_path, read_meta, read_trace
from hil.trace.recorder import TraceRecorder
from hil.trace.replay import run_core
from hil.trace.settings import replay_settings
from tests.procs import ROOT, hil, require_private_netns

DURATION_S = 2.5


class _BothFormats:
    """A TraceRecorder that writes every frame to FILE.log and FILE.mf4: one run, two recordings."""

    def __init__(self, path):
        self._recorders = [TraceRecorder(path.with_suffix(s)) for s in (".log", ".mf4")]

    def rx(self, msg: can.Message) -> None:
        for r in self._recorders:
            r.rx(msg)

    def close(self) -> None:
        for r in self._recorders:
            r.close()

    @property
    def frames(self) -> int:
        return self._recorders[0].frames


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(.log, .mf4) of one lock-step closed loop of the real emulator and core (no bus: the replay benchmark's
    synthesizer), the .mf4 with the sidecar of the .log and its physical channels added as `hil run` adds them."""
    log = tmp_path_factory.mktemp("mf4") / "run.log"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bench_replay, "TraceRecorder", _BothFormats)
        bench_replay.synthesize(log, DURATION_S)
    path = log.with_suffix(".mf4")
    shutil.copy(meta_path(log), meta_path(path))
    added = mf4.add_daemon_channels(path)
    assert added.exact, added
    return log, path


def _fields(msg: can.Message) -> tuple:
    return (msg.arbitration_id, msg.is_extended_id, bytes(msg.data), msg.is_rx, msg.is_error_frame,
            msg.is_remote_frame, msg.is_fd)


def test_the_mf4_holds_the_frames_of_the_log_of_the_same_run(run):
    log, path = run
    a, b = read_trace(log), read_trace(path)
    assert not a.problems and not b.problems
    assert len(b.frames) == len(a.frames) > 3 * DURATION_S * 1000
    assert len(a.frames) % mf4_frames.BATCH_FRAMES  # a last, partial batch was written when the recording closed
    assert not mf4_frames.spool_path(path).exists()  # the live spool, removed once written
    assert [_fields(m) for m in b.frames] == [_fields(m) for m in a.frames]
    assert b.has_direction and sum(not m.is_rx for m in b.frames) > DURATION_S * 1000
    # candump -L keeps microseconds; MDF 4 the offset from its start time as a float64 (here sub-microsecond)
    assert max(abs(x.timestamp - y.timestamp) for x, y in zip(a.frames, b.frames)) <= 0.5e-6


def _kinds_of_frame(t0: float, n: int) -> list[can.Message]:
    """``n`` frames of every kind python-can's MF4Writer tells apart: received and sent, standard and extended IDs,
    error and remote frames, CAN FD with and without BRS and ESI, short data, bus channels 0 to 2 and none."""
    out = []
    for i in range(n):
        kw: dict = {"timestamp": t0 + i * 1e-4 + 1e-7 * (i % 3), "arbitration_id": 0x100 + i % 50,
                    "data": bytes([i % 256] * 8), "is_rx": bool(i % 2)}
        kw |= [{}, {"is_extended_id": True, "arbitration_id": 0x18FF0000 + i, "channel": 1},
               {"is_error_frame": True, "arbitration_id": 0x20000004, "data": bytes(8)},
               {"is_remote_frame": True, "data": b"", "dlc": 4},
               {"is_fd": True, "data": bytes(range(12)), "bitrate_switch": True, "channel": 2},
               {"is_fd": True, "data": bytes(range(64)), "error_state_indicator": True},
               {"data": b"\x01\x02\x03", "channel": 0}][i % 7]
        out.append(can.Message(**kw))
    return out


def _read_fields(path) -> list[tuple]:
    return [(m.timestamp, m.arbitration_id, m.is_extended_id, m.is_rx, m.is_error_frame, m.is_remote_frame, m.is_fd,
             m.bitrate_switch, m.error_state_indicator, m.dlc, bytes(m.data), m.channel) for m in can.MF4Reader(path)]


def test_the_spooled_mf4_reads_back_as_python_cans_own_writer_writes_it(tmp_path):
    """The file asammdf writes from the spool (no MF4Writer) against python-can's MF4Writer fed the same frames,
    both read by python-can's MF4Reader: every field and timestamp the same, over more than one batch."""
    frames = _kinds_of_frame(1.7e9, 2 * mf4_frames.BATCH_FRAMES + 123)
    spooled = mf4_frames.SpooledMF4(tmp_path / "spooled.mf4")
    theirs = can.MF4Writer(tmp_path / "theirs.mf4")
    for msg in frames:
        spooled.on_message_received(msg)
        theirs.on_message_received(msg)
    spooled.stop()
    theirs.stop()
    ours = _read_fields(tmp_path / "spooled.mf4")
    assert len(ours) == len(frames) and ours == _read_fields(tmp_path / "theirs.mf4")
    assert [t for t, *_ in ours] == [m.timestamp for m in frames]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spooled.mf4", "theirs.mf4"]


def test_the_mf4_has_the_daemons_physical_channels_with_units(run):
    log, path = run
    cfg = daemon_config(DEFAULT_DAEMON_CONFIG, controller="ardsc", lockstep=True)
    smap, codec = cfg.signals, Codec(cfg.dbc_path)
    mdf = asammdf.MDF(path)
    try:
        start = mdf.header.start_time.timestamp()
        got = {name: mdf.get(name, raw=True) for name in mf4.DAEMON_CHANNELS}
    finally:
        mdf.close()
    assert {name: s.unit for name, s in got.items()} == {name: u for name, (u, _) in mf4.DAEMON_CHANNELS.items()}
    assert {got["x_m"].unit, got["u_V"].unit, got["p1_Pa"].unit} == {"m", "V", "Pa"}

    # x, p1, p2 at each received encoder frame, decoded from the .log by a codec of the test's own
    frames = read_trace(log).frames
    enc, prs, cmd = (codec.key(n) for n in (smap.encoder_message, smap.sensors.p1_Pa.message, smap.command_message))
    ts, x, p1, p2, cmd_ts, u = [], [], [], [], [], []
    p = (math.nan, math.nan)
    for m in frames:
        key = (m.arbitration_id, m.is_extended_id)
        if m.is_rx and key == prs:
            sig = codec.message(smap.sensors.p1_Pa.message).decode(bytes(m.data))
            p = (smap.sensors.p1_Pa.to_si(sig[smap.sensors.p1_Pa.signal]),
                 smap.sensors.p2_Pa.to_si(sig[smap.sensors.p2_Pa.signal]))
        elif m.is_rx and key == enc:
            sig = codec.message(smap.encoder_message).decode(bytes(m.data))
            ts.append(m.timestamp)
            x.append(smap.sensors.position_m.to_si(sig[smap.sensors.position_m.signal]))
            p1.append(p[0])
            p2.append(p[1])
        elif not m.is_rx and key == cmd:
            sig = codec.message(smap.command_message).decode(bytes(m.data))
            cmd_ts.append(m.timestamp)
            u.append(smap.command.valve_V.to_si(sig[smap.command.valve_V.signal]))
    np.testing.assert_allclose(got["x_m"].timestamps + start, ts, rtol=0, atol=0.5e-6)
    np.testing.assert_allclose(got["u_V"].timestamps + start, cmd_ts, rtol=0, atol=0.5e-6)
    assert got["x_m"].samples.tolist() == x
    assert got["p1_Pa"].samples.tolist() == p1 and got["p2_Pa"].samples.tolist() == p2
    assert got["u_V"].samples.tolist() == u and max(map(abs, u)) > 1.0

    # x_d and e: the replay of the .log (its core keeps every active step)
    core = run_core(read_trace(log), replay_settings(log)).core
    xd, e = got["x_d_m"].samples, got["e_m"].samples
    active = ~np.isnan(xd)
    assert xd[active].tolist() == list(core.xd_m) and len(core.xd_m) > 0.9 * DURATION_S * 1000
    assert e[active].tolist() == [a - b for a, b in zip(core.x_m, core.xd_m)]
    states = got["state"].samples
    assert set(states[~active].tolist()) == {1} and set(states[active].tolist()) == {2}  # inactive, then active
    assert np.flatnonzero(active)[0] == cfg.daemon.activate_after_frames - 1


def test_hil_replay_of_the_mf4_is_bit_exact(run, capsys):
    _, path = run
    status = main(["replay", str(path), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert status == 0 and out["mismatches"] == 0 and out["commands_compared"] > DURATION_S * 1000
    assert out["commands_sha256"] == read_meta(path)["result"]["commands_sha256"]


def _without_asammdf(monkeypatch: pytest.MonkeyPatch) -> None:
    """asammdf missing, on an installed one: importing it fails, and python-can's mf4 module (imported with ``can``,
    when asammdf was there) is as python-can leaves it without asammdf."""
    monkeypatch.setitem(sys.modules, "asammdf", None)
    monkeypatch.setattr(can.io.mf4, "asammdf", None)


def test_the_install_hint_names_the_extra_that_brings_asammdf():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    name = re.fullmatch(r"pip install 'vccs-hil\[(\w+)\]'", MF4_INSTALL).group(1)
    assert any(dep.startswith("asammdf") for dep in extras[name])


def test_without_asammdf_recording_and_reading_mf4_are_clear_errors(tmp_path, monkeypatch):
    _without_asammdf(monkeypatch)
    with pytest.raises(ConfigError, match=r"--record: expected asammdf installed .*vccs-hil\[mf4\].*t\.mf4"):
        TraceRecorder(tmp_path / "t.mf4")
    assert list(tmp_path.iterdir()) == []  # neither the file nor its spool
    (tmp_path / "t.mf4").write_bytes(b"MDF     4.10    ")
    with pytest.raises(TraceError, match=r"t\.mf4: cannot read \.mf4 here: .*asammdf.*pip install 'vccs-hil\[mf4\]'"):
        read_trace(tmp_path / "t.mf4")


def test_a_gzipped_mf4_is_refused_with_what_to_record_instead(tmp_path):
    with pytest.raises(ConfigError, match=r"--record: expected an \.mf4 file as it is \(not gzipped; \.log\.gz"):
        TraceRecorder(tmp_path / "t.mf4.gz")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", [["hil", "run", "--duration", "1"], ["hil", "demo", "--lockstep"],
                                     ["plant-emulator", "--lockstep"]])
def test_without_asammdf_a_command_recording_mf4_is_refused_before_anything_starts(tmp_path, monkeypatch, capsys,
                                                                                    command):
    """One line naming the option, the file and the extra; no config read, no namespace, no process, no bus."""
    import hil.cli.demo_cmd as demo_cmd
    import hil.daemon.build as build
    import plant_emulator.cli as emulator_cli

    def started(*_args, **_kwargs):
        raise AssertionError("started before --record was refused")

    for module, name in [(build, "daemon_config"), (demo_cmd, "load_daemon_config"), (demo_cmd, "enter_private_netns"),
                         (demo_cmd, "run_pair"), (emulator_cli, "configure"), (emulator_cli, "Emulator")]:
        monkeypatch.setattr(module, name, started)
    _without_asammdf(monkeypatch)
    path = tmp_path / "run.mf4"
    args = [*command[1:], "--record", str(path)]
    assert (main(args) if command[0] == "hil" else emulator_cli.main(args)) == 2
    prog = " ".join(command[:2]) if command[0] == "hil" else command[0]
    assert capsys.readouterr().err == (
        f"{prog}: refusing to start: command line: --record: expected asammdf installed for an .mf4 recording "
        f"(pip install 'vccs-hil[mf4]'), got {path}, and asammdf is not installed\n")
    assert list(tmp_path.iterdir()) == []


_KILLED = """
import os, signal, sys, time
import can
from hil.trace.recorder import TraceRecorder
path, n = sys.argv[1], int(sys.argv[2])
recorder = TraceRecorder(path)
for i in range(n):
    recorder.rx(can.Message(timestamp=1.7e9 + i * 1e-3, arbitration_id=0x100 + i % 3, data=bytes([i % 256] * 8)))
while recorder.frames < n:  # the recorder thread has handed every frame to the spool's file object
    time.sleep(0.01)
os.kill(os.getpid(), signal.SIGKILL)  # never closed: what a crash or kill -9 leaves
"""


def test_a_recording_killed_before_it_closed_is_recovered_from_its_spool(tmp_path, capsys):
    """A process records 5,000 frames and is killed (SIGKILL) before it closes the recording: no .mf4, the spool
    of every frame the kernel had (all but the recorder's last write buffer, whole records); hil replay points to
    hil recover, which writes the .mf4 of them and says what it left out (here a last record cut, as by a write
    torn in two)."""
    path, n = tmp_path / "run.mf4", 5000
    proc = subprocess.run([sys.executable, "-c", _KILLED, str(path), str(n)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    spool = mf4_frames.spool_path(path)
    assert not path.exists()
    header, record = len(mf4_frames.SPOOL_TAG) + 8, 16 + 8
    spooled, rest = divmod(spool.stat().st_size - header, record)
    assert rest == 0 and n - 8192 // record - 1 <= spooled <= n
    assert main(["replay", str(path)]) == 2
    assert f"{path}: not written: its recording was killed before it closed; `hil recover {path}` writes it" \
        in capsys.readouterr().err
    with open(spool, "r+b") as f:
        f.truncate(spool.stat().st_size - 5)
    assert main(["recover", str(path)]) == 0
    assert capsys.readouterr().out == f"hil recover: {path}: {spooled - 1} frames written from its spool; a last " \
                                      f"frame cut short ({record - 5} bytes) left out\n"
    frames = read_trace(path).frames
    assert [(m.timestamp, m.arbitration_id, bytes(m.data), m.is_rx) for m in frames] == \
        [(1.7e9 + i * 1e-3, 0x100 + i % 3, bytes([i % 256] * 8), True) for i in range(spooled - 1)]
    assert not spool.exists()


def test_recover_refuses_what_it_cannot_take_and_names_the_file(tmp_path, capsys, monkeypatch):
    path, spool = tmp_path / "run.mf4", mf4_frames.spool_path(tmp_path / "run.mf4")
    assert main(["recover", str(path)]) == 2
    assert capsys.readouterr().err == f"hil recover: {path}: no spool to recover it from (run.mf4.spool is not " \
                                      "there): a recording that closed wrote the file and removed its spool\n"
    live = mf4_frames.SpooledMF4(path)  # a recording still running
    live.on_message_received(can.Message(timestamp=1.7e9, arbitration_id=1))
    assert main(["recover", str(spool)]) == 2
    assert capsys.readouterr().err == f"hil recover: {spool}: a recording still writes it (its process holds the " \
                                      "lock): it writes run.mf4 itself when it stops\n"
    with pytest.raises(ConfigError, match=r"--record: expected no spool of an earlier recording .*`hil recover"):
        TraceRecorder(path)  # a second recording to the same file would take the first one's spool
    live.stop()
    assert read_trace(path).frames[0].arbitration_id == 1 and not spool.exists()
    spool.write_bytes(b"\x00" * 40)
    assert main(["recover", str(path)]) == 2
    assert f"hil recover: {path}: exists already" in capsys.readouterr().err and read_trace(path).frames
    path.unlink()
    assert main(["recover", str(path)]) == 2
    assert capsys.readouterr().err == f"hil recover: {spool}: not the spool of an .mf4 recording: it does not " \
                                      f"start with {mf4_frames.SPOOL_TAG!r}\n"
    assert list(tmp_path.iterdir()) == [spool]  # nothing written, nothing removed
    _without_asammdf(monkeypatch)
    assert main(["recover", str(path)]) == 2
    assert capsys.readouterr().err.startswith(f"hil recover: {path}: .mf4 needs the asammdf package, not installed "
                                              f"here: {MF4_INSTALL}")
    assert list(tmp_path.iterdir()) == [spool]


@pytest.mark.netns
def test_demo_records_mf4_with_channels_and_replays_bit_exact(tmp_path, capsys):
    require_private_netns()
    path = tmp_path / "run.mf4"
    proc = hil("demo", "--lockstep", "--duration", str(DURATION_S), "--record", str(path), "--json", timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    demo = json.loads(proc.stdout)
    mdf = asammdf.MDF(path)
    try:
        x, u = mdf.get("x_m"), mdf.get("u_V")
    finally:
        mdf.close()
    assert (x.unit, u.unit) == ("m", "V")
    assert len(u) == demo["frames"]["sent"]["ValveCommand"]
    status = main(["replay", str(path), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert status == 0
    assert out["mismatches"] == 0 and out["commands_compared"] == len(u)
    assert out["commands_sha256"] == demo["commands_sha256"] and out["total"] == demo["total"]
