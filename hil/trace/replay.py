"""Replay a recorded CAN trace through a fresh DaemonCore and compare its commands with the recorded ones.

No bus, no clock: the frames the daemon received, in recorded order, go to
``DaemonCore.on_frame`` with their recorded timestamps as ``now_s`` - only
those its live receive filters pass (its receive IDs, and error frames):
others are counted as ``filtered``; the watchdog ``on_tick`` runs after every
frame and, between received frames, every ``min(period, stale timeout)`` as
the bus runner's receive timeout would wake it, while the trace shows time
passing: up to the stale timeout plus two ticks after the latest frame of
any direction.  A longer stretch without any frame is a *gap* in the
recording (the recorder or its machine stopped): the watchdog clock jumps
over it to the next frame, without computing the periods in between
(counted in ``gaps``, ``gap_s``).  At the end the runner's shutdown (zero,
disabled command when the run did not finish by itself) is applied.  Each command the core computes is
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
import json
import math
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
from hil.control import LAWS
from hil.errors import TraceError
from hil.trace.reader import Trace, meta_path, read_meta

__all__ = ["ReplaySettings", "ReplayRun", "Computed", "replay_settings", "classify", "controller_keys", "frame_counts",
           "run_core", "drained_samples"]

#: ticks of the watchdog past the latest frame of any direction before a silent stretch is a gap in the recording
GAP_TICKS = 2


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


def _is_duration(v: Any) -> bool:
    return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0)


#: what each sidecar key replay reads must hold: (test, what a person should have written)
_META_KEYS: dict[str, tuple[Any, str]] = {
    "config": (lambda v: isinstance(v, str), "a path"),
    "config_relative": (lambda v: isinstance(v, str), "a path"),
    "config_sha256": (lambda v: isinstance(v, str), "a sha256 hex digest"),
    "controller": (lambda v: v in LAWS, "one of " + ", ".join(LAWS)),
    "gains": (lambda v: isinstance(v, str), "the name of a gain set"),
    "lockstep": (lambda v: isinstance(v, bool), "true or false"),
    "duration_s": (_is_duration, "a finite number of seconds > 0, or null"),
    "trigger": (lambda v: v in ("sensor", "timer"), "sensor or timer"),
    "result": (lambda v: isinstance(v, dict) and all(isinstance(v.get(k, {}), dict) for k in ("steady", "total"))
               and isinstance(v.get("commands_sha256", ""), str), "the recorded run's summary (an object)"),
}


def checked_meta(meta: dict[str, Any], trace_path: Path) -> dict[str, Any]:
    """``meta`` when every key replay reads holds what `hil run --record` writes; else a TraceError naming the
    sidecar, the key and what it should hold (a hand-edited or foreign sidecar: one line, not a traceback)."""
    for key, (ok, expected) in _META_KEYS.items():
        if key in meta and not ok(meta[key]):
            got = json.dumps(meta[key])
            raise TraceError(meta_path(trace_path), f"key {key!r}",
                             f"expected {expected}, got {got[:60] + '...' if len(got) > 60 else got}")
    return meta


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
    meta = checked_meta(meta, trace_path) if meta else {}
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

def controller_keys(core: DaemonCore) -> tuple[tuple[int, bool], tuple[int, bool] | None]:
    """(ID, extended) of the daemon's command frame and of its status frame (None where the map has none)."""
    codec, status = core.codec, core.status_message_name
    return codec.key(core.command_message), codec.key(status) if status is not None else None


def classify(trace: Trace, core: DaemonCore) -> tuple[str, list[bool]]:
    """(view, received): per frame of the trace, whether the daemon received it (see the module doc)."""
    cmd_id, status_id = controller_keys(core)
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
    filtered: int = 0                   # received frames the live receive filters would not have passed
    gaps: int = 0                       # silent stretches the watchdog clock jumped (see the module doc)
    gap_s: float = 0.0                  # their time beyond the stale timeout and GAP_TICKS ticks, s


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

    passes = set(core.receive_ids)
    filtered = gaps = 0
    gap_s = 0.0
    horizon = core.stale_s + GAP_TICKS * tick
    last = seen = core.start_s  # the latest received frame (the ticks count from it); the latest of any kind
    next_tick = last + tick
    for i, msg in enumerate(frames):
        if core.finished:
            after_finish += received[i]
            continue
        now = msg.timestamp
        if not received[i] or (not msg.is_error_frame
                               and (msg.arbitration_id, bool(msg.is_extended_id)) not in passes):
            # a frame the daemon sent, or one its live receive filters drop before it reaches the process (no
            # wake-up there): it only shows that the recording went on
            filtered += received[i]
            seen = max(seen, now)
            continue
        if next_tick < now:  # the runner's receive timeout wakes on_tick while nothing arrives ...
            end = min(now, seen + horizon)
            while next_tick < end and not core.finished:
                emit(core.on_tick(next_tick), next_tick, None, "tick", False)
                next_tick += tick
            if next_tick < now:  # ... but beyond the horizon of the latest frame the recording has a gap
                gaps += 1
                gap_s += now - next_tick
                next_tick += math.ceil((now - next_tick) / tick) * tick
        seen = max(seen, now)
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
        if now >= last:
            last, next_tick = now, now + tick
    for msg in core.shutdown(last):  # the runner's shutdown: its commands are compared, its status frames not
        if (msg.arbitration_id, bool(msg.is_extended_id)) == cmd_key:
            emit(msg, last, None, "shutdown", False)
    return ReplayRun(trace, settings, core, view, received, computed, recorded, samples, after_finish, t0,
                     filtered, gaps, gap_s)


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


