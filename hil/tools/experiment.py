"""One bus experiment: the plant emulator and the daemon against it as two processes, their summaries.

`hil demo` and `hil bench` both run their closed loops over the bus through
:func:`run_pair`: start ``plant-emulator`` and wait until its bus is open
(``--ready-file``), start ``hil run`` for the given duration, wait for it
(stopping it when the emulator died or a wall-clock limit passed), then stop
the emulator with SIGTERM and read both JSON summaries and logs from the work
directory.  The network rule is the caller's: before anything starts it calls
:func:`enter_private_netns`, which re-executes the command inside a private
network namespace when the pair's bus is IP multicast (hil.transport.netns).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from hil.transport.bus import is_ip_multicast, resolve_profile
from hil.transport.netns import reexec_in_private_netns

__all__ = ["PairResult", "PairSpec", "enter_private_netns", "run_pair"]


def enter_private_netns(bus: str | None, configured: dict[str, Any]) -> None:
    """On an IP multicast bus (``bus``: the --bus profile, None: ``configured``, the config's) re-execute this
    command inside a private network namespace, unless it already runs in one: no datagram may leave the machine,
    and both processes of the pair inherit the namespace.  Does not return when it re-executes."""
    if is_ip_multicast(resolve_profile(bus, "--bus") if bus else configured):
        reexec_in_private_netns()


@dataclass(frozen=True)
class PairSpec:
    """What to run: the two config files and the options both processes get."""

    config: Path                   # daemon YAML
    plant_config: Path             # emulator YAML
    duration_s: float              # closed loop of the daemon (simulated seconds in lock-step)
    controller: str
    case: int = 2
    gains: str | None = None
    lockstep: bool = False
    bus: str | None = None         # a bus profile for both (--bus); None: as configured
    record: Path | None = None     # the daemon's --record
    wall_limit_s: float | None = None  # stop the daemon (SIGTERM) after this long; None: see limit_s
    faults: Path | None = None     # a fault scenario for the emulator (--faults)
    sequence: Path | None = None   # a test sequence the daemon follows (--sequence)

    @property
    def limit_s(self) -> float:
        """Wall-clock limit of the daemon before it is stopped (lock-step may be slow, e.g. in a VM).

        A daemon that latched a fault still ends at its ``--duration`` (closed-loop
        time keeps counting while latched); this limit is the backstop.
        """
        if self.wall_limit_s is not None:
            return self.wall_limit_s
        # lock-step: a TCG VM under a frame flood on a busy 2-core host ran 2.5 s in 346 s (60 + 40 s per s cut it)
        return (120.0 + 120.0 * self.duration_s) if self.lockstep else (30.0 + 2.0 * self.duration_s)


@dataclass
class PairResult:
    """Both processes' exit status, summary (None when missing) and stderr log."""

    dae_status: int
    emu_status: int
    daemon: dict | None
    emulator: dict | None
    logs: dict[str, str]
    #: the daemon was stopped at the wall-clock limit (s) before its --duration: the run is cut short
    cut_at_s: float | None = None

    @property
    def complete(self) -> bool:
        return self.daemon is not None and self.emulator is not None

    @property
    def exits(self) -> str:
        """How the two processes ended, for a line that says why a run is not to be trusted."""
        cut = ", stopped at the wall-clock limit" if self.cut_at_s is not None else ""
        return f"daemon exit {self.dae_status}, emulator exit {self.emu_status}{cut}"

    def write_logs(self, stream: TextIO, *, troubled_only: bool = False) -> None:
        """Each process's log under a header line; ``troubled_only``: only those with an ERROR or a traceback."""
        for name, text in self.logs.items():
            if not troubled_only or "ERROR" in text or "Traceback" in text:
                stream.write(f"--- {name} log ---\n{text}")


def run_pair(spec: PairSpec, workdir: Path, progress: Callable[[float], None]) -> PairResult:
    """Run the emulator and the daemon of ``spec`` once; files (summaries, logs) go to ``workdir``."""
    workdir.mkdir(parents=True, exist_ok=True)
    emu_json, dae_json = workdir / "emulator.json", workdir / "daemon.json"
    common = (["--lockstep"] if spec.lockstep else []) + (["--bus", spec.bus] if spec.bus else [])
    ready = workdir / "emulator.ready"
    ready.unlink(missing_ok=True)
    emu_cmd = [sys.executable, "-m", "plant_emulator.cli", "--config", str(spec.plant_config),
               "--case", str(spec.case), "--summary", str(emu_json), "--ready-file", str(ready), *common,
               *(["--faults", str(spec.faults)] if spec.faults else [])]
    dae_cmd = [sys.executable, "-m", "hil.cli.main", "run", "--config", str(spec.config),
               "--duration", str(spec.duration_s), "--summary", str(dae_json), "--controller", spec.controller,
               *(["--gains", spec.gains] if spec.gains else []),
               *(["--record", str(spec.record.resolve())] if spec.record else []),
               *(["--sequence", str(spec.sequence.resolve())] if spec.sequence else []), *common]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(workdir / "emulator.log", "w") as emu_log, open(workdir / "daemon.log", "w") as dae_log:
        emu = subprocess.Popen(emu_cmd, stdout=subprocess.DEVNULL, stderr=emu_log, env=env)
        _wait_ready(ready, emu)  # the emulator listens before the daemon's first frame
        dae = subprocess.Popen(dae_cmd, stdout=subprocess.DEVNULL, stderr=dae_log, env=env)
        dae_status, cut = _wait(dae, emu, spec.limit_s, spec.duration_s, progress)
        emu.send_signal(signal.SIGTERM)
        try:
            emu_status = emu.wait(timeout=20)
        except subprocess.TimeoutExpired:
            emu.kill()
            emu_status = emu.wait()
    logs = {name: (workdir / f"{name}.log").read_text() for name in ("emulator", "daemon")}
    daemon = json.loads(dae_json.read_text()) if dae_json.exists() else None
    emulator = json.loads(emu_json.read_text()) if emu_json.exists() else None
    return PairResult(dae_status, emu_status, daemon, emulator, logs, spec.limit_s if cut else None)


def _wait_ready(ready: Path, emu: subprocess.Popen, timeout_s: float = 120.0) -> None:
    end = time.monotonic() + timeout_s
    while not ready.exists() and emu.poll() is None and time.monotonic() < end:
        time.sleep(0.02)


def _wait(dae: subprocess.Popen, emu: subprocess.Popen, limit_s: float, duration_s: float,
          progress: Callable[[float], None]) -> tuple[int, bool]:
    """The daemon's exit status, and whether it was stopped at ``limit_s`` of wall time."""
    start = time.monotonic()
    emulator_gone_s: float | None = None
    stop_sent = False
    while True:
        try:
            status = dae.wait(timeout=0.25)
            progress(1.0)
            return status, False
        except subprocess.TimeoutExpired:
            pass
        elapsed = time.monotonic() - start
        progress(min(0.99, elapsed / max(duration_s, 1e-3)))
        if emu.poll() is not None:
            emulator_gone_s = elapsed if emulator_gone_s is None else emulator_gone_s
            # its stale watchdog had its time: the fault is in the summary.  One SIGTERM: the daemon may be
            # writing its summary already, and a stream of them only tests its handlers.
            if elapsed - emulator_gone_s > 1.0 and not stop_sent:
                dae.send_signal(signal.SIGTERM)
                stop_sent = True
        if elapsed > limit_s:
            dae.send_signal(signal.SIGTERM)
            try:
                return dae.wait(timeout=10), True
            except subprocess.TimeoutExpired:
                dae.kill()
                return dae.wait(), True
