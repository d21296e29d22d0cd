"""`hil run`: the controller daemon on a CAN bus (emulator or rig: only the config differs)."""
from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from hil import jsonout
from hil.transport.bus import BusError, open_bus, profile_names
from hil.cli.output import positive, print_json, results_table
from hil.process_config import DaemonConfig
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.control import LAWS
from hil.daemon.operator_socket import ControlError, ControlServer
from hil.daemon.operator import ARGUMENTS, COMMANDS
from hil.daemon.runner import BusRunner
from hil.daemon import build
from hil.realtime import apply_realtime, freeze_gc
from hil.errors import ConfigError, TraceError
from hil.trace.mf4 import add_daemon_channels
from hil.trace.recorder import TraceRecorder, check_record, daemon_run_meta, write_meta

__all__ = ["add_daemon_options", "add_parser", "daemon_config", "run"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", help="run the controller daemon on the CAN bus",
        description="Run the controller daemon: read encoder and pressure frames, write valve commands. "
                    "Lifecycle unconfigured -> inactive (sensors checked, zero command) -> active -> fault "
                    "(latched, zero command). SIGINT/SIGTERM: zero and disable the valve, close the bus.",
        epilog="examples:\n  hil run --config config/daemon.yaml --duration 15 --json\n"
               "  hil run --bus vcan --lockstep --controller rc\n"
               "  hil run --bus can0            # a rig (see README, Deploy to a rig)\n"
               "  hil run --control-socket /tmp/hil.sock   # then: hil ctl --socket /tmp/hil.sock status",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_daemon_options(p)
    p.add_argument("--listen-only", action="store_true",
                   help="open the bus, decode and check the sensors, log them, and send nothing at all")
    p.add_argument("--control-socket", metavar="PATH",
                   help="operator control socket for `hil ctl` (AF_UNIX, mode 0660; default: daemon.control_socket; "
                        "'' for none)")
    p.add_argument("--json", action="store_true", help="print the run summary as one JSON object on stdout")
    p.add_argument("--summary", type=Path, metavar="FILE", help="write the run summary (JSON) to FILE")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output on stderr")
    p.set_defaults(run=run)


def add_daemon_options(p: argparse.ArgumentParser) -> None:
    """Options shared by `hil run` and `hil demo`."""
    p.add_argument("--config", type=Path, default=DEFAULT_DAEMON_CONFIG, help="daemon YAML (default: %(default)s)")
    p.add_argument("--controller", choices=LAWS, help="control law (default: controller.law)")
    p.add_argument("--gains", help="gain set in controller.gain_sets (default: controller.gains)")
    p.add_argument("--lockstep", action="store_true", help="lock-step with the emulator (deterministic)")
    p.add_argument("--bus", metavar="PROFILE", help="bus profile: " + ", ".join(profile_names()) + ", or a YAML path")
    p.add_argument("--duration", type=positive(), metavar="S",
                   help="seconds of closed loop, then stop (default: until signalled)")
    p.add_argument("--sequence", type=Path, metavar="FILE",
                   help="follow a test sequence (config/sequences/*.yaml; `hil test --lockstep` judges it) instead of "
                        "the config's trajectory: trajectory.profile of kind sequence")
    p.add_argument("--record", type=Path, metavar="FILE",
                   help="record every frame seen or sent (.log .asc .blf .csv ...; .mf4 adds the decoded channels x, "
                        "x_d, e, u, p1, p2, state: needs vccs-hil[mf4])")


def _add_channels(path: Path) -> None:
    """The physical channels beside the raw frames of a `hil run --record` .mf4 (hil.trace.mf4), once the loop has
    stopped; what keeps them from being the live run's is said on stderr."""
    try:
        added = add_daemon_channels(path)
    except (TraceError, ConfigError) as exc:
        print(f"hil run: {exc}", file=sys.stderr)
        return
    for line in added.problems:
        print(f"hil run: {line}", file=sys.stderr)
    c = added.comparison
    if c["commands_recorded"] and c["mismatches"]:
        print(f"hil run: {path}: the replay that made its physical channels differs from the run in {c['mismatches']} "
              f"of {c['commands_recorded']} commands: they are the replayed core's", file=sys.stderr)


def daemon_config(args: argparse.Namespace) -> DaemonConfig:
    """The daemon config with the command-line overrides applied."""
    return build.daemon_config(args.config, controller=args.controller, gains=args.gains, lockstep=args.lockstep,
                               listen_only=getattr(args, "listen_only", False),
                               control_socket=getattr(args, "control_socket", None), bus=args.bus,
                               sequence=args.sequence)


def run(args: argparse.Namespace) -> int:
    if args.record:
        check_record(args.record)
    cfg = daemon_config(args)
    quiet = logging.INFO if cfg.daemon.listen_only else logging.WARNING  # listen-only shows the sensors
    logging.basicConfig(level=quiet - 10 * args.verbose, stream=sys.stderr,
                        format="hil run: %(levelname)s %(name)s: %(message)s")
    core = build.build_daemon(cfg, duration_s=args.duration)
    try:
        recorder = TraceRecorder(args.record) if args.record else None
    except (ValueError, OSError) as exc:
        print(f"hil run: refusing to start: --record: {exc}", file=sys.stderr)
        return 2
    # Real-time settings before the bus opens: mlockall and gc.freeze take milliseconds,
    # and frames queued meanwhile would be stale on the first receive.
    realtime = apply_realtime(cfg.daemon.realtime)
    realtime["gc_frozen"] = freeze_gc(cfg.daemon.realtime)
    try:  # before the bus: a second daemon must not touch the bus at all
        control = ControlServer(cfg.daemon.control_socket, commands=COMMANDS, arguments=ARGUMENTS) \
            if cfg.daemon.control_socket else None
    except ControlError as exc:
        print(f"hil run: refusing to start: {exc}", file=sys.stderr)
        return 2
    try:
        bus = open_bus(cfg.bus, core.receive_ids)
    except BusError as exc:
        print(f"hil run: {exc}", file=sys.stderr)
        if control is not None:
            control.close()
        return 3
    runner = BusRunner(core, bus, recorder=recorder, realtime=realtime, control=control)
    # The loop stops on SIGINT/SIGTERM with its own handlers and restores these at its end: a signal while the
    # valve is already zeroed and the summary is being written (hil demo stops a daemon that is finishing)
    # must not kill the process before it says how the run went.  SIG_IGN, not a Python handler: the
    # interpreter's finalization puts Python handlers back to SIG_DFL, so a SIGTERM during a slow exit (a
    # TCG VM under a frame flood) killed the process with status -15 after its summary was written.
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)
    try:
        status = runner.run()
    finally:
        if control is not None:
            control.close()
    summary = runner.summary()
    summary["gains"] = cfg.controller.gains
    summary["lockstep"] = cfg.lockstep
    summary["exit_status"] = status
    if recorder is not None:  # the sidecar hil replay reproduces the run from
        write_meta(args.record, daemon_run_meta(cfg, config_path=args.config, duration_s=args.duration,
                                                summary=summary, frames=recorder.frames))
        if args.record.suffix.lower() == ".mf4":
            _add_channels(args.record)
    if args.summary:
        args.summary.write_text(jsonout.dumps(summary) + "\n")
    if args.json:
        print_json(summary)
    elif not args.summary:
        print(results_table({**summary, "case": "-"}))
    for fault in summary["faults"]:
        print(f"hil run: fault {fault['code']} at t={fault['t_s']:.3f} s: {fault['reason']}", file=sys.stderr)
    return status
