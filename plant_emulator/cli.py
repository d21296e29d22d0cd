"""`plant-emulator`: the VCCS rig (plant, valve amplifier, sensors) as a separate process on the CAN bus.

Exit status: 0 stopped normally (SIGINT, SIGTERM or --duration), 2 bad
configuration, 3 bus error, 4 lock-step start-up timeout (no controller).
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil import jsonout
from hil import __version__
from hil.resources import DATA_ROOT
from hil.transport.bus import BusError, profile_names, resolve_profile
from hil.control.cases import CASES, disturbance_for_case
from hil.cli.output import print_json
from hil.realtime import apply_realtime, freeze_gc
from hil.schema import ConfigError
from hil.trace.recorder import TraceRecorder, check_record
from plant_emulator.config import DEFAULT_EMULATOR_CONFIG, EmulatorConfig, load_emulator_config
from plant_emulator.emulator import Emulator
from plant_emulator.loops import StartupTimeout
from plant_emulator.faults import Scenario, configured_scenario, load_scenario

__all__ = ["EPILOG", "EXIT_BUS", "EXIT_CONFIG", "EXIT_OK", "EXIT_STARTUP", "PROG", "build_parser", "configure",
           "main", "scenario"]

PROG = "plant-emulator"
EXIT_OK, EXIT_CONFIG, EXIT_BUS, EXIT_STARTUP = 0, 2, 3, 4

EPILOG = f"""\
examples:
  {PROG} --config config/emulator.yaml --case 2 -v
      real time, 1 kHz, on the configured bus (udp_multicast: inside a private network namespace)
  {PROG} --lockstep --duration 15 --json --summary emulator.json
      lock-step with `hil run`: one period per command, 15 s of simulated time
  {PROG} --faults config/faults/encoder_jump.yaml
      inject the scenario's faults on emulator time (docs/reliability.md); the summary lists them

  udp_multicast only inside a network namespace with loopback alone, e.g.
  unshare -n sh -c 'ip link set lo up; ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo; exec {PROG} ...'

