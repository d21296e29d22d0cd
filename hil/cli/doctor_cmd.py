"""`hil doctor`: can this machine hold the daemon's loop?  The check before a computer is trusted with a valve.

Measures (hil/tools/doctor.py, round_trip.py, machine.py) wake-up lateness at the configured period with the
config's own real-time settings, the bus round trip between two processes and the
machine facts behind both, and says in plain words whether the config's bounds
hold and what the machine would need otherwise.  On the IP multicast buses
(profiles udp_multicast, udp_multicast_stock) the command first re-executes itself
inside a private network namespace with loopback alone (network rule).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import cantools

from hil.tools import doctor
from hil.tools import round_trip as rtt
from hil.tools import machine as host
from hil.transport.bus import BusError, is_ip_multicast, only_loopback, resolve_profile
from hil.cli.output import Progress, positive, print_json
from hil.process_config import load_daemon_config
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.transport.netns import reexec_in_private_netns
from hil.realtime import realtime_applied

__all__ = ["add_parser", "run", "text_report"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "doctor", help="can this machine hold the daemon's loop? wake-up lateness, bus round trip, verdict",
        description="In the spirit of cyclictest, with the daemon config's own real-time settings applied "
                    "(SCHED_FIFO, mlockall, CPU affinity, gc freeze; restored afterwards): measure how late a loop "
                    "sleeping to absolute deadlines at controller.period_s wakes up (p50, p99, p99.9, max; counts "
                    "and rates beyond daemon.stale_timeout_s, daemon.stall_timeout_s, and "
                    "the valve amplifier's command timeout, daemon.valve_command_timeout_s), then the bus round "
                    "trip to a second process "
                    f"(pings on 0x{rtt.PING_ID:X}, echoes on 0x{rtt.ECHO_ID:X}; on a rig's bus they go on the "
                    "wire), and the machine facts (PREEMPT_RT, isolcpus, nohz_full, SCHED_FIFO and mlockall granted, "
                    "CPUs, a VM). The verdict says whether the config holds and which settings it would need "
                    "otherwise. Exit 0: it holds; 1: it does not (the verdict says why); 2: could not measure or a "
                    "bad config. The IP multicast buses run inside a private network namespace the command makes "
                    "for itself.",
        epilog="examples:\n  hil doctor                          # 10 s with config/daemon.yaml\n"
               "  hil doctor --duration 600 --json    # a longer run narrows the projected rate\n"
               "  hil doctor --config /etc/vccs-hil/daemon.yaml --plot lateness.png   # a rig's config\n"
               "  hil doctor --bus vcan               # the round trip on SocketCAN vcan0",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=DEFAULT_DAEMON_CONFIG, help="daemon YAML (default: %(default)s)")
    p.add_argument("--duration", type=positive(float), default=10.0, metavar="S",
                   help="seconds of wake-up measurement (default 10)")
    p.add_argument("--bus", metavar="PROFILE", help="bus profile of the round trip (default: the config's bus)")
    p.add_argument("--pings", type=positive(int), default=1000, metavar="K",
                   help="round-trip pings, one per period (default 1000)")
    p.add_argument("--json", action="store_true", help="print one JSON object (strict JSON: null, never NaN)")
    p.add_argument("--plot", type=Path, metavar="FILE.png", help="draw the lateness histogram with the bounds")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_daemon_config(args.config)  # a bad config is refused (exit 2) before anything is measured
    profile = resolve_profile(args.bus, "--bus") if args.bus else cfg.bus
    if is_ip_multicast(profile) and not only_loopback():
        reexec_in_private_netns()  # does not return
    taken = {m.frame_id for m in cantools.database.load_file(cfg.dbc_path).messages} & {rtt.PING_ID, rtt.ECHO_ID}
    if taken:
        ids = ", ".join(f"0x{i:X}" for i in sorted(taken))
        print(f"hil doctor: the DBC {cfg.dbc_path} uses the round trip's IDs {ids}; cannot ping on this bus "
              f"without disturbing it", file=sys.stderr)
        return 2
    period_s = cfg.controller.period_s
    machine = host.machine_facts()
    recorder = doctor.LatenessRecorder(doctor.bounds_of(cfg.daemon), period_s)
    skip = rtt.round_trip_skip_reason(profile)
    round_trip: dict[str, Any] = {"measured": False, "reason": skip}
    echo = None
    if skip is None:  # before the measurement: its start-up must not share the CPUs with it
        try:
            echo = rtt.EchoProcess(profile, cfg.daemon.realtime)
        except rtt.RoundTripError as exc:
            round_trip["error"] = str(exc)
    try:
        with realtime_applied(cfg.daemon.realtime) as granted:
            measured_s = doctor.measure_lateness(recorder, args.duration, progress=Progress("hil doctor: wake-ups"))
            if echo is not None:
                try:
                    round_trip = rtt.measure_round_trip(profile, period_s, args.pings, echo,
                                                           progress=Progress("hil doctor: round trip"))
                except BusError as exc:
                    round_trip["error"] = str(exc)
    finally:
        if echo is not None:
            echo.stop()
    lateness = recorder.figures(measured_s)
    verdict = doctor.assess(lateness, machine, granted, cfg.daemon.realtime, round_trip)
    measured_nothing = "error" in round_trip or not lateness["wakeups"]
    status = 2 if measured_nothing else (0 if verdict["can_hold"] else 1)
    report = {"config": str(args.config), "bus": profile, "machine": machine, "realtime": granted,
              **lateness, "round_trip": round_trip, "verdict": verdict, "exit_status": status}
    if args.plot:
        from hil.tools.plots import plot_lateness  # matplotlib only when asked for
        report["plot"] = str(plot_lateness(recorder.histogram, recorder.bounds, args.plot,
                                           title=f"wake-up lateness at {period_s * 1e3:g} ms, {measured_s:.0f} s"))
    if args.json:
        print_json(report)  # strict JSON: hil.jsonout, as every --json
    else:
        print(text_report(report))
    return status


def _us(value: float | None) -> str:
    return "-" if value is None or value != value else (f"{value:.0f}" if value >= 100 else f"{value:.3g}")


def text_report(r: dict[str, Any]) -> str:
    """The readable report: machine, real time granted, lateness, bounds, round trip, verdict."""
    m, g, lat, rt, v = r["machine"], r["realtime"], r["lateness_us"], r["round_trip"], r["verdict"]
    vm = f"virtualised ({m['product_name'] or 'hypervisor flag'})" if m["virtualised"] else "not virtualised"
    bus = r["bus"] or {"interface": "python-can defaults"}
    lines = [
        f"hil doctor: {r['config']}, {r['measured_s']:g} s of wake-ups at {r['period_s'] * 1e3:g} ms, "
        f"bus {bus.get('interface')} {bus.get('channel') or ''}".rstrip(),
        f"machine     kernel {m['kernel_release']} ({'PREEMPT_RT' if m['preempt_rt'] else 'not PREEMPT_RT'}: "
        f"{m['kernel_version']}), {m['cpus']} CPUs ({m['cpus_usable']} usable), isolcpus {m['isolcpus'] or 'none'}, "
        f"nohz_full {m['nohz_full'] or 'none'}, {vm}, sched_rt_runtime_us {m['sched_rt_runtime_us']}",
        f"real time   SCHED_FIFO {'priority ' + str(g['sched_fifo']) if g['sched_fifo'] else 'not granted'}, "
        f"mlockall {'granted' if g['mlockall'] else 'not granted'}, "
        f"CPU affinity {g['cpu_affinity'] or 'as inherited'}, "
        f"gc {'frozen' if g['gc_frozen'] else 'not frozen'}",
        f"wake-up lateness [us]  p50 {_us(lat['p50'])}  p99 {_us(lat['p99'])}  p99.9 {_us(lat['p99.9'])}  "
        f"max {_us(lat['max'])}   (wake-ups {r['wakeups']}, periods missed {r['periods_missed']})",
        f"{'late beyond':<46}{'count':>7}{'per minute':>12}{'95 % upper':>12}",
    ]
    for b in r["late_beyond"]:
        label = f"{b['name']} {b['bound_s'] * 1e3:g} ms"
        lines.append(f"  {label:<44}{b['count']:>7}{b['per_min']:>12.3g}{b['per_min_upper_95']:>12.3g}")
    if r["late_events"]:
        events = (f"t={e['t_s']:.3f} s: {e['late_ms']:.2f} ms" for e in r["late_events"])
        lines.append("late events  " + ", ".join(events))
    if rt["measured"]:
        rtt = rt["round_trip_us"]
        echo = rt["echo_process"]
        lines.append(f"round trip [us]  p50 {_us(rtt['p50'])}  p99 {_us(rtt['p99'])}  max {_us(rtt['max'])}   "
                     f"pings {rt['pings_sent']}, echoed {rt['echoed']}, lost {rt['lost']} "
                     f"(echo process received {echo.get('received')})")
    elif "error" in rt:
        lines.append(f"round trip  could not be measured: {rt['error']}")
    else:
        lines.append(f"round trip  skipped: {rt['reason']}")
    lines.append("verdict     " + ("this machine CAN hold the config's loop" if v["can_hold"]
                                   else "this machine CANNOT hold the config's loop"))
    lines += [f"  - {reason}" for reason in v["reasons"]]
    if v["needs"]:
        lines.append("it would need")
        lines += [f"  - {need}" for need in v["needs"]]
    if v["notes"]:
        lines.append("notes")
        lines += [f"  - {note}" for note in v["notes"]]
    if "plot" in r:
        lines.append(f"plot        {r['plot']}")
    return "\n".join(lines)
