"""Replay a recorded CAN trace through a fresh DaemonCore and compare its commands with the recorded ones.

No bus, no clock: the frames the daemon received, in recorded order, go to
``DaemonCore.on_frame`` with their recorded timestamps as ``now_s``; the
watchdog ``on_tick`` runs after every frame and, across gaps in the trace,
every ``min(period, stale timeout)`` as the bus runner's receive timeout would
wake it; at the end the runner's shutdown (zero, disabled command when the
run did not finish by itself) is applied.  Each command the core computes is
compared, in order, with the recorded ValveCommand frames: payload bytes
equal (bit-exact) by default, or SpoolCommand within a tolerance (Enable and
EncoderCounterEcho still equal).

The core's reference time base is the encoder alive-counter count, not the
clock, so a lock-step run of this project replays bit-exactly; a real-time
run does too unless a watchdog or a timer-trigger deadline fell differently.
Where the live daemon was not scheduled and drained its socket (hil.daemon.runner),
it stepped on every queued sample but sent only the newest one's command: in
a trace with directions that shows as received encoder frames with no sent
command between them, and the replayed core supersedes the same commands.

Which frames the daemon received (the trace's *view*):

* ``daemon``: a trace with direction flags recorded by `hil run` - received
  frames are ``is_rx``;
* ``emulator``: a trace recorded by `plant-emulator --record` (ValveCommand
  frames received, sensor frames sent) - the daemon received what the
  emulator sent;
* ``ids``: no direction in the file (``.csv``, ``.db``, candump without T/R):
  the controller's own IDs (ValveCommand, ControllerStatus) count as sent,
  every other frame as received.
"""
from __future__ import annotations

import hashlib
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import can

from hil.codec import Codec
from hil.process_config import DaemonConfig
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.daemon.core import DaemonCore
from hil.daemon.build import build_daemon, daemon_config
from hil.trace.reader import Trace, read_meta

MAX_GAP_TICKS = 200_000  # watchdog ticks simulated across one gap in the trace, at most


# ------------------------------------------------------------------ settings

@dataclass
class ReplaySettings:
    """What the replayed daemon runs with, and where each setting came from."""

    cfg: DaemonConfig
    config_path: Path
    duration_s: float | None
    trigger: str
    sources: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)   # the sidecar as read ({} when none or not used)

    def as_dict(self) -> dict[str, Any]:
        c = self.cfg.controller
        return {"controller": c.law, "gains": c.gains, "lockstep": self.cfg.lockstep, "duration_s": self.duration_s,
                "trigger": self.trigger, "config": str(self.config_path), "sources": dict(self.sources)}


