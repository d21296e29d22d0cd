"""`hil replay`: a recorded CAN trace through a fresh daemon core (no bus), commands compared; or onto a bus.

Exit status: 0 every command equal (and at least one compared), 1 a mismatch
(or nothing to compare), 2 an unreadable or damaged trace (or a bad config),
3 the bus cannot be opened (--to-bus).  Damage wins over a mismatch: a trace
cut short mismatches at its end, and the cut, not the core, is why; what was
read before the damage is still replayed and reported.  `hil report` exits 2
on the same damage (:mod:`hil.cli.report_cmd`).
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from hil.transport.bus import BusError, open_bus, profile_names, resolve_profile
from hil.cli.output import non_negative, positive, print_json, results_table
from hil.control import LAWS
from hil.trace.reader import FORMATS, TraceError, TraceStream
from hil.trace.replay import ReplayObserver, ReplayRun, run_core
from hil.trace.settings import replay_settings
from hil.trace.play import live_match, play_to_bus
from hil.trace.compare import result

__all__ = ["EXIT_BUS", "EXIT_MISMATCH", "EXIT_OK", "EXIT_UNREADABLE", "add_parser", "load", "load_or_say_why",
           "mismatch_text", "run", "say_problems", "text_report"]

EXIT_OK, EXIT_MISMATCH, EXIT_UNREADABLE, EXIT_BUS = 0, 1, 2, 3


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay", help="replay a recorded CAN trace through the daemon core and compare its commands",
        description="Feed the frames the daemon received in a recorded trace (" + " ".join(FORMATS) +
                    ", read with python-can) to a fresh daemon core - same codec, estimator and control law as "
                    "`hil run`, no bus - and compare every command it computes with the recorded ValveCommand "
                    "frames, in order: payload bytes equal, or SpoolCommand within --tolerance-V. Settings come "
                    "from the trace's sidecar TRACE.meta.json (written by `hil run --record`); flags override. "
                    "With --to-bus, play the received frames onto a bus in recorded time instead (like "
                    "canplayer) and compare the commands a live daemon sends back.",
        epilog="examples:\n  hil replay tests/data/lockstep_ardsc_case2.blf\n"
               "  hil replay run.log --json | jq .first_mismatch\n"
               "  hil replay run.asc --gains tuned          # what would the tuned gains have commanded?\n"
               "  hil replay run.log --to-bus --bus vcan --wait 10   # against a live `hil run --bus vcan`\n\n"
               "exit status:\n"
               "  0  every command equal (at least one compared)\n"
               "  1  a mismatch, or no command to compare\n"
               "  2  unreadable or damaged trace (e.g. its last line cut: one line on stderr names the file and\n"
               "     the line; what was read before it is still replayed), or a bad config; wins over 1\n"
               "  3  the bus cannot be opened (--to-bus)",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trace", type=Path, metavar="TRACE", help="recorded trace (" + " ".join(FORMATS) + ")")
    p.add_argument("--config", type=Path, metavar="FILE", help="daemon YAML (default: the sidecar's, else the shipped one)")
    p.add_argument("--controller", choices=LAWS, help="control law (default: the sidecar's)")
    p.add_argument("--gains", help="gain set in controller.gain_sets (default: the sidecar's)")
    p.add_argument("--lockstep", action=argparse.BooleanOptionalAction, default=None,
                   help="lock-step stale timeouts (default: the sidecar's)")
    p.add_argument("--duration", type=positive(), metavar="S", help="closed-loop seconds of the run (default: the sidecar's)")
    p.add_argument("--trigger", choices=("sensor", "timer"), help="control trigger (default: the sidecar's)")
    p.add_argument("--no-meta", action="store_true", help="ignore the sidecar TRACE.meta.json")
    p.add_argument("--tolerance-V", type=non_negative, default=0.0, metavar="V", dest="tolerance_V",
                   help="accept SpoolCommand within V volts (default 0: payload bytes equal)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--to-bus", action="store_true", help="play the received frames onto a bus in recorded time")
    p.add_argument("--bus", metavar="PROFILE",
                   help="bus for --to-bus: " + ", ".join(profile_names()) + ", or a YAML path (default: the config's)")
    p.add_argument("--wait", type=non_negative, default=0.0, metavar="S",
                   help="--to-bus: first wait up to S seconds for a daemon's ControllerStatus frame")
    p.add_argument("--rate", type=positive(), default=1.0, metavar="R",
                   help="--to-bus: playback speed, 1 = recorded time (default), 0.5 = half speed (a lock-step "
                        "recording runs as fast as the loop went; a loaded machine may not keep up)")
    p.set_defaults(run=run)


def load(args: argparse.Namespace,
         observer: ReplayObserver | None = None) -> tuple[ReplayRun | None, int, str | None]:
    """Read and replay the trace, streamed in bounded memory: (run, exit status so far, error message);
    ``observer`` (the report's series) is told of every frame as it passes."""
    try:
        settings = replay_settings(args.trace, config=args.config, controller=args.controller, gains=args.gains,
                                   lockstep=args.lockstep, duration_s=args.duration, trigger=args.trigger,
                                   use_meta=not args.no_meta)
        return run_core(TraceStream(args.trace), settings, tolerance_V=args.tolerance_V, keep=False,
                        observer=observer), EXIT_OK, None
    except TraceError as exc:
        return None, EXIT_UNREADABLE, str(exc)


def load_or_say_why(args: argparse.Namespace, prog: str, observer: ReplayObserver | None = None):
    """The replayed trace, or (None, exit status) after telling the user why it could not be read."""
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                        format=f"{prog}: %(levelname)s %(name)s (replayed core): %(message)s")
    replay, status, error = load(args, observer)
    if replay is None:
        if args.json:
            print_json({"trace": str(args.trace), "error": error, "exit_status": status})
        print(f"{prog}: {error}", file=sys.stderr)
    return replay, status


