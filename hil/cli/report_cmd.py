"""`hil report`: a recorded CAN trace as a picture (Fig. 4 panels, lifecycle, loop period, latency).

Exit status: 0 picture written, 2 unreadable or damaged trace (a damaged
trace still gets the picture of what could be read) or bad config.  A damaged
trace is 2 here as in `hil replay`, so both agree on the same file; a mismatch
is not (the picture shows it; `hil replay` is the check that exits 1).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from hil.cli.output import positive, print_json
from hil.cli.replay_cmd import EXIT_UNREADABLE, load_or_say_why, say_problems
from hil.control import LAWS
from hil.trace.reader import FORMATS
from hil.trace.compare import result

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report", help="draw a recorded CAN trace: tracking, command, pressures, lifecycle, timing",
        description="Draw one PNG of a recorded trace (" + " ".join(FORMATS) + "): position and reference [m], "
                    "tracking error [mm], valve command [V] and pressures [bar] as in the paper's Fig. 4, the "
                    "controller's lifecycle state, and histograms of the loop period (encoder frame "
                    "inter-arrival, ms) and of frame-to-command latency (us). The reference comes from replaying "
                    "the trace through the daemon core (see `hil replay`); settings from the sidecar, flags override.",
        epilog="example:\n  hil report tests/data/lockstep_ardsc_case2.blf --plot ardsc.png --json\n\n"
               "exit status:\n"
               "  0  picture written (mismatches too: they are drawn; `hil replay` exits 1 on them)\n"
               "  2  unreadable or damaged trace (e.g. its last line cut: one line on stderr names the file and\n"
               "     the line; the picture of what was read before it is still written), or a bad config;\n"
               "     `hil replay` exits 2 on the same file",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trace", type=Path, metavar="TRACE", help="recorded trace")
    p.add_argument("--plot", type=Path, metavar="FILE.png", required=True, help="write the picture here")
    p.add_argument("--json", action="store_true", help="print one JSON object (replay verdict, metrics, timing)")
    p.add_argument("--config", type=Path, metavar="FILE", help="daemon YAML (default: the sidecar's)")
    p.add_argument("--controller", choices=LAWS, help="control law (default: the sidecar's)")
    p.add_argument("--gains", help="gain set (default: the sidecar's)")
    p.add_argument("--lockstep", action=argparse.BooleanOptionalAction, default=None)
    p.add_argument("--duration", type=positive(), metavar="S")
    p.add_argument("--trigger", choices=("sensor", "timer"))
    p.add_argument("--no-meta", action="store_true", help="ignore the sidecar TRACE.meta.json")
    p.set_defaults(run=run, tolerance_V=0.0)


def run(args: argparse.Namespace) -> int:
    from hil.trace.report import plot_report, report_summary
    from hil.trace.report_data import ReportSeries

    gathered = ReportSeries()
    replay, status = load_or_say_why(args, "hil report", observer=gathered)
    if replay is None:
        return status
    out = result(replay, 0.0)
    data = gathered.finish()
    path = plot_report(replay, out, args.plot, data)
    summary = report_summary(data, out)
    summary["plot"] = str(path)
    status = EXIT_UNREADABLE if replay.trace.fatal_problems else 0
    summary["exit_status"] = status
    say_problems(replay, out, "hil report")
    if args.json:
        print_json(summary)
    else:
        lat, per = summary["latency_us"], summary["loop_period_ms"]
        period = f"p50 {per['p50']:.3f} ms, p99 {per['p99']:.3f} ms" if per["n"] else "n/a"
        latency = f"p50 {lat['p50']:.0f} us, p99 {lat['p99']:.0f} us ({lat['n']} pairs)" if lat["n"] else "n/a"
        print(f"wrote {path}: {summary['commands_compared']} commands compared, {summary['mismatches']} "
              f"mismatches; loop period {period}; frame-to-command latency {latency}")
    return status
