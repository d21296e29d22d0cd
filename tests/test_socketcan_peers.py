"""can-utils as outside peers on vcan0, and SocketCAN behaviour only a real kernel shows.

Runs inside scripts/with-vcan (marker ``vcan``), as root (tc, ip link):

    scripts/with-vcan --timeout 1500 "$(python3 -c 'import sys;print(sys.executable)')" \
        -m pytest -p no:cacheprovider -m vcan tests/test_socketcan_peers.py -q

Code in the VM runs 15-20x slower than on the host (a Python start-up costs
3-10 s), so every run with the emulator is lock-step, daemons are started as
few times as possible, and a test waits for what it can observe on the bus
(the daemon's ControllerStatus, its log line) instead of sleeping.

What the kernel does here, measured on Debian's 6.1 kernel (vcan0: qdisc
noqueue, mtu 72, txqueuelen 1000):

* receive filters (CAN_RAW_FILTER) compare the ID *and* the EFF flag (python-can
  puts CAN_EFF_FLAG into the mask when a filter says ``extended``), not the RTR
  flag: a remote frame on an ID we read passes the filter; a new raw socket
  receives every ID until CAN_RAW_FILTER is set, and python-can sets it only
  after bind(), so frames in that window would get through: hil.transport.bus.open_bus
  drains the socket once after opening it (test_open_bus_filters_hold_from_the_first_frame);
* candump's receive timestamps are not monotonic across senders on two CPUs;
* error frames bypass CAN_RAW_FILTER: they are delivered by CAN_RAW_ERR_FILTER,
  which python-can sets to all classes; userspace *can* send them on vcan (both
  python-can ``is_error_frame=True`` and ``cansend vcan0 20000004#...``);
* vcan with its noqueue qdisc never refuses a send (a tiny SO_SNDBUF does not
  help: the skb is freed at once); ``tc qdisc add dev vcan0 root pfifo limit 0``
  (a FIFO that holds nothing and has no bypass) makes every send fail with
  ENOBUFS, errno 105, which python-can raises as CanOperationError("Failed to
  transmit: No buffer space available [Error Code 105]", error_code=105);
* ``ip link set vcan0 down`` sets ENETDOWN (errno 100) as the pending error of
  every raw socket bound to vcan0: the next recv *or* send system call returns
  it once; sends then keep failing with ENETDOWN while the link is down.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import can
import pytest

from hil.codec import Codec
from tests.procs import ROOT, golden_lockstep, hil

pytestmark = pytest.mark.vcan

PY = sys.executable
DBC = ROOT / "dbc" / "vccs.dbc"
CMD, ENC, PRES, VSTAT, CSTAT = 0x100, 0x110, 0x111, 0x200, 0x210
DBC_IDS = {CMD, ENC, PRES, VSTAT, CSTAT}
CANDUMP_RCVBUF_BYTES = 64 << 20
MARKER = "7FF#C0FFEE"        # sent once candump listens: 1 unknown_id rejection, explained
ACTIVE, FAULT = 2, 3         # ControllerStatus.LifecycleState
E2E_ERRORS = 5               # ControllerStatus.FaultCode


# ---------------------------------------------------------------- helpers

def sh(*cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    if check:
        assert proc.returncode == 0, f"{' '.join(cmd)} exited {proc.returncode}: {proc.stderr}"
    return proc


def tx_packets() -> int:
    return int(Path("/sys/class/net/vcan0/statistics/tx_packets").read_text())


def stop(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
    """Signal a process we started (by its PID) and reap it; SIGKILL if it does not go."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"{proc.args} did not stop within {timeout} s of signal {sig}")


def socketcan(*filters: tuple[int, bool]) -> can.BusABC:
    return can.Bus(interface="socketcan", channel="vcan0",
                   can_filters=[{"can_id": i, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext}
                                for i, ext in filters] or None)


class Proc:
    """`python -m MODULE ARGS --summary FILE`, stderr to a file, stdout discarded."""

    def __init__(self, tmp: Path, name: str, module: str, *args: str) -> None:
        self.name, self.err_path, self.summary_path = name, tmp / f"{name}.stderr", tmp / f"{name}.json"
        with open(self.err_path, "w") as err:
            self.proc = subprocess.Popen([PY, "-m", module, *args, "--summary", str(self.summary_path)],
                                         stdout=subprocess.DEVNULL, stderr=err, cwd=ROOT,
                                         env=dict(os.environ, PYTHONUNBUFFERED="1"))

    @property
    def stderr(self) -> str:
        return self.err_path.read_text()

    def summary(self) -> dict:
        assert self.summary_path.exists(), f"{self.name} wrote no summary; stderr:\n{self.stderr[-3000:]}"
        return json.loads(self.summary_path.read_text())

    def wait_stderr(self, pattern: str, timeout: float) -> re.Match:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            found = re.search(pattern, self.stderr)
            if found:
                return found
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        pytest.fail(f"{self.name}: no /{pattern}/ on stderr within {timeout} s (exit {self.proc.poll()}):\n"
                    f"{self.stderr[-3000:]}", pytrace=False)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 30.0) -> int:
        return stop(self.proc, sig, timeout)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