exit status: 0 stopped (SIGINT/SIGTERM/--duration), 2 bad configuration, 3 bus error,
4 lock-step: no controller within emulator.startup_wait_s
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Emulate the valve-controlled cylinder rig on the CAN bus: publish CylinderPressures, "
                    "EncoderPosition and ValveStatus, follow ValveCommand.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"vccs-hil {__version__} (data: {DATA_ROOT})")
    p.add_argument("--config", type=Path, default=DEFAULT_EMULATOR_CONFIG, metavar="FILE",
                   help="emulator YAML file (default: the shipped config/emulator.yaml)")
    p.add_argument("--lockstep", action="store_true",
                   help="lock-step: advance one period per matching ValveCommand (overrides `lockstep:`)")
    p.add_argument("--case", type=int, choices=sorted(CASES),
                   help="1: no disturbance; 2: the configured disturbance (default: as configured)")
    p.add_argument("--bus", metavar="PROFILE",
                   help="bus profile: a name (" + ", ".join(profile_names()) + ") or a YAML file")
    p.add_argument("--seed", type=int, metavar="N", help="seed of the sensor noise (overrides `seed:`)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S seconds (simulated time in lock-step, wall time in real time)")
    p.add_argument("--json", action="store_true", help="print the run summary as one JSON object on stdout")
    p.add_argument("--summary", type=Path, metavar="FILE", help="write the run summary (JSON) to FILE")
    p.add_argument("--record", type=Path, metavar="FILE",
                   help="record every frame sent and received (.log .asc .blf .csv .trc .mf4, by suffix; python-can; "
                        ".mf4 needs vccs-hil[mf4])")
    p.add_argument("--faults", type=Path, metavar="FILE",
                   help="fault scenario YAML (docs/reliability.md); overrides the config's `faults:`")
    p.add_argument("--ready-file", type=Path, metavar="FILE",
                   help="create FILE once the bus is open (lets a launcher start the daemon after it)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
    return p


def scenario(args: argparse.Namespace, cfg: EmulatorConfig) -> Scenario | None:
    """The fault scenario: --faults FILE, else the config's ``faults:`` key; ConfigError when it is bad."""
    if args.faults is not None:
        return load_scenario(args.faults)
    return configured_scenario(cfg.faults, cfg.source)


def configure(args: argparse.Namespace) -> EmulatorConfig:
    """The config file with the command-line overrides applied; ConfigError on anything unusable."""
    cfg = load_emulator_config(args.config)
    changes: dict[str, Any] = {}
    if args.lockstep:
        changes["lockstep"] = True
    if args.seed is not None:
        if args.seed < 0:
            raise ConfigError("command line", "--seed", "an integer >= 0", args.seed)
        changes["seed"] = args.seed
    if args.bus is not None:
        cfg = cfg.with_bus(resolve_profile(args.bus, "command line", "--bus"), "command line", "--bus")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError("command line", "--duration", "a positive number of seconds", args.duration)
    if args.case is not None:
        changes["disturbance"] = disturbance_for_case(args.case, cfg.disturbance)
    return dataclasses.replace(cfg, **changes) if changes else cfg


class _StopOnSignal:
    """SIGINT/SIGTERM set the stop event (the loop ends at its next wake-up); old handlers restored on exit."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop
        self.received: int | None = None
        self._old: dict[int, Any] = {}

    def _handler(self, signum: int, _frame: Any) -> None:
        self.received = signum          # no logging here: the handler may interrupt a log call
        self.stop.set()

    def __enter__(self) -> _StopOnSignal:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _write_summary(summary: dict[str, Any], args: argparse.Namespace) -> None:
    if args.summary is not None:
        args.summary.parent.mkdir(parents=True, exist_ok=True)
        args.summary.write_text(jsonout.dumps(summary, indent=2) + "\n")
    if args.json:
        print_json(summary)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format=f"{PROG}: %(levelname)s: %(message)s")
    stop = threading.Event()
    try:
        if args.record is not None:
            check_record(args.record)
        cfg = configure(args)
        faults = scenario(args, cfg)
        codec = cfg.make_codec()
    except ConfigError as exc:
        print(f"{PROG}: refusing to start: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    # Real-time settings before the bus opens (mlockall and gc.freeze take milliseconds).
    realtime = apply_realtime(cfg.emulator.realtime)
    realtime["gc_frozen"] = freeze_gc(cfg.emulator.realtime)
    try:
        recorder = TraceRecorder(args.record) if args.record is not None else None
    except (ValueError, OSError) as exc:
        print(f"{PROG}: refusing to start: --record: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    with _StopOnSignal(stop) as signals:
        try:
            emulator = Emulator(cfg, codec=codec, stop=stop, recorder=recorder, faults=faults)
            emulator.realtime = realtime
        except ConfigError as exc:
            if recorder is not None:
                recorder.close()
            print(f"{PROG}: refusing to start: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        except BusError as exc:
            if recorder is not None:
                recorder.close()
            print(f"{PROG}: {exc}" if isinstance(exc, BusError) else f"{PROG}: refusing to start: {exc}",
                  file=sys.stderr)
            return EXIT_BUS if isinstance(exc, BusError) else EXIT_CONFIG
        status = EXIT_OK
        if args.ready_file is not None:
            args.ready_file.touch()
        try:
            emulator.run(duration_s=args.duration)
        except StartupTimeout as exc:
            print(f"{PROG}: {exc}", file=sys.stderr)
            status = EXIT_STARTUP
        except BusError as exc:
            print(f"{PROG}: {exc}", file=sys.stderr)
            status = EXIT_BUS
        finally:
            if recorder is not None:
                recorder.close()
    if signals.received is not None:
        logging.getLogger(__name__).info("stopped by %s", signal.Signals(signals.received).name)
    if emulator.summary is not None:
        _write_summary(emulator.summary, args)
    return status


if __name__ == "__main__":
    sys.exit(main())
