"""Record every frame a process sees or sends, with python-can's writers (format by file suffix).

``.log`` (candump -L), ``.asc``, ``.blf``, ``.csv``, ``.trc``, ``.txt``: whatever ``can.Logger``
writes; and, where its optional dependency asammdf is installed (``vccs-hil[mf4]``), ``.mf4``: python-can's
layout, spooled while live and written with asammdf at close (:mod:`hil.trace.mf4_frames`).  Writing
happens on a background thread, so the control loop only pays for a queue put.
"""
from __future__ import annotations

import importlib.util
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any

import can
from hil import jsonout
from hil.config import SequenceProfile
from hil.errors import ConfigError, Raw
from hil.lazy_mf4 import MF4_INSTALL

__all__ = ["check_record", "daemon_run_meta", "TraceRecorder", "write_meta"]

_STOP = object()


def check_record(path: Path) -> None:
    """Refuse a ``--record`` file this installation cannot write before anything starts (hil demo would start the
    emulator, and only its daemon would find asammdf missing), or an .mf4 whose spool a killed recording left (it
    would be lost): a ConfigError naming the option, the file and what to do.  asammdf is looked for, not imported
    (0.74 s and ~140 MB: hil/lazy_mf4.py); the recording loads it to write the file."""
    if [s.lower() for s in path.suffixes[-2:]] == [".mf4", ".gz"]:
        raise ConfigError("command line", "--record", "an .mf4 file as it is (not gzipped; .log.gz or .asc.gz for a "
                                                      "compressed trace)", Raw(str(path)))
    if path.suffix.lower() != ".mf4":
        return
    if importlib.util.find_spec("asammdf") is None:
        raise ConfigError("command line", "--record", f"asammdf installed for an .mf4 recording ({MF4_INSTALL})",
                          Raw(f"{path}, and asammdf is not installed"))
    from hil.trace.mf4_frames import spool_path
    spool = spool_path(path)
    if spool.exists():
        raise ConfigError("command line", "--record", f"no spool of an earlier recording beside the file (`hil "
                          f"recover {path}` writes that recording from it)", Raw(f"{path}, and {spool} is there"))


class TraceRecorder:
    """Callable with a frame: ``rx`` frames as received, ``tx`` frames stamped now and marked as sent."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        check_record(self.path)
        if self.path.suffix.lower() == ".mf4":
            from hil.trace.mf4_frames import SpooledMF4
            self._writer: can.Listener = SpooledMF4(self.path)
        else:
            try:
                self._writer = can.Logger(str(self.path))
            except ValueError as exc:  # unknown suffix
                raise ValueError(f"{self.path}: cannot record this format: {exc}") from None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self.frames = 0
        self._thread = threading.Thread(target=self._drain, name="trace-recorder", daemon=True)
        self._thread.start()

    def rx(self, msg: can.Message) -> None:
        self._queue.put(msg)

    def tx(self, msg: can.Message) -> None:
        msg.timestamp = time.time()
        msg.is_rx = False
        self._queue.put(msg)

    def _drain(self) -> None:
        while True:
            msg = self._queue.get()
            if msg is _STOP:
                break
            self._writer.on_message_received(msg)
            self.frames += 1

    def close(self) -> None:
        self._queue.put(_STOP)
        self._thread.join()
        _let_sqlite_catch_up(self._writer)
        self._writer.stop()


def _let_sqlite_catch_up(writer: can.Listener, timeout_s: float = 30.0) -> None:
    """python-can 4.6's SqliteWriter.stop() writes one batch (~500 frames) of its backlog and drops the
    rest; let its own thread empty the backlog first."""
    if not isinstance(writer, can.SqliteWriter):
        return
    end = time.monotonic() + timeout_s
    while not writer.buffer.empty() and time.monotonic() < end:
        time.sleep(0.01)


def write_meta(trace: str | Path, meta: dict[str, Any]) -> Path:
    """Write ``TRACE.meta.json`` next to a recorded trace: what `hil replay` needs to reproduce the run.

    A ``config`` path in ``meta`` is stored as given and, as ``config_relative``,
    relative to the trace's directory, so a trace moved together with its
    config (a repository checkout elsewhere) still finds it.
    """
    trace = Path(trace)
    path = trace.with_name(trace.name + ".meta.json")
    meta = dict(meta)
    config = meta.get("config")
    if config:
        config = Path(config).resolve()
        meta["config"] = str(config)
        meta["config_relative"] = os.path.relpath(config, trace.resolve().parent)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(jsonout.dumps(meta, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
    return path


def _sha256(path: str | Path) -> str | None:
    import hashlib
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def daemon_run_meta(cfg: Any, *, config_path: str | Path, duration_s: float | None, summary: dict[str, Any],
                    frames: int) -> dict[str, Any]:
    """The sidecar of a `hil run --record` trace: the settings that reproduce the run, and what it gave."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        hil_version: str | None = version("vccs-hil")
    except PackageNotFoundError:
        hil_version = None
    return {
        "meta_version": 1,
        "role": "daemon",                       # whose view: received frames are the daemon's input
        "controller": cfg.controller.law,
        "gains": cfg.controller.gains,
        "lockstep": bool(cfg.lockstep),
        "duration_s": duration_s,               # None: ran until signalled
        "trigger": cfg.daemon.trigger,
        #: the run's trajectory a test sequence (`--sequence`, or the config's own): its file, for the replay
        "sequence": cfg.trajectory.profile.path if isinstance(cfg.trajectory.profile, SequenceProfile) else None,
        "tuning": summary.get("tuning") or [],  # gains changed live (hil ctl set): replay applies each at its step
        "config": str(config_path),
        "config_sha256": _sha256(config_path),
        "dbc_sha256": _sha256(cfg.dbc_path),
        "bus": cfg.bus,
        "frames_recorded": frames,
        "recorded_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "versions": {"vccs-hil": hil_version, "python-can": can.__version__},
        "result": {key: summary.get(key) for key in (
            "steady", "total", "duration_s", "final_state", "faults", "missed_samples", "commands_sha256",
            "exit_status", "u_max_V")} | {"frames": summary.get("frames")},
    }