class StatusListener:
    """A python-can socket reading the daemon's ControllerStatus (0x210) only."""

    def __init__(self) -> None:
        self.bus = socketcan((CSTAT, False))
        self.codec = Codec(DBC)

    def wait(self, pred, timeout: float, proc: Proc | None = None, what: str = "a ControllerStatus") -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if proc is not None and proc.proc.poll() is not None:
                pytest.fail(f"{proc.name} exited {proc.proc.returncode} before {what}:\n{proc.stderr[-3000:]}")
            msg = self.bus.recv(0.5)
            decoded = self.codec.decode(msg) if msg is not None else None
            if decoded is not None and pred(decoded[1]):
                return decoded[1]
        pytest.fail(f"no {what} within {timeout} s" + (f"; {proc.name} stderr:\n{proc.stderr[-3000:]}" if proc else ""))

    def close(self) -> None:
        self.bus.shutdown()


def parse_canutils(frame: str) -> can.Message:
    """`110#0102`, `110#01.02`, `12345678#..`, `110#R` (cansend / cangen -v / candump -L frame text)."""
    ident, _, data = frame.strip().partition("#")
    if data.startswith("R"):
        return can.Message(arbitration_id=int(ident, 16), is_extended_id=len(ident) == 8, is_remote_frame=True,
                           dlc=0)
    raw = bytes.fromhex(data.replace(".", ""))
    return can.Message(arbitration_id=int(ident, 16), is_extended_id=len(ident) == 8, dlc=len(raw), data=raw)


def demo_json(*args: str, timeout: float = 900.0) -> dict:
    """`hil demo --json ARGS` -> its JSON; on a failure the exit statuses, faults and both logs' tails."""
    proc = hil("demo", "--json", *args, timeout=timeout)
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    if proc.returncode != 0 or len(lines) != 1:
        try:
            s = json.loads(lines[-1])
            why = {"exit_status": s.get("exit_status"), "faults": s.get("faults"),
                   "emulator": {k: s.get("emulator", {}).get(k) for k in ("steps", "resends", "frames")}}
        except (IndexError, ValueError):
            why = proc.stdout[-2000:]
        pytest.fail(f"hil demo {' '.join(args)} exited {proc.returncode}: {why}\n{proc.stderr[-3000:]}")
    return json.loads(lines[0])


def assert_no_traceback(*procs: Proc) -> None:
    for p in procs:
        assert "Traceback" not in p.stderr, f"{p.name} raised:\n{p.stderr[-4000:]}"


# -------------------------------------------------------------- fixtures

@pytest.fixture(scope="module", autouse=True)
def _vcan0():
    state = subprocess.run(["ip", "-details", "link", "show", "vcan0"], capture_output=True, text=True)
    if state.returncode != 0 or "vcan" not in state.stdout:
        pytest.fail("vcan0 is missing: run these tests through scripts/with-vcan (scripts/test does)", pytrace=False)
    if os.geteuid() != 0:
        pytest.fail("these tests change vcan0 (tc qdisc, ip link): run them as root (scripts/with-vcan)",
                    pytrace=False)
    yield
    # whatever a test left behind: the link up, no qdisc
    sh("ip", "link", "set", "vcan0", "up", check=False)
    sh("tc", "qdisc", "del", "dev", "vcan0", "root", check=False)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """candump -L of one lock-step demo (ardsc, case 2, 2 s): (capture path, demo JSON)."""
    path = tmp_path_factory.mktemp("candump") / "run.log"   # .log: python-can's candump -L reader
    with open(path, "w") as out:
        # -r: a receive buffer that holds the whole demo (about 11,000 frames of ~1 KiB each with the
        # kernel's bookkeeping): on a loaded host the VM's CPUs are taken away for tens of ms, and
        # candump's default 208 KiB (about 250 frames) overflowed (CI: 2.5 % of every message lost).
        # As root candump forces it past rmem_max (SO_RCVBUFFORCE).  -d: a drop is printed, not hidden.
        dump = subprocess.Popen(["candump", "-L", "-d", "-r", str(CANDUMP_RCVBUF_BYTES), "vcan0"],
                                stdout=out, stderr=subprocess.PIPE, text=True)
    try:
        # candump flushes each line: once the marker is in the file, candump is listening
        for _ in range(50):
            sh("cansend", "vcan0", MARKER)
            time.sleep(0.2)
            if path.read_text():
                break
        else:
            pytest.fail(f"candump recorded nothing: {dump.poll()} {dump.stderr.read() if dump.poll() else ''}")
        t0 = time.monotonic()
        demo = demo_json("--bus", "vcan", "--lockstep", "--duration", "2", timeout=900)
        demo["_test_wall_s"] = time.monotonic() - t0
    finally:
        rc = stop(dump, signal.SIGINT)
    assert rc == 0, dump.stderr.read()
    drops = [line for line in path.read_text().splitlines() if line.startswith("DROPCOUNT")]
    assert not drops, f"candump lost frames (its receive buffer overflowed): {drops[-1]}"
    return path, demo


