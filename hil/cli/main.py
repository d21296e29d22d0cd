"""`hil`: entry point; each subcommand lives in its own module with add_parser() and run()."""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from hil.cli import bench_cmd, ctl_cmd, demo_cmd, doctor_cmd, monitor_cmd, replay_cmd, report_cmd, run_cmd, sim_cmd
from hil.schema import ConfigError

SUBCOMMANDS = (demo_cmd, sim_cmd, run_cmd, ctl_cmd, monitor_cmd, bench_cmd, doctor_cmd, replay_cmd, report_cmd)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="vccs-hil: hardware-in-the-loop control of a valve-controlled asymmetric cylinder over CAN.",
        epilog="examples:\n  hil demo                       # the daemon against the emulator, ARDSC case 2\n"
               "  hil sim --controller ardsc --case 2 --json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in SUBCOMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except ConfigError as exc:
        print(f"hil {args.command}: refusing to start: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
