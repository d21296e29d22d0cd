"""`hil`: entry point; each subcommand lives in its own module with add_parser() and run().

A command line that names its subcommand imports that module alone: `hil run` does not load the
benchmark, the monitor's terminal UI or the report writer (a process start costs less, which counts
where many are started: the test suite, and the SocketCAN VM, where code runs 15-20x slower).
"""
from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from types import ModuleType

from hil import __version__, jit
from hil.resources import DATA_ROOT
from hil.schema import ConfigError

__all__ = ["PLAIN_KERNELS", "SUBCOMMANDS", "build_parser", "main"]

#: subcommand -> its module in hil.cli, in the order `hil --help` lists them
SUBCOMMANDS = {"demo": "demo_cmd", "sim": "sim_cmd", "run": "run_cmd", "ctl": "ctl_cmd", "monitor": "monitor_cmd",
               "bench": "bench_cmd", "doctor": "doctor_cmd", "replay": "replay_cmd", "report": "report_cmd",
               "recover": "recover_cmd", "test": "test_cmd", "campaign": "campaign_cmd"}


def _modules(names: Sequence[str]) -> list[ModuleType]:
    return [importlib.import_module(f"hil.cli.{SUBCOMMANDS[n]}") for n in names]


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every subcommand, or of ``command`` alone (a known name: the line names it)."""
    parser = argparse.ArgumentParser(
        prog="hil",
        description="vccs-hil: hardware-in-the-loop control of a valve-controlled asymmetric cylinder over CAN.",
        epilog="examples:\n  hil demo                       # the daemon against the emulator, ARDSC case 2\n"
               "  hil sim --controller ardsc --case 2 --json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"vccs-hil {__version__} (data: {DATA_ROOT})")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in _modules([command] if command in SUBCOMMANDS else list(SUBCOMMANDS)):
        module.add_parser(sub)
    return parser


#: subcommands that run the kernels too little to pay for compiling them (hil.jit.prefer_plain): they step the
#: law once per sample; numba and its cache would take 70 of their 110 MB, and its import more time than the
#: compiled law saves (a 200,000-frame replay: 11.2 s CPU plain, 11.9 s compiled, in paired runs)
PLAIN_KERNELS = ("replay", "report")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in PLAIN_KERNELS:
        jit.prefer_plain()  # before the subcommand's module makes its kernels
    args = build_parser(argv[0] if argv else None).parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except ConfigError as exc:
        print(f"hil {args.command}: refusing to start: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