# ---------------------------------------------------- 1. candump -L record

def test_candump_capture_reads_with_python_can_and_our_codec(recording):
    path, demo = recording
    lines = path.read_text().splitlines()
    assert all(re.fullmatch(r"\(\d+\.\d{6}\) vcan0 [0-9A-F]{3}#[0-9A-F]*", line) for line in lines), lines[:5]
    msgs = list(can.LogReader(path))     # .log = python-can's reader of candump -L (CanutilsLogReader)
    assert len(msgs) == len(lines)
    assert all(m.channel == "vcan0" for m in msgs)
    # Receive timestamps are taken when a frame enters the sending CPU's backlog (netif_rx), the
    # frames are delivered from each CPU's softirq: frames of two processes on two CPUs may reach
    # candump out of timestamp order (seen here: 17 of 7900 steps back, by up to 0.9 ms; with the
    # host loaded, whose threads run the VM's CPUs, by up to 0.44 s).  One sender's frames keep their
    # order (a send delivers its frame before it returns), which lock-step and the replay rely on.
    for sender in ({CMD, CSTAT}, {ENC, PRES, VSTAT}):
        stamps = [m.timestamp for m in msgs if m.arbitration_id in sender]
        assert stamps == sorted(stamps)
    back = [b.timestamp - a.timestamp for a, b in zip(msgs, msgs[1:]) if b.timestamp < a.timestamp]

    codec = Codec(DBC)                   # one receiver of both directions: every message has one sender
    commands = hashlib.sha256()
    positions = []
    for m in msgs:
        decoded = codec.decode(m)
        if m.arbitration_id == CMD:
            commands.update(m.data)
        if decoded is not None and decoded[0] == "EncoderPosition":
            positions.append(decoded[1]["Position"])
            assert decoded[1]["PositionValid"] == 1 and decoded[1]["SensorError"] == 0
    markers = sum(line.endswith(MARKER) for line in lines)
    # the only rejections: the marker frame(s) sent to see that candump listens (0x7FF is in no DBC message)
    assert codec.rejected == {("unknown", "unknown_id"): markers}
    emu, dae = demo["emulator"]["frames"]["sent"], demo["frames"]["sent"]
    # candump saw every frame either process sent (the emulator's last instant, after the daemon's
    # final command, too: the daemon had closed its bus, so it received one EncoderPosition less)
    assert codec.accepted == {"ValveCommand": dae["ValveCommand"], "EncoderPosition": emu["EncoderPosition"],
                              "CylinderPressures": emu["CylinderPressures"], "ValveStatus": emu["ValveStatus"],
                              "ControllerStatus": dae["ControllerStatus"]}
    assert commands.hexdigest() == demo["commands_sha256"]   # the daemon's own digest of what it sent
    assert len(positions) == emu["EncoderPosition"] and all(-0.5 <= x <= 0.5 for x in positions)
    print(f"\ncandump: {len(lines)} frames of a {demo['_test_wall_s']:.1f} s demo (loop {demo['wall_s']:.1f} s), "
          f"{len(back)} steps back in time, largest {-min(back, default=0.0) * 1e3:.2f} ms")