def say_problems(replay, out: dict, prog: str) -> None:
    """The replay's warnings and the trace's reading problems, on stderr."""
    for line in out["warnings"]:
        print(f"{prog}: warning: {line}", file=sys.stderr)
    for line in replay.trace.problem_messages():
        print(f"{prog}: {line}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    replay, status = load_or_say_why(args, "hil replay")
    if replay is None:
        return status
    out = result(replay, args.tolerance_V)
    if args.to_bus:
        bus_status = _to_bus(args, replay, out)
        if bus_status is not None:
            return bus_status
    check = out["live"] if args.to_bus else out
    if replay.trace.fatal_problems:
        status = EXIT_UNREADABLE
    elif check["mismatches"] or not check["commands_compared"]:
        status = EXIT_MISMATCH
    out["exit_status"] = status
    say_problems(replay, out, "hil replay")
    if args.json:
        print_json(out)
    else:
        print(text_report(out))
    return status


def _to_bus(args: argparse.Namespace, replay: ReplayRun, out: dict[str, Any]) -> int | None:
    try:
        profile = resolve_profile(args.bus, "--bus", "bus") if args.bus else replay.settings.cfg.bus
        core = replay.core
        listen = [core.codec.key(n) for n in (core.command_message, core.status_message_name) if n is not None]
        bus = open_bus(profile, listen)
    except BusError as exc:
        print(f"hil replay: {exc}", file=sys.stderr)
        return EXIT_BUS
    try:
        match = live_match(replay, args.tolerance_V)
        played = play_to_bus(replay, bus, match, wait_s=args.wait, rate=args.rate)
    finally:
        bus.shutdown()
    live = match.summary()
    live.update({"frames_sent": played.sent, "send_errors": played.send_errors,
                 "error_frames_not_sent": played.skipped_error_frames, "wall_s": played.wall_s,
                 "controller_seen": played.controller_seen, "rate": args.rate, "bus": profile})
    out["live"] = live
    if args.wait > 0 and not played.controller_seen:
        out["warnings"].append(f"no ControllerStatus frame within {args.wait:g} s: is a daemon running on the bus?")
    return None


def _signals(d: dict[str, Any] | None) -> str:
    """A decoded command frame: its signals by the DBC's names, in DBC units (whatever the signal map)."""
    if not d:
        return "(none)"
    if "error" in d:
        return f"undecodable ({d['error']}) data {d.get('data')}"
    values = ", ".join(f"{k} {v:g}" for k, v in d.items() if k != "data")
    return f"{values} (data {d['data']})"


def mismatch_text(m: dict[str, Any] | None, label: str = "replayed core") -> str:
    if m is None:
        return ""
    where = [f"command {m['command_index']}"]
    if m.get("position"):
        frame = f"frame {m['frame_index']}"
        where.append(frame if m["position"] == frame else f"{frame} ({m['position']})")
    if m.get("time_s") is not None:
        where.append(f"t = {m['time_s']:.6f} s into the trace")
    if m.get("t_control_s") is not None:
        where.append(f"control time {m['t_control_s']:.3f} s")
    lines = [f"first divergence at {', '.join(where)}: {m['reason']}",
             f"  recorded: {_signals(m.get('expected'))}",
             f"  {label}: {_signals(m.get('computed'))}"]
    if m.get("trigger_position"):
        lines.append(f"  computed on the received frame at {m['trigger_position']}")
    return "\n".join(lines)


def text_report(out: dict[str, Any]) -> str:
    s = out["settings"]
    frames = ", ".join(f"{n} {c}" for n, c in out["frames"].items() if c)
    lines = [f"{out['trace']}: {out['view']} view; {frames}",
             f"replayed with {s['controller']} / gains {s['gains']}, lockstep {s['lockstep']}, trigger {s['trigger']}, "
             f"duration {s['duration_s'] if s['duration_s'] is not None else 'until the trace ends'} "
             f"(config {s['config']})"]
    rejected = ", ".join(f"{k} {v}" for k, v in out["rejected"].items())
    if rejected:
        lines.append(f"rejected by the codec: {rejected}")
    if out["filtered"]:
        lines.append(f"not passed to the core: {out['filtered']} received frames the live receive filters drop")
    if out["gaps"]["count"]:
        lines.append(f"gaps in the recording: {out['gaps']['count']} (no frame for longer than the stale timeout; "
                     f"{out['gaps']['skipped_s']:g} s the watchdog clock jumped)")
    verdict = "bit-exact" if out["tolerance_V"] == 0 else f"within {out['tolerance_V']:g} V"
    lines.append(f"commands: {out['commands_recorded']} recorded, {out['commands_computed']} computed, "
                 f"{out['commands_compared']} compared, {out['mismatches']} mismatches"
                 + (f": {verdict}" if not out["mismatches"] and out["commands_compared"] else ""))
    if out["first_mismatch"]:
        lines.append(mismatch_text(out["first_mismatch"]))
    live = out.get("live")
    if live:
        lines.append(f"live daemon on the bus: {live['frames_sent']} frames played in {live['wall_s']:.2f} s, "
                     f"{live['commands_heard']} commands heard ({live['not_heard']} recorded ones not heard), "
                     f"{live['commands_compared']} compared, {live['mismatches']} mismatches")
        if live["first_mismatch"]:
            lines.append(mismatch_text(live["first_mismatch"], "live daemon"))
    for fault in out["faults"]:
        lines.append(f"replayed core: fault {fault['code']} at t={fault['t_s']:.3f} s: {fault['reason']}")
    if out["commands_compared"]:
        lines.append(results_table({**out, "case": "-"}))
    return "\n".join(lines)
