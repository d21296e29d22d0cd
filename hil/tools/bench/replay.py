"""Replay and report of a long trace: wall time and peak memory of `hil replay` and `hil report`.

Each command runs as a child process of its own, measured from outside (wall
clock, CPU time) and by itself (its peak resident memory, VmHWM), on the
tree it is run from and, with ``--baseline-rev REV``, side by side on a
snapshot of another revision (``git archive``), alternating, so both see the
same machine; each tree replays its golden trace once, unmeasured, first (a
snapshot's numba cache is empty).  ``--synthesize S`` first writes a trace of S seconds of
closed loop without a bus: the real emulator (plant_emulator.emulator, lock-step)
and the real daemon core answering each of its frames at once, recorded from
the daemon's side as `hil run --record` records (candump -L and its sidecar):
an hour of a rig in minutes, replayable bit-exact.

Examples::

    python -m hil.tools.bench.replay --synthesize 3600 --trace /tmp/hour.log
    python -m hil.tools.bench.replay --trace /tmp/big/run.log --report --baseline-rev 63bc26c
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import can

from hil.daemon.build import build_daemon, daemon_config
from hil.daemon.core import DaemonCore
from hil.jsonout import dumps
from hil.resources import DEFAULT_DAEMON_CONFIG, DEFAULT_EMULATOR_CONFIG
from hil.tools.bench.paired import median_with_ci
from hil.trace.recorder import TraceRecorder, daemon_run_meta, write_meta

__all__ = ["DirectBus", "measure", "synthesize"]

ROOT = Path(__file__).resolve().parents[3]
#: the daemon's answer comes this long after the frame it answers, in the synthetic trace's clock, s
ANSWER_AFTER_S = 50e-6


class DirectBus(can.BusABC):
    """The emulator's bus, wired straight to a daemon core in the same thread: every frame the emulator sends
    is stamped with the simulated clock, recorded as received and handed to the core; the core's answers
    (and its status frames, as the runner sends them) are recorded as sent and wait for the emulator's
    ``recv``.  Nothing leaves the process."""

    def __init__(self, core: DaemonCore, recorder: TraceRecorder, **kwargs: Any) -> None:
        super().__init__(channel="direct", **kwargs)
        self.core, self.recorder = core, recorder
        self.period_s = core.period_s
        self.status_every = max(1, round(core.cfg.daemon.status_period_s / self.period_s))
        self.start_s = self.now_s = core.start_s  # the epoch the recording starts at, s
        self.instants = 0
        self.commands = hashlib.sha256()
        self._to_emulator: list[can.Message] = []
        self._command_key = core.codec.key(core.command_message)
        self._answered = False
        self._answer(core.status_message(), self.now_s)  # lock-step starts when the controller's status arrives

    def _record(self, msg: can.Message, t_s: float, rx: bool) -> can.Message:
        """A copy of ``msg`` stamped ``t_s`` and with its direction, recorded (the recorder writes it later)."""
        frame = can.Message(timestamp=t_s, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                            data=bytes(msg.data), is_rx=rx)
        self.recorder.rx(frame)  # as given: TraceRecorder.tx would stamp it with the wall clock
        return frame

    def _answer(self, msg: can.Message | None, t_s: float) -> None:
        """A frame the daemon sends at ``t_s``: recorded, hashed when a command (a retransmission once, as the
        runner hashes), queued for the emulator."""
        if msg is None:
            return
        if (msg.arbitration_id, bool(msg.is_extended_id)) == self._command_key:
            if msg is self.core.retransmitted:
                self.core.retransmitted = None
            else:
                self.commands.update(bytes(msg.data))
            self._answered = True
        self._to_emulator.append(self._record(msg, t_s, rx=False))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        core = self.core
        if self._answered:  # the emulator's first frame after an answer: the next instant
            self._answered = False
            self.instants += 1
            self.now_s = round(self.start_s + self.instants * self.period_s, 6)  # what candump -L holds
        now = self.now_s
        command = core.on_frame(self._record(msg, now, rx=True), now)
        self._answer(command, now + ANSWER_AFTER_S)
        self._answer(core.on_tick(now), now + ANSWER_AFTER_S)
        if command is not None and self.instants % self.status_every == 0:
            self._answer(core.status_message(), now + 2 * ANSWER_AFTER_S)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self._to_emulator.pop(0) if self._to_emulator else None), False


def synthesize(path: Path, duration_s: float, *, controller: str = "ardsc", case: int = 2) -> dict[str, Any]:
    """Write a lock-step trace of ``duration_s`` of closed loop (and its sidecar) to ``path``; its summary."""
    from plant_emulator.config import load_emulator_config
    from plant_emulator.emulator import Emulator
    from hil.control.cases import disturbance_for_case

    cfg = daemon_config(DEFAULT_DAEMON_CONFIG, controller=controller, lockstep=True)
    core = build_daemon(cfg, duration_s=duration_s)
    core.start(round(time.time(), 6))
    emu_cfg = replace(load_emulator_config(DEFAULT_EMULATOR_CONFIG), lockstep=True)
    recorder = TraceRecorder(path)
    bus = DirectBus(core, recorder)
    emulator = Emulator(emu_cfg, bus=bus, disturbance=disturbance_for_case(case, emu_cfg.disturbance))
    wall0 = time.perf_counter()
    emulator.run(duration_s=duration_s)
    for msg in core.shutdown(bus.now_s):  # the runner's shutdown, recorded as it sends it
        bus._answer(msg, bus.now_s + ANSWER_AFTER_S)
    bus.shutdown()
    recorder.close()
    summary = core.summary() | {"commands_sha256": bus.commands.hexdigest(), "exit_status": 0}
    write_meta(path, daemon_run_meta(cfg, config_path=DEFAULT_DAEMON_CONFIG, duration_s=duration_s,
                                     summary=summary, frames=recorder.frames))
    return {"trace": str(path), "frames": recorder.frames, "closed_loop_s": duration_s,
            "wall_s": round(time.perf_counter() - wall0, 1), "steady": summary["steady"]}


#: run as the measured child: `hil ARGV`, then its own peak resident memory (VmHWM: the high-water mark of its
#: memory since exec) and that of the largest process it waited for (ru_maxrss of its children: the reader of
#: hil.trace.prefetch, a fork of it, whose shared pages count twice so) to the file ``sys.argv[1]``.  Measured
#: from outside, a child's rusage counts what it held as a fork of the parent before exec (this benchmark's numba
#: and all: 176 MB for a 41 MB replay)
_CHILD = ("import atexit, resource, runpy, sys; out = sys.argv.pop(1); "
          "atexit.register(lambda: open(out, 'w').write(next(line for line in open('/proc/self/status') "
          "if line.startswith('VmHWM')).split()[1] + ' ' + str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss))); "
          "sys.argv[0] = 'hil'; runpy.run_module('hil.cli.main', run_name='__main__')")


def measure(argv: list[str], *, tree: Path = ROOT) -> dict[str, Any]:
    """Run ``hil ARGV`` on the source tree ``tree``: wall and CPU s (its own and its reader's, hil.trace.prefetch;
    the CPU time is the steadier figure on a shared machine), peak RSS MB (the child's own high-water mark, and its
    reader's), exit status, its JSON."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    with tempfile.NamedTemporaryFile("r", suffix=".hwm") as hwm:
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-c", _CHILD, hwm.name, *argv], cwd=tree, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        out = proc.stdout.read()
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        line = hwm.read()
    peaks_kB = [int(v) for v in line.split()] if line else [None, None]
    try:
        result = json.loads(out)
    except ValueError:
        result = None
    return {"wall_s": round(wall, 2), "cpu_s": round(usage.ru_utime + usage.ru_stime, 2),
            "peak_rss_MB": round(peaks_kB[0] / 1024, 1) if peaks_kB[0] is not None else None,
            "reader_peak_rss_MB": round(peaks_kB[1] / 1024, 1) if peaks_kB[1] else None,
            "exit_status": proc.returncode, "result": result}


def _snapshot(rev: str, into: Path) -> Path:
    """A source tree of revision ``rev`` of this repository (git archive), for a side-by-side figure."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True, capture_output=True).stdout
    into.mkdir(parents=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m hil.tools.bench.replay", description=__doc__.split("\n\n")[0],
        epilog="examples:\n  python -m hil.tools.bench.replay --synthesize 3600 --trace /tmp/hour.log\n"
               "  python -m hil.tools.bench.replay --trace run.log --report --rev HEAD --baseline-rev 648b670",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trace", type=Path, required=True, metavar="FILE", help="the trace to replay (.log to synthesize)")
    p.add_argument("--synthesize", type=float, metavar="S", help="first write S seconds of closed loop to --trace")
    p.add_argument("--report", action="store_true", help="measure `hil report` too")
    p.add_argument("--baseline-rev", metavar="REV", help="measure a snapshot of this git revision side by side")
    p.add_argument("--rev", metavar="REV", help="measure a snapshot of this git revision instead of the working tree "
                                                "(a figure of a commit, whatever is being edited)")
    p.add_argument("--runs", type=int, default=1, help="runs of each measurement (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    out: dict[str, Any] = {}
    if args.synthesize:
        print(f"writing {args.synthesize:g} s of closed loop to {args.trace} ...", file=sys.stderr, flush=True)
        out["synthesized"] = synthesize(args.trace, args.synthesize)
        print(f"  {out['synthesized']['frames']} frames in {out['synthesized']['wall_s']} s", file=sys.stderr)
    commands = {"replay": ["replay", str(args.trace.resolve()), "--json"]}
    if args.report:
        png = Path(tempfile.gettempdir()) / f"bench-report-{os.getpid()}.png"
        commands["report"] = ["report", str(args.trace.resolve()), "--plot", str(png), "--json"]
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"this tree": ROOT} if not args.rev else {args.rev: _snapshot(args.rev, Path(tmp) / "rev")}
        if args.baseline_rev:
            trees[f"baseline {args.baseline_rev}"] = _snapshot(args.baseline_rev, Path(tmp) / "baseline")
        for label, tree in trees.items():  # once unmeasured: numba's cache beside a snapshot's sources filled
            golden = tree / "tests" / "data" / "lockstep_ardsc_case2.blf"
            if golden.is_file():
                print(f"warming up {label} ...", file=sys.stderr, flush=True)
                measure(["replay", str(golden)], tree=tree)
        for name, argv_ in commands.items():
            for run in range(args.runs):
                order = list(trees.items())
                for label, tree in order if run % 2 == 0 else order[::-1]:  # neither tree always first
                    print(f"{name} ({label}, run {run + 1}) ...", file=sys.stderr, flush=True)
                    # each tree with its own shipped config: an older snapshot refuses keys added since (the
                    # trace's sidecar names this tree's); the commands compared say whether the two agree
                    m = measure([*argv_, "--config", str(tree / "config" / "daemon.yaml")], tree=tree)
                    r = m.pop("result") or {}
                    m.update({k: r.get(k) for k in ("commands_compared", "mismatches")})
                    out.setdefault(name, {}).setdefault(label, []).append(m)
                    reader = f" (reader process {m['reader_peak_rss_MB']} MB)" if m["reader_peak_rss_MB"] else ""
                    print(f"  {m['wall_s']} s ({m['cpu_s']} s CPU), peak RSS {m['peak_rss_MB']} MB{reader}, "
                          f"exit {m['exit_status']}, "
                          f"{m['commands_compared']} commands compared, {m['mismatches']} mismatches",
                          file=sys.stderr, flush=True)
    if args.baseline_rev:
        for name, by_tree in [(k, v) for k, v in out.items() if k in commands]:
            (this, mine), (_, base) = by_tree.items()
            out.setdefault("speedup", {})[name] = speed = {
                k: round(statistics.median(b[k] for b in base) / statistics.median(m[k] for m in mine), 2)
                for k in ("wall_s", "cpu_s")}
            # each run of one tree beside the other's of the same round: the machine's drift cancels in a pair
            paired, low, high, coverage = median_with_ci([b["wall_s"] / m["wall_s"] for b, m in zip(base, mine)])
            speed["wall_paired"] = {"median": round(paired, 2), "ci": [round(low, 2), round(high, 2)],
                                    "ci_coverage": round(coverage, 3)}
            print(f"{name}: {this} is {speed['wall_s']}x as fast as baseline {args.baseline_rev} in wall time "
                  f"({speed['cpu_s']}x in CPU time; medians of {args.runs}); pair by pair {paired:.2f}x "
                  f"({100 * coverage:.0f} % CI {low:.2f}-{high:.2f}x)", file=sys.stderr)
    if args.json:
        print(dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