def test_cantools_decode_cli_reads_the_capture(recording):
    path, demo = recording
    lines = path.read_text().splitlines()
    with open(path) as stdin:
        proc = subprocess.run([PY, "-m", "cantools", "decode", "--single-line", str(DBC)], stdin=stdin,
                              capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout.splitlines()
    assert len(out) == len(lines)
    assert all(o.startswith(line + " :: ") for o, line in zip(out, lines))
    decoded = [o.split(" :: ", 1)[1] for o in out]
    names = [d.split("(", 1)[0] for d in decoded]
    count = {n: names.count(n) for n in set(names)}
    emu, dae = demo["emulator"]["frames"]["sent"], demo["frames"]["sent"]
    assert count.pop("Unknown frame id 2047 ") == sum(line.endswith(MARKER) for line in lines)
    assert count == {"ValveCommand": dae["ValveCommand"], "EncoderPosition": emu["EncoderPosition"],
                     "CylinderPressures": emu["CylinderPressures"], "ValveStatus": emu["ValveStatus"],
                     "ControllerStatus": dae["ControllerStatus"]}
    signals = {"EncoderPosition": ("Crc", "Counter", "PositionValid", "Referenced", "SensorError", "Position"),
               "CylinderPressures": ("Crc", "Counter", "P1Valid", "P2Valid", "P1", "P2", "PressureState"),
               "ValveCommand": ("Crc", "Counter", "SpoolCommand", "Enable", "EncoderCounterEcho")}
    for d, n in zip(decoded, names):
        if n in signals:
            assert re.findall(r"(\w+): ", d) == list(signals[n]), d
    # value tables come through: the daemon's last status says finalized, the transducers say OK
    assert "LifecycleState: finalized" in [d for d, n in zip(decoded, names) if n == "ControllerStatus"][-1]
    assert all("PressureState: OK" in d for d, n in zip(decoded, names) if n == "CylinderPressures")
    # cantools and our codec agree on the values (first encoder frame)
    first = next(i for i, n in enumerate(names) if n == "EncoderPosition")
    mine = Codec(DBC).decode(parse_canutils(lines[first].split()[-1]))
    theirs = float(re.search(r"Position: ([-0-9.e]+) m", decoded[first]).group(1))
    assert theirs == pytest.approx(mine[1]["Position"], abs=1e-12)


# ------------------------------------------- 3. canplayer replays sensors

def test_canplayer_replays_recorded_sensor_frames_into_a_daemon(recording, tmp_path):
    path, demo = recording
    n_enc = demo["frames"]["received"]["EncoderPosition"]
    # the sensor frames the daemon read: up to its last EncoderPosition (the emulator's final instant
    # came after the daemon had stopped)
    played, seen = [], 0
    for line in path.read_text().splitlines():
        ident = line.split()[-1].split("#")[0]
        if ident in ("111", "110"):
            played.append(line)
            seen += ident == "110"
            if seen == n_enc:
                break
    n_pres = sum(" 111#" in line for line in played)
    assert n_pres == demo["frames"]["received"]["CylinderPressures"]
    trace = tmp_path / "sensors.log"
    trace.write_text("\n".join(played) + "\n")

    listener = StatusListener()
    # The replay keeps the recorded pace, which the daemon kept up with; a receive buffer for the whole
    # trace (~770 bytes of rmem per frame; default 212992 = 277 frames) absorbs a stall of the loaded VM.
    rmem = Path("/proc/sys/net/core/rmem_default")
    rmem_default = rmem.read_text()
    rmem.write_text(str(4 << 20))
    daemon = None
    try:
        try:
            daemon = Proc(tmp_path, "daemon", "hil.cli.main", "run", "--bus", "vcan", "--lockstep", "--duration", "2")
            listener.wait(lambda s: True, 120, daemon, "the daemon's first ControllerStatus")
        finally:
            rmem.write_text(rmem_default)
        # with the recorded timestamps: the pace of the lock-step run, which the daemon kept up with
        player = subprocess.run(["canplayer", "-I", str(trace), "vcan0=vcan0"], capture_output=True, text=True,
                                timeout=300)
        assert player.returncode == 0, player.stderr
        rc = daemon.proc.wait(timeout=120)   # --duration 2 ends at the same encoder frame as the original
    finally:
        listener.close()
        if daemon is not None:
            daemon.kill()
    s = daemon.summary()
    print("\nreplay:", json.dumps({k: s[k] for k in ("frames", "tx_errors", "rx_errors", "duration_s", "wall_s",
                                                     "missed_samples", "commands_sha256")}),
          "original:", json.dumps({k: demo[k] for k in ("frames", "duration_s", "commands_sha256")}))
    assert rc == 0 and s["faults"] == [], daemon.stderr[-3000:]
    assert s["frames"]["received"]["EncoderPosition"] == n_enc
    assert s["frames"]["received"]["CylinderPressures"] == n_pres
    assert s["frames"]["rejected"] == {}
    # one command per encoder frame (the last one of a --duration run is already zero and disabled, so
    # no zero command at shutdown), exactly as many as in the original run
    assert s["frames"]["sent"]["ValveCommand"] == demo["frames"]["sent"]["ValveCommand"]
    assert n_enc <= s["frames"]["sent"]["ValveCommand"] <= n_enc + 1
    assert s["missed_samples"] == 0
    # the core is deterministic given the same frames: every command payload, bit for bit
    assert s["commands_sha256"] == demo["commands_sha256"]
    assert s["duration_s"] == demo["duration_s"]
    assert_no_traceback(daemon)


# ------------------------------------------------ 2. cangen flood, lock-step

def test_flood_of_foreign_frames_does_not_disturb_a_lockstep_demo(tmp_path):
    """Three flooders for the whole demo; the kernel's receive filters drop them (but for a few at start-up).

    cangen cannot draw random IDs from a range, and random standard IDs hit one of
    the five DBC IDs 5 times in 2048: over a ~40 s demo at ~1 kHz that is ~100
    frames on our IDs, which the codecs reject (CRC/DLC) and which latch an
    e2e_errors fault when 5 land within 1 s - the correct response, checked on
    its own in test_forged_sensor_frames_are_rejected_and_latch_e2e_errors.  So
    here: cangen with random *extended* IDs (our filters carry CAN_EFF_FLAG in
    the mask: no 29-bit frame passes), cangen on the fixed foreign ID 0x7FF with
    random lengths and data, and canplayer looping random standard IDs with the
    DBC's five IDs left out.
    """
    rng = random.Random(20240611)
    ids = [i for i in range(0x800) if i not in DBC_IDS]
    foreign = tmp_path / "foreign.log"
    foreign.write_text("".join(
        f"({k * 0.001:.6f}) vcan0 {rng.choice(ids):03X}#{rng.randbytes(rng.randint(0, 8)).hex().upper()}\n"
        for k in range(5000)))
    # ~1.3 kHz each from the cangens (-g 1 -c 2: two frames per 1 ms gap, the VM's timers stretch it),
    # 1 kHz from canplayer (the file's timestamps; -t would ignore -g and send as fast as it can)
    floods = [
        ["cangen", "vcan0", "-g", "1", "-c", "2", "-e", "-I", "r", "-L", "r", "-D", "r"],
        ["cangen", "vcan0", "-g", "1", "-c", "2", "-I", "7FF", "-L", "r", "-D", "r"],
        ["canplayer", "-I", str(foreign), "-l", "i", "vcan0=vcan0"],
    ]
    golden, golden_args = golden_lockstep()  # the experiment of the golden trace: its commands are known
    before = tx_packets()
    t0 = time.monotonic()
    flooders = [subprocess.Popen(f, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for f in floods]
    try:
        demo = demo_json(*golden_args, "--bus", "vcan", timeout=900)
        running = [f.poll() is None for f in flooders]
    finally:
        codes = [stop(f, signal.SIGINT) for f in flooders]
    wall = time.monotonic() - t0
    assert running == [True] * 3, [(f.args, c, f.stderr.read()) for f, c in zip(flooders, codes)]
    own = sum(demo["frames"]["sent"].values()) + sum(demo["emulator"]["frames"]["sent"].values())
    flood = tx_packets() - before - own
    print(f"\nflood: {flood} foreign frames in {wall:.1f} s ({flood / wall:.0f}/s) around {own} of the demo")
    assert flood / wall >= 1000, "the flood was too thin to show anything"

    assert demo["exit_status"] == {"daemon": 0, "emulator": 0} and demo["faults"] == []
    # not one bit of the closed loop changed: the commands of the golden trace's run without a flood
    assert demo["commands_sha256"] == golden["result"]["commands_sha256"]
    # The kernel filtered the flood: no frame counted against a message of ours (no id_type, crc, dlc, ...),
    # and none between bind() and CAN_RAW_FILTER either (open_bus drains that window).
    leaked = {"daemon": demo["frames"]["rejected"], "emulator": demo["emulator"]["frames"]["rejected"]}
    assert leaked == {"daemon": {}, "emulator": {}}, leaked
    assert sum(demo["frames_lost"].values()) == 0 and demo["missed_samples"] == 0
    print(f"flood demo: loop {demo['wall_s']:.1f} s, emulator resends {demo['emulator']['resends']}")


def test_open_bus_filters_hold_from_the_first_frame():
    from hil.transport.bus import open_bus
    flood = subprocess.Popen(["cangen", "vcan0", "-g", "0", "-I", "7FF", "-L", "8", "-D", "r"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    leaked = []
    try:
        time.sleep(0.3)
        for _ in range(10):
            bus = open_bus({"interface": "socketcan", "channel": "vcan0"}, [(ENC, False), (PRES, False)])
            try:
                got = []
                while (m := bus.recv(0.0)) is not None:
                    got.append(m)
                leaked.append(len(got))
                assert all(m.arbitration_id == 0x7FF for m in got)
            finally:
                bus.shutdown()
    finally:
        stop(flood, signal.SIGINT)
    assert sum(leaked) == 0, f"frames with ID 0x7FF through a 0x110/0x111 filter, per open: {leaked}"


# ------------------------------- 4, 5, 2b. one daemon, frames from outside

FOREIGN_FRAMES = [       # cansend text; none is delivered to the daemon, whose filters are 0x110/0x111/0x200 SFF
    "7FF#0102030405060708",   # unknown ID
    "7FF#R",                  # remote frame on an unknown ID
    "123#DEADBEEF",
    "12345678#00",            # extended
    "00000110#0011223344556677",   # extended frame with the number of EncoderPosition: id_type if delivered
    "100#FFFFFFFFFFFFFFFF",   # ValveCommand: in the DBC, not read by the daemon
    "210#FFFFFFFFFFFFFFFF",   # ControllerStatus: the daemon's own ID
]
WITNESSED = [(0x7FF, False), (0x123, False), (0x12345678, True), (ENC, True), (CMD, False)]


@pytest.fixture(scope="module")
def probed_daemon(tmp_path_factory):
    """A lock-step daemon without emulator, fed by can-utils and python-can; its summary and what was sent.

    Order: foreign frames (cansend), two error frames (python-can, cansend), a remote
    frame on 0x110, 20 forged 0x110 frames (cangen, random length and data) - these
    latch e2e_errors; then SIGTERM.  A config copy with startup_timeout_s 120 keeps
    the stale_encoder start-up fault (10 s without any encoder frame) out of the way
    on a slow VM.
    """
    tmp = tmp_path_factory.mktemp("probe")
    import yaml
    from hil.schema import load_yaml
    cfg = load_yaml(ROOT / "config" / "daemon.yaml")
    cfg["dbc"] = str(DBC)
    cfg["daemon"]["startup_timeout_s"] = 120.0
    (tmp / "daemon.yaml").write_text(yaml.safe_dump(cfg))
    out: dict = {}
    # a quiet bus first: a process of an earlier test still ending (a demo's emulator resending its last
    # instant) must not feed this daemon genuine sensor frames
    with socketcan() as quiet:
        end, last = time.monotonic() + 60, time.monotonic()
        while time.monotonic() < end and time.monotonic() - last < 1.0:
            if quiet.recv(0.2) is not None:
                last = time.monotonic()
    listener = StatusListener()
    witness = socketcan(*WITNESSED)
    daemon = Proc(tmp, "daemon", "hil.cli.main", "run", "--config", str(tmp / "daemon.yaml"), "--bus", "vcan",
                  "--lockstep", "--duration", "30")
    try:
        listener.wait(lambda s: s["LifecycleState"] == 1, 120, daemon, "the daemon inactive")
        for frame in FOREIGN_FRAMES:
            sh("cansend", "vcan0", frame)
        seen = []
        while (m := witness.recv(0.5)) is not None:
            seen.append(m)
        out["witnessed"] = seen
        # 5. error frames: the kernel takes them from userspace on vcan
        with socketcan() as bus:
            bus.send(can.Message(is_error_frame=True, arbitration_id=0x20000004, is_extended_id=False, dlc=8,
                                 data=bytes(8)))
        sh("cansend", "vcan0", "20000004#0000000000000000")
        out["error_frames_from_python_can"] = [m for m in (witness.recv(1.0), witness.recv(1.0)) if m is not None]
        # 2b. a remote frame and forged frames on EncoderPosition's ID
        sh("cansend", "vcan0", "110#R")
        forged = sh("cangen", "vcan0", "-I", "110", "-L", "r", "-D", "r", "-n", "20", "-g", "1", "-v")
        out["forged"] = [parse_canutils(line.split()[-1]) for line in forged.stdout.splitlines() if "#" in line]
        out["status_after"] = listener.wait(lambda s: s["LifecycleState"] == FAULT, 30, daemon,
                                            "the daemon's fault status")
        time.sleep(1.0)               # the daemon reads what is queued in well under a second
        out["alive"] = daemon.proc.poll() is None
        out["rc"] = daemon.stop(signal.SIGTERM)
    finally:
        listener.close()
        witness.shutdown()
        daemon.kill()
    out["summary"] = daemon.summary()
    out["stderr"] = daemon.stderr
    out["proc"] = daemon
    return out


def test_receive_filters_keep_foreign_ids_out_of_the_daemon(probed_daemon):
    s = probed_daemon["summary"]
    witnessed = probed_daemon["witnessed"]
    # they were on the bus (a second socket without our filters saw them) ...
    assert sorted((m.arbitration_id, m.is_extended_id, m.is_remote_frame) for m in witnessed) == sorted(
        (parse_canutils(f).arbitration_id, parse_canutils(f).is_extended_id, parse_canutils(f).is_remote_frame)
        for f in FOREIGN_FRAMES if not f.startswith("210#"))
    # ... and our codec would have counted them, had they been delivered ...
    would = Codec(DBC)
    for m in witnessed:
        would.decode(m)
    assert {k for k in would.rejected} >= {("unknown", "unknown_id"), ("unknown", "remote_frame"),
                                           ("EncoderPosition", "id_type")}
    # ... but the kernel filtered them: no unknown_id, no id_type, no remote frame of an unknown ID, and
    # the DBC messages the daemon does not read never arrived (its only "unknown" entry is the error frames)
    rejected = s["frames"]["rejected"]
    assert {k for k in rejected if k.startswith("unknown/")} == {"unknown/error_frame"}, rejected
    assert not [k for k in rejected if k.endswith("/id_type")], rejected
    assert s["frames"]["received"]["ValveCommand"] == 0 and s["frames"]["received"]["ControllerStatus"] == 0


def test_error_frames_from_userspace_reach_the_daemon_and_are_counted(probed_daemon):
    # the kernel accepts error frames from userspace on vcan (python-can's is_error_frame and cansend's
    # 20000004#...); CAN_RAW_FILTER does not apply to them, python-can's CAN_RAW_ERR_FILTER lets all in
    errs = probed_daemon["error_frames_from_python_can"]
    assert len(errs) == 2 and all(m.is_error_frame and m.arbitration_id == 0x004 for m in errs), errs
    codec = Codec(DBC)                       # unit check on the received can.Message objects
    assert [codec.decode(m) for m in errs] == [None, None]
    assert codec.rejected == {("unknown", "error_frame"): 2}
    s = probed_daemon["summary"]
    assert s["frames"]["rejected"]["unknown/error_frame"] == 2
    assert probed_daemon["alive"], "the daemon died"
    assert probed_daemon["rc"] == 1       # the fault latched by the forged frames, not a crash
    assert "Traceback" not in probed_daemon["stderr"], probed_daemon["stderr"][-4000:]
    # error frames do not count as E2E errors of a sensor: the only fault is the one of the forged frames
    assert [f["code"] for f in s["faults"]] == ["e2e_errors"], (s["faults"], s["frames"])


def test_forged_sensor_frames_are_rejected_and_latch_e2e_errors(probed_daemon):
    forged = probed_daemon["forged"]
    assert len(forged) == 20 and all(m.arbitration_id == ENC and not m.is_extended_id for m in forged)
    # what the codec makes of exactly these frames, in this order (a fresh codec, as the daemon's was)
    expected = Codec(DBC)
    for m in forged:
        expected.decode(m)
    want = {f"{n}/{r}": c for (n, r), c in expected.rejected.items()}
    want["EncoderPosition/remote_frame"] = 1      # 110#R: filters do not look at the RTR flag
    s = probed_daemon["summary"]
    got = {k: v for k, v in s["frames"]["rejected"].items() if k.startswith("EncoderPosition/")}
    assert got == want
    assert set(want) <= {"EncoderPosition/crc", "EncoderPosition/dlc", "EncoderPosition/range",
                         "EncoderPosition/remote_frame"}
    assert s["frames"]["received"]["EncoderPosition"] == expected.accepted["EncoderPosition"]
    # 5 rejected sensor frames within 1 s (daemon.e2e_fault_count / e2e_fault_window_s) latch the fault
    assert expected.rejected_total() + 1 >= 5
    assert [f["code"] for f in s["faults"]] == ["e2e_errors"], (s["faults"], s["frames"])
    assert probed_daemon["status_after"]["FaultCode"] == E2E_ERRORS


# ------------------------------------------------------ 6. full TX queue

@pytest.fixture
def refusing_vcan0():
    """vcan0 with a FIFO qdisc of length 0: every send fails with ENOBUFS (vcan itself never refuses)."""
    sh("tc", "qdisc", "add", "dev", "vcan0", "root", "pfifo", "limit", "0")
    try:
        yield
    finally:
        sh("tc", "qdisc", "del", "dev", "vcan0", "root", check=False)


def test_bus_runner_send_counts_and_drops_refused_frames_then_latches_bus_error(refusing_vcan0):
    from hil.process_config import load_daemon_config
    from hil.control import make_controller
    from hil.daemon.core import DaemonCore
    from hil.daemon.lifecycle import State
    from hil.daemon.runner import BusRunner

    cfg = load_daemon_config()
    cfg = replace(cfg, lockstep=False, daemon=replace(cfg.daemon, stale_timeout_s=0.2))
    core = DaemonCore(cfg, Codec(cfg.dbc_path), make_controller(cfg.controller))
    bus = socketcan(*core.receive_ids)
    try:
        runner = BusRunner(core, bus)
        core.start(time.perf_counter())
        with pytest.raises(can.CanOperationError) as refused:
            bus.send(core.status_message())
        assert refused.value.error_code == errno.ENOBUFS == 105
        assert "No buffer space available" in str(refused.value)

        t0 = time.perf_counter()
        for _ in range(10):
            runner._send(core.status_message(), None)           # counted and dropped, nothing raised
        quick = time.perf_counter() - t0 < core.stale_s
        assert runner.tx_errors == 10 and runner.sent == {}
        if quick:
            assert core.state is State.INACTIVE and core.lifecycle.faults == []

        sh("tc", "qdisc", "del", "dev", "vcan0", "root")
        runner._send(core.status_message(), None)               # accepted: ends the refusal streak
        assert runner.sent == {"ControllerStatus": 1}
        time.sleep(0.3)
        sh("tc", "qdisc", "add", "dev", "vcan0", "root", "pfifo", "limit", "0")
        runner._send(core.status_message(), None)               # a new streak: no fault yet
        assert core.lifecycle.faults == [] and runner.tx_errors == 11
        time.sleep(0.3)
        runner._send(core.status_message(), None)               # refused for longer than stale_s: bus_error
        assert core.state is State.FAULT
        (fault,) = core.lifecycle.faults
        assert fault.code.name == "BUS_ERROR"
        assert re.fullmatch(r"transmit refused for \d+\.\d ms: Failed to transmit: No buffer space available "
                            r"\[Error Code 105\]", fault.reason), fault.reason
    finally:
        bus.shutdown()


def test_daemon_on_a_bus_that_refuses_every_send_latches_bus_error(refusing_vcan0, tmp_path):
    """The whole daemon (real time: stale timeout 5 ms) on vcan0 whose qdisc drops every frame."""
    daemon = Proc(tmp_path, "daemon", "hil.cli.main", "run", "--bus", "vcan")
    try:
        daemon.wait_stderr(r"FAULT \w+", 120)
        time.sleep(1.0)               # it keeps running in fault, zero command every period, all refused
        assert daemon.proc.poll() is None
        rc = daemon.stop(signal.SIGTERM)
    finally:
        daemon.kill()
    s = daemon.summary()
    assert rc == 1
    (fault,) = s["faults"]
    assert fault["code"] == "bus_error"
    assert re.fullmatch(r"transmit refused for \d+\.\d ms: .*No buffer space available \[Error Code 105\]",
                        fault["reason"]), fault
    # refused sends are transmit errors only; the receive side saw no failure
    assert s["tx_errors"] >= 2 and s["frames"]["sent"] == {} and s["rx_errors"] == 0
    print(f"\nrefusing bus: tx_errors {s['tx_errors']}, rx_errors {s['rx_errors']}, fault at {fault['t_s']} s")
    assert daemon.stderr.count("transmit refused (") == 1   # one warning per refusal streak
    assert_no_traceback(daemon)


# ------------------------------------------------------ 7. link down mid-run

def test_link_down_mid_run_latches_a_fault(tmp_path):
    """`ip link set vcan0 down` once the daemon is active with the emulator (lock-step), then up again.

    Which fault depends on which system call meets the socket's pending ENETDOWN
    first (the kernel reports it once, then only sends fail):

    * the daemon's recv (it waits there most of the time; 6 of 7 runs here) ->
      bus_error "receive failed: ... Network is down" at once;
    * a send (command or status, the daemon was computing; 2 of 9 runs, host
      loaded) -> ENETDOWN on send means the interface is gone, not a full
      queue: bus_error "transmit failed, the interface is gone: ..." at once.
    """
    from hil.process_config import load_daemon_config
    stale_s = load_daemon_config().daemon.lockstep_stale_timeout_s
    listener = StatusListener()
    # the emulator first, listening before the daemon starts: a process takes 20-40 s to start in the VM, and a
    # daemon up first faults stale_encoder after its 10 s start-up timeout if the emulator is slower still
    ready = tmp_path / "emulator.ready"
    emulator = Proc(tmp_path, "emulator", "plant_emulator.cli", "--bus", "vcan", "--lockstep", "--case", "2",
                    "--ready-file", str(ready))
    for _ in range(3600):
        if ready.exists() or emulator.proc.poll() is not None:
            break
        time.sleep(0.05)
    assert ready.exists(), f"the emulator did not come up:\n{emulator.stderr[-3000:]}"
    daemon = Proc(tmp_path, "daemon", "hil.cli.main", "run", "--bus", "vcan", "--lockstep", "--duration", "60")
    try:
        try:
            listener.wait(lambda s: s["LifecycleState"] == ACTIVE, 180, daemon, "the daemon active")
            listener.wait(lambda s: s["LifecycleState"] == ACTIVE, 10, daemon, "the daemon still active")
        finally:
            listener.close()
        sh("ip", "link", "set", "vcan0", "down")
        t_down = time.monotonic()
        try:
            found = daemon.wait_stderr(r"FAULT (\w+)", stale_s + 60)
            t_fault = time.monotonic() - t_down
            emu_rc = emulator.proc.wait(timeout=60)
        finally:
            sh("ip", "link", "set", "vcan0", "up")
        time.sleep(0.5)  # the link is back: the daemon must stay latched until reset
        assert daemon.proc.poll() is None, "the daemon ended by itself"
        rc = daemon.stop(signal.SIGTERM)
    finally:
        daemon.kill()
        emulator.kill()
    s = daemon.summary()
    print(f"\nlink down: daemon fault {found.group(1)} after {t_fault:.2f} s; "
          f"tx_errors {s['tx_errors']} rx_errors {s['rx_errors']}")
    assert rc == 1
    (fault,) = s["faults"]
    assert fault["code"] == "bus_error", fault
    assert fault["reason"] in ("receive failed: Error receiving: Network is down [Error Code 100]",
                               "transmit failed, the interface is gone: Failed to transmit: Network is down "
                               "[Error Code 100]"), fault
    assert t_fault < 10.0  # at once, not after the 30 s lock-step stale timeout
    assert s["final_state"] == "finalized" and s["frames"]["received"]["EncoderPosition"] > 20
    assert s["state_at_stop"] == "fault"  # still latched with the interface up again
    # the emulator also meets ENETDOWN and stops with its bus-error status
    assert emu_rc == 3, emulator.stderr[-3000:]
    assert re.search(r"cannot (receive from|send on) the CAN bus: .*Network is down", emulator.stderr)
    assert emulator.summary()["steps"] > 20
    assert_no_traceback(daemon, emulator)
    # vcan0 is back: a frame goes round
    with socketcan((0x7FE, False)) as rx:
        sh("cansend", "vcan0", "7FE#01")
        assert rx.recv(5.0) is not None