def _sha256(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _meta_config(trace_path: Path, meta: dict[str, Any]) -> Path | None:
    for key, base in (("config_relative", trace_path.resolve().parent), ("config", None)):
        value = meta.get(key)
        if value:
            path = (base / value) if base is not None else Path(value)
            if path.is_file():
                return path
    return None


def replay_settings(trace_path: str | Path, *, config: Path | None = None, controller: str | None = None,
                    gains: str | None = None, lockstep: bool | None = None, duration_s: float | None = None,
                    trigger: str | None = None, use_meta: bool = True) -> ReplaySettings:
    """The daemon config for replaying ``trace_path``: its sidecar by default, arguments override.

    Uses `hil run`'s own config handling (:func:`hil.daemon.build.daemon_config`); a
    ConfigError (bad file, unknown gain set) propagates.
    """
    trace_path = Path(trace_path)
    meta = read_meta(trace_path) if use_meta else None
    meta = meta or {}
    sources: dict[str, str] = {}
    warnings: list[str] = []

    def pick(name: str, flag: Any, from_meta: Any) -> Any:
        if flag is not None:
            sources[name] = "command line"
            return flag
        if from_meta is not None:
            sources[name] = "sidecar"
            return from_meta
        sources[name] = "config"
        return None

    if config is not None:
        config_path, sources["config"] = Path(config), "command line"
    else:
        found = _meta_config(trace_path, meta) if meta else None
        if found is not None:
            config_path, sources["config"] = found, "sidecar"
        else:
            config_path, sources["config"] = DEFAULT_DAEMON_CONFIG, "default"
            if meta.get("config"):
                warnings.append(f"config {meta['config']} of the recording not found; using {DEFAULT_DAEMON_CONFIG}")
    if meta.get("config_sha256") and sources["config"] != "command line":
        if _sha256(Path(config_path)) != meta["config_sha256"]:
            warnings.append(f"{config_path} changed since the recording (sha256 differs): replay may diverge")
    law = pick("controller", controller, meta.get("controller"))
    gain_set = pick("gains", gains, meta.get("gains"))
    lock = pick("lockstep", lockstep, meta.get("lockstep"))
    duration = pick("duration_s", duration_s, meta.get("duration_s"))
    if duration is None and sources["duration_s"] != "command line":
        sources["duration_s"] = "sidecar" if "duration_s" in meta else "none"
    trig = pick("trigger", trigger, meta.get("trigger"))
    cfg = daemon_config(config_path, controller=law, gains=gain_set, lockstep=bool(lock))
    if lock is not None and bool(lock) != cfg.lockstep:
        cfg = replace(cfg, lockstep=bool(lock))
    if trig is not None and trig != cfg.daemon.trigger:
        cfg = replace(cfg, daemon=replace(cfg.daemon, trigger=trig))
    if not meta and use_meta:
        warnings.append(f"no sidecar {trace_path.name}.meta.json: settings from {config_path} (and the command line)")
    return ReplaySettings(cfg=cfg, config_path=Path(config_path).resolve(), duration_s=duration, trigger=cfg.daemon.trigger,
                          sources=sources, warnings=warnings, meta=meta)


# -------------------------------------------------------------- which frames

def _controller_keys(core: DaemonCore) -> tuple[tuple[int, bool], tuple[int, bool] | None]:
    """(ID, extended) of the daemon's command frame and of its status frame (None where the map has none)."""
    codec, status = core.codec, core.status_message_name
    return codec.key(core.command_message), codec.key(status) if status is not None else None


def classify(trace: Trace, core: DaemonCore) -> tuple[str, list[bool]]:
    """(view, received): per frame of the trace, whether the daemon received it (see the module doc)."""
    cmd_id, status_id = _controller_keys(core)
    ctrl = {cmd_id, status_id}

    def key(m: can.Message) -> tuple[int, bool]:
        return m.arbitration_id, bool(m.is_extended_id)

    frames = trace.frames
    if trace.has_direction:
        commands = [m for m in frames if not m.is_error_frame and key(m) == cmd_id]
        others_sent = any(not m.is_rx for m in frames if not m.is_error_frame and key(m) not in ctrl)
        if commands and all(m.is_rx for m in commands) and others_sent:
            return "emulator", [not m.is_rx for m in frames]
        return "daemon", [bool(m.is_rx) for m in frames]
    return "ids", [m.is_error_frame or key(m) not in ctrl for m in frames]


def frame_counts(trace: Trace, codec: Codec, received: list[bool]) -> dict[str, Any]:
    """Frames per message name (+ "unknown"), per direction, and the frame kinds the daemon refuses."""
    total: Counter[str] = Counter({n: 0 for n in codec.names})
    total["unknown"] = 0
    by_dir: dict[str, Counter[str]] = {"received": Counter(), "sent": Counter()}
    kinds: Counter[str] = Counter({"error": 0, "remote": 0, "fd": 0, "extended": 0})
    for msg, rx in zip(trace.frames, received):
        name = "unknown" if msg.is_error_frame else codec.name_of(msg.arbitration_id, bool(msg.is_extended_id))
        total[name] += 1
        by_dir["received" if rx else "sent"][name] += 1
        kinds["error"] += msg.is_error_frame
        kinds["remote"] += msg.is_remote_frame
        kinds["fd"] += msg.is_fd
        kinds["extended"] += bool(msg.is_extended_id) and not msg.is_error_frame
    return {"frames": dict(total), "frames_received": dict(by_dir["received"]), "frames_sent": dict(by_dir["sent"]),
            "frame_kinds": dict(kinds)}


# ------------------------------------------------------------------- replay

@dataclass
class Computed:
    """One command the replayed core produced."""

    data: bytes
    time_s: float                 # now_s given to the core (recorded timestamp)
    trigger_index: int | None     # trace index of the frame that triggered it (None: tick/shutdown)
    source: str                   # "frame", "tick", "deadline", "shutdown"
    active_index: int | None      # index into core.t_s of its control step, when active


@dataclass
class ReplayRun:
    """The replayed core and everything a comparison or a report needs."""

    trace: Trace
    settings: ReplaySettings
    core: DaemonCore
    view: str
    received: list[bool]
    computed: list[Computed]
    recorded: list[int]                 # trace indices of recorded ValveCommand frames (sent)
    samples: list[tuple[int, int, int]]  # accepted encoder frames: (trace index, index into core.t_s or -1, state)
    frames_after_finish: int
    t0: float                           # first timestamp of the trace (time origin of reports)


def run_core(trace: Trace, settings: ReplaySettings) -> ReplayRun:
    """Feed the trace's received frames to a fresh DaemonCore built as `hil run` builds it."""
    cfg = settings.cfg
    core = build_daemon(cfg, duration_s=settings.duration_s, keep_steps=True)
    codec = core.codec
    timer = core.trigger == "timer"
    view, received = classify(trace, core)
    cmd_key = codec.key(core.command_message)
    recorded = [i for i, (m, rx) in enumerate(zip(trace.frames, received))
                if not rx and not m.is_error_frame and (m.arbitration_id, bool(m.is_extended_id)) == cmd_key]
    frames = trace.frames
    t0 = min((m.timestamp for m in frames), default=0.0)
    core.start(frames[0].timestamp if frames else 0.0)
    tick = min(core.period_s, core.stale_s)
    computed: list[Computed] = []
    samples: list[tuple[int, int, int]] = []
    accepted = codec.accepted
    deadlines = sorted(frames[i].timestamp for i in recorded) if timer else []
    next_deadline = 0
    after_finish = 0
    drained = drained_samples(frames, received, codec.key(core.encoder_message), cmd_key) if view == "daemon" else set()

    def emit(cmd: can.Message | None, now: float, index: int | None, source: str, grew: bool) -> None:
        if cmd is not None:
            computed.append(Computed(bytes(cmd.data), now, index, source, len(core.t_s) - 1 if grew else None))

    last = core.start_s
    for i, msg in enumerate(frames):
        if not received[i]:
            continue
        if core.finished:
            after_finish += 1
            continue
        now = msg.timestamp
        if now - last > tick:  # the runner's receive timeout wakes on_tick across a silent gap
            t = last + tick
            for _ in range(MAX_GAP_TICKS):
                if t >= now or core.finished:
                    break
                emit(core.on_tick(t), t, None, "tick", False)
                t += tick
        while timer and next_deadline < len(deadlines) and deadlines[next_deadline] <= now:
            d = deadlines[next_deadline]
            next_deadline += 1
            n = len(core.t_s)
            emit(core.on_deadline(d), d, None, "deadline", len(core.t_s) > n)
        n_enc, n_steps = accepted.get(core.encoder_message, 0), len(core.t_s)
        cmd = core.on_frame(msg, now, i not in drained)
        grew = len(core.t_s) > n_steps
        emit(cmd, now, i, "frame", grew)
        if accepted.get(core.encoder_message, 0) > n_enc:
            samples.append((i, len(core.t_s) - 1 if grew else -1, int(core.state)))
        emit(core.on_tick(now), now, None, "tick", False)
        last = max(last, now)
    for msg in core.shutdown(last):  # the runner's shutdown: its commands are compared, its status frames not
        if (msg.arbitration_id, bool(msg.is_extended_id)) == cmd_key:
            emit(msg, last, None, "shutdown", False)
    return ReplayRun(trace, settings, core, view, received, computed, recorded, samples, after_finish, t0)


def drained_samples(frames: list[can.Message], received: list[bool], encoder_key: tuple[int, bool],
                    command_key: tuple[int, bool]) -> set[int]:
    """Trace indices of received encoder frames whose command the live daemon superseded: the next received
    encoder frame came before any sent command (it drained them from its socket after a stall).  Empty for a
    trace without sent commands (listen-only, or no directions)."""
    drained: set[int] = set()
    pending: int | None = None
    sent_any = False
    for i, msg in enumerate(frames):
        if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:  # no data frame of the DBC's (the codec's view)
            continue
        key = (msg.arbitration_id, bool(msg.is_extended_id))
        if not received[i]:
            if key == command_key:
                pending, sent_any = None, True
        elif key == encoder_key:
            if pending is not None:
                drained.add(pending)
            pending = i
    return drained if sent_any else set()


# --------------------------------------------------------------- comparison

def _decode(core: DaemonCore, data: bytes) -> dict[str, float]:
    """A command payload's signals (the DBC's names, the CRC left out), or {"error": why}."""
    crc = core.signals.e2e.get(core.command_message)
    try:
        sig = core.codec.message(core.command_message).decode(bytes(data), decode_choices=False)
    except Exception as exc:  # noqa: BLE001 - a recorded frame may be anything
        return {"error": str(exc)}
    return {k: v for k, v in sig.items() if crc is None or k != crc.crc}


def _command_V(core: DaemonCore, sig: dict[str, float]) -> float:
    """The valve command of decoded command signals, in V."""
    v = core.signals.command.valve_V
    return v.to_si(sig[v.signal])


def _equal_within(core: DaemonCore, a: bytes, b: bytes, tolerance_V: float) -> bool:
    """Two command payloads alike but for at most ``tolerance_V`` of valve command (enable and echo equal)."""
    x, y = _decode(core, a), _decode(core, b)
    if "error" in x or "error" in y:
        return False
    flags = [k for k in (core.signals.command.enable, core.signals.command.encoder_counter_echo) if k is not None]
    return (all(x[f.signal] == y[f.signal] for f in flags)
            and abs(_command_V(core, x) - _command_V(core, y)) <= tolerance_V + 1e-12)


def compare(run: ReplayRun, tolerance_V: float = 0.0) -> dict[str, Any]:
    """commands_compared, mismatches and first_mismatch of a replay (tolerance 0: payload bytes equal)."""
    core = run.core
    frames = run.trace.frames
    rec, comp = run.recorded, run.computed
    n = min(len(rec), len(comp))
    mismatches = 0
    first: dict[str, Any] | None = None
    for k in range(max(len(rec), len(comp))):
        expected = bytes(frames[rec[k]].data) if k < len(rec) else None
        got = comp[k].data if k < len(comp) else None
        if expected is not None and got is not None:
            if expected == got:
                continue
            if tolerance_V > 0 and _equal_within(core, expected, got, tolerance_V):
                continue
        mismatches += 1
        if first is None:
            first = _mismatch(run, k, expected, got)
    return {"commands_recorded": len(rec), "commands_computed": len(comp), "commands_compared": n,
            "mismatches": mismatches, "first_mismatch": first, "tolerance_V": tolerance_V}


def _mismatch(run: ReplayRun, k: int, expected: bytes | None, got: bytes | None) -> dict[str, Any]:
    trace, core = run.trace, run.core
    out: dict[str, Any] = {"command_index": k}
    if expected is None:
        out["reason"] = f"the replayed core computed a command the trace does not have (trace has {len(run.recorded)})"
    elif got is None:
        out["reason"] = f"the trace has a command the replayed core did not compute (core computed {len(run.computed)})"
    else:
        out["reason"] = "payload differs"
    if expected is not None:
        index = run.recorded[k]
        msg = trace.frames[index]
        out.update({"frame_index": index, "position": trace.where(index), "time_s": msg.timestamp - run.t0,
                    "expected": {**_decode(core, expected), "data": expected.hex()}})
    else:
        out.update({"frame_index": None, "position": None, "expected": None})
    if got is not None:
        c = run.computed[k]
        out["computed"] = {**_decode(core, got), "data": got.hex()}
        out["computed_by"] = c.source
        if c.trigger_index is not None:
            out["trigger_frame_index"] = c.trigger_index
            out["trigger_position"] = trace.where(c.trigger_index)
        if c.active_index is not None:
            out["t_control_s"] = core.t_s[c.active_index]
        if expected is None:
            out["time_s"] = c.time_s - run.t0
    else:
        out["computed"] = None
    if expected is not None and got is not None:
        e, c2 = out["expected"], out["computed"]
        if "error" not in e and "error" not in c2:
            out["difference_V"] = _command_V(core, c2) - _command_V(core, e)
    return out


def result(run: ReplayRun, tolerance_V: float = 0.0) -> dict[str, Any]:
    """The JSON object of `hil replay --json` (without exit_status)."""
    core, codec, trace = run.core, run.core.codec, run.trace
    summary = core.summary()
    summary["gains"] = run.settings.cfg.controller.gains
    rejected: Counter[str] = Counter()
    for (_name, reason), count in codec.rejected.items():
        rejected[reason] += count
    sha = hashlib.sha256()
    for c in run.computed:
        sha.update(c.data)
    out: dict[str, Any] = {
        "trace": str(trace.path),
        "format": trace.suffix,
        "view": run.view,
        "settings": run.settings.as_dict(),
        **frame_counts(trace, codec, run.received),
        **compare(run, tolerance_V),
        "rejected": dict(rejected),
        "rejected_by_message": codec.rejected_counts(),
        "frames_after_finish": run.frames_after_finish,
        "timestamps": trace.timestamp_issues(run.received),
        "commands_sha256": sha.hexdigest(),
        "read_problems": [p.as_dict() for p in trace.problems],
        "warnings": list(run.settings.warnings),
    }
    for key in ("controller", "gains", "duration_s", "steady", "total", "u_max_V", "u_max_steady_V",
                "theta_hat_final", "final_state", "faults", "missed_samples"):
        out[key] = summary[key]
    recorded = run.settings.meta.get("result")
    if isinstance(recorded, dict):
        out["recorded_run"] = {
            "commands_sha256_equal": recorded.get("commands_sha256") == out["commands_sha256"],
            "metrics_equal": _bands_equal(recorded.get("steady"), out["steady"])
            and _bands_equal(recorded.get("total"), out["total"]),
        }
    return out


def _bands_equal(a: dict | None, b: dict | None) -> bool:
    if not a or not b:
        return False
    for key in ("e_min_mm", "e_max_mm", "e_rms_mm"):
        x, y = a.get(key), b.get(key)
        if x is None or y is None:
            return False
        if not (x == y or (math.isnan(x) and math.isnan(y))):
            return False
    return True


# --------------------------------------------------------------- to the bus

def played_frames(trace: Trace, received: list[bool], rate: float = 1.0) -> list[can.Message]:
    """Copies of the frames the daemon received, to send (error frames cannot be sent and are left out).

    ``rate`` < 1 stretches the recorded time (0.5: half speed).
    """
    out = []
    t0 = None
    for msg, rx in zip(trace.frames, received):
        if not rx or msg.is_error_frame:
            continue
        t0 = msg.timestamp if t0 is None else t0
        out.append(can.Message(timestamp=t0 + (msg.timestamp - t0) / rate, arbitration_id=msg.arbitration_id,
                               is_extended_id=bool(msg.is_extended_id), is_remote_frame=msg.is_remote_frame,
                               is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch,
                               error_state_indicator=msg.error_state_indicator, dlc=msg.dlc,
                               data=bytes(msg.data) if not msg.is_remote_frame else None, is_rx=False))
    return out


@dataclass
class PlayResult:
    sent: int = 0
    send_errors: int = 0
    skipped_error_frames: int = 0
    wall_s: float = 0.0
    controller_seen: bool = False
    commands: list[bytes] = field(default_factory=list)   # ValveCommand payloads heard while playing


def play_to_bus(trace: Trace, received: list[bool], bus: can.BusABC, core: DaemonCore, *, wait_s: float = 0.0,
                listen_s: float = 0.5, expected_commands: int | None = None, rate: float = 1.0,
                stop: threading.Event | None = None) -> PlayResult:
    """Send the received frames onto ``bus`` in recorded time (``can.MessageSync``), like canplayer.

    Meanwhile a thread collects the command frames a live daemon sends back
    (``core``, the replayed core, names them); ``wait_s`` > 0 first waits that
    long for its status frame.
    After the last frame, listens up to ``listen_s`` more (less once
    ``expected_commands`` have arrived).
    """
    stop = stop or threading.Event()
    res = PlayResult()
    res.skipped_error_frames = sum(1 for m, rx in zip(trace.frames, received) if rx and m.is_error_frame)
    frames = played_frames(trace, received, rate)
    cmd_key, status_key = _controller_keys(core)
    seen_status = threading.Event()
    done = threading.Event()

    def listen() -> None:
        while not done.is_set():
            try:
                msg = bus.recv(timeout=0.05)
            except (can.CanError, OSError, ValueError):
                time.sleep(0.05)
                continue
            if msg is None or msg.is_error_frame:
                continue
            key = (msg.arbitration_id, bool(msg.is_extended_id))
            if key == status_key:
                seen_status.set()
            elif key == cmd_key:
                res.commands.append(bytes(msg.data))

    listener = threading.Thread(target=listen, name="replay-listen", daemon=True)
    listener.start()
    try:
        if wait_s > 0:
            seen_status.wait(wait_s)
        res.controller_seen = seen_status.is_set()
        start = time.perf_counter()
        for msg in can.MessageSync(frames, timestamps=True, skip=5.0):
            if stop.is_set():
                break
            try:
                bus.send(msg)
                res.sent += 1
            except (can.CanError, OSError, ValueError):
                res.send_errors += 1
        res.wall_s = time.perf_counter() - start
        end = time.monotonic() + listen_s
        while time.monotonic() < end and not stop.is_set():
            if expected_commands is not None and len(res.commands) >= expected_commands:
                time.sleep(0.05)  # a shutdown command may follow
                break
            time.sleep(0.01)
    finally:
        done.set()
        listener.join(timeout=1.0)
    return res


def compare_live(run: ReplayRun, heard: list[bytes], tolerance_V: float = 0.0, window: int = 256) -> dict[str, Any]:
    """The recorded commands against those a live daemon sent, as heard on the bus.

    A listener may miss frames the daemon did send (a full socket buffer):
    the heard commands are matched, in order, as a subsequence of the
    recorded ones - a recorded command may go unheard (``not_heard``, at most
    ``window`` in a row), but every command heard must equal the next
    recorded one still unmatched, else it is a mismatch.  Any mismatch, or
    nothing heard, fails the check.
    """
    core = run.core
    frames = run.trace.frames
    expected = [bytes(frames[i].data) for i in run.recorded]

    def equal(a: bytes, b: bytes) -> bool:
        return a == b or (tolerance_V > 0 and _equal_within(core, a, b, tolerance_V))

    j = matched = mismatches = 0
    not_heard = 0
    first: dict[str, Any] | None = None
    for k, h in enumerate(heard):
        hit = next((j + d for d in range(window + 1) if j + d < len(expected) and equal(expected[j + d], h)), None)
        if hit is not None:
            not_heard += hit - j
            matched += 1
            j = hit + 1
            continue
        mismatches += 1
        if first is None:
            index = run.recorded[j] if j < len(expected) else None
            first = {"command_index": j, "heard_index": k,
                     "reason": "payload differs" if j < len(expected) else "more commands than the recording has",
                     "frame_index": index, "position": run.trace.where(index) if index is not None else None,
                     "time_s": frames[index].timestamp - run.t0 if index is not None else None,
                     "expected": {**_decode(core, expected[j]), "data": expected[j].hex()} if j < len(expected)
                     else None,
                     "computed": {**_decode(core, h), "data": h.hex()}}
        j += 1   # the heard command stands for the recorded one at j
    not_heard += max(0, len(expected) - j)
    return {"commands_recorded": len(expected), "commands_heard": len(heard), "commands_compared": matched + mismatches,
            "not_heard": not_heard, "mismatches": mismatches, "first_mismatch": first, "tolerance_V": tolerance_V}


__all__ = ["ReplaySettings", "ReplayRun", "replay_settings", "classify", "frame_counts", "run_core", "compare",
           "result", "played_frames", "play_to_bus", "compare_live"]
