"""`hil bench`: the figures a rig engineer asks for first, measured side by side in one run on this machine."""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from hil import jsonout
from hil.tools.bench import inprocess as bench

from hil.tools.bench import bus_runs as bench_bus

from hil.tools.bench import busload as bench_busload

from hil.tools.bench import codec as bench_codec

from hil.tools.bench import operator_socket as bench_operator_socket

from hil.tools.bench import report as bench_report
from hil.transport.bus import is_ip_multicast, only_loopback, resolve_profile
from hil.cli.ctl_cmd import request as ctl_request
from hil.cli.output import Progress, positive, print_json
from hil.config import load_sim_config
from hil.process_config import load_daemon_config
from hil.resources import DBC_DIR, DEFAULT_DAEMON_CONFIG, DEFAULT_EMULATOR_CONFIG
from hil.transport.netns import reexec_in_private_netns
from plant_emulator.config import load_emulator_config

__all__ = ["add_parser", "emulator_safe_bus", "run", "run_bus_load", "run_operator_socket"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench", help="measure step, codec, latency, loop jitter, CPU, lock-step speed and bus load",
        description="Measure the timing figures of this project on this machine, each beside its target: "
                    "controller step and codec times in-process; daemon latency, sample -> command latency "
                    "and CPU at 1 kHz against the emulator process; timer-loop jitter and deadline misses "
                    "with and without the real-time settings; lock-step steps/s over the bus and in-process; "
                    "bus load from the DBC. Percentiles over many samples; timings on shared machines are "
                    "noisy. The IP multicast buses (profiles udp_multicast, udp_multicast_stock) run inside a "
                    "private network namespace the command makes for itself. Full run about 2 minutes, --quick under a minute. "
                    "Exit status 1 when a target is not met or a bus run faulted (a fault, a non-zero exit: its "
                    "targets count as not met).",
        epilog="examples:\n  hil bench\n  hil bench --quick --json --out bench.json\n"
               "  hil bench --bus vcan         # the bus runs on SocketCAN vcan0\n"
               "  hil bench --bus udp_multicast_stock   # python-can's own udp_multicast, for comparison\n"
               "  hil bench operator-socket    # one benchmark alone: e-stop beside 200 hostile socket clients\n"
               "  hil bench operator-socket --help\n"
               "  hil bench bus-load           # the bus load of vccs.dbc beside its CAN FD variant",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="short runs (5 s instead of 30 s; CI smoke run)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--markdown", action="store_true", help="print the table as Markdown (docs/performance.md)")
    p.add_argument("--out", type=Path, help="also write the JSON object to this file")
    p.add_argument("--config", type=Path, default=DEFAULT_DAEMON_CONFIG, help="daemon YAML (default: %(default)s)")
    p.add_argument("--plant-config", type=Path, default=DEFAULT_EMULATOR_CONFIG, help="emulator YAML")
    p.add_argument("--bus", metavar="PROFILE",
                   help="bus profile of the bus runs: udp_multicast (default), udp_multicast_stock or vcan; "
                        "never a rig's bus (the emulator runs on it)")
    p.add_argument("--keep", type=Path, metavar="DIR", help="keep the derived configs, summaries and logs in DIR")
    p.set_defaults(run=run)
    single = p.add_subparsers(dest="bench", metavar="BENCHMARK", title="one benchmark alone (its own options after "
                                                                        "its name)")
    op = single.add_parser(
        "operator-socket", help="e-stop over the control socket beside N hostile clients (issue 18: 200 clients, "
                                "within 100 ms)",
        description="E-stop latency over the daemon's operator socket (the real control-socket server, an emulated "
                    "1 kHz loop, in a process of its own) while N hostile clients (idle, dribbling one byte every "
                    "few seconds, flooding garbage lines; from another process) connect at once: per e-stop, sent "
                    "with the client of `hil ctl`, the wall time from connect to reply and its outcome (answered, "
                    "refused busy, refused, no answer); p50/p95/max, without and with the hostile clients; the "
                    "serving slots in use; a verdict against the 100 ms target. About 15 s with the defaults; "
                    "timings on a shared machine are noisy.",
        epilog="examples:\n"
               "  hil bench operator-socket                  # 200 hostile clients, 50 e-stops, a table\n"
               "  hil bench operator-socket --json | jq .hostile.estop\n"
               "  hil bench operator-socket --clients 20 --estops 5 --no-reconnect\n"
               "  hil bench operator-socket --clients 12     # fewer than MAX_CLIENTS: room for the e-stop\n\n"
               "exit status: 0 every e-stop beside the hostile clients answered within 100 ms, 1 not (a refusal "
               "counts as a miss),\n2 bad arguments",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    op.add_argument("--clients", type=int, default=200, metavar="N",
                    help="hostile clients, idle, dribbling and flooding in turn (default %(default)s)")
    op.add_argument("--estops", type=positive(int), default=50, metavar="N",
                    help="e-stops per phase (default %(default)s)")
    op.add_argument("--interval-s", type=positive(), default=0.1, metavar="S",
                    help="from one e-stop's start to the next one's (default %(default)s)")
    op.add_argument("--dribble-s", type=positive(), default=3.0, metavar="S",
                    help="a dribbling client sends one byte every S seconds (default %(default)s)")
    op.add_argument("--reconnect-s", type=positive(), default=1.0, metavar="S",
                    help="a hostile client refused or dropped comes back after about S seconds (default %(default)s)")
    op.add_argument("--no-reconnect", action="store_true", help="a hostile client refused or dropped stays away")
    op.add_argument("--settle-s", type=positive(), default=1.0, metavar="S",
                    help="wait after every hostile client has connected once (default %(default)s)")
    op.add_argument("--timeout", type=positive(), default=5.0, metavar="S",
                    help="the operator's client gives up after S seconds, as `hil ctl --timeout` (default 5)")
    op.add_argument("--json", action="store_true", help="print one JSON object")
    op.set_defaults(run=run_operator_socket)
    bl = single.add_parser(
        "bus-load", help="bus load of each DBC's cyclic frames at the loop rate, classical and CAN FD (computed)",
        description="The share of the bus the cyclic frames of each DBC take at the configured loop rate, and the "
                    "highest loop rate the bus allows: computed from the DBC (frame lengths at worst-case bit "
                    "stuffing, CAN FD with bit rate switch at its nominal and data rates), not measured.",
        epilog="examples:\n"
               "  hil bench bus-load                          # dbc/vccs.dbc beside dbc/vccs_fd.dbc (CAN FD)\n"
               "  hil bench bus-load --dbc my_rig.dbc --period-ms 0.5 --json\n"
               "  hil bench bus-load --bitrate 500000 --data-bitrate 4000000   # a rig's FD bus",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    bl.add_argument("--dbc", type=Path, action="append", metavar="FILE",
                    help="a DBC (again for more; default: the shipped vccs.dbc and vccs_fd.dbc)")
    bl.add_argument("--period-ms", type=positive(), default=1.0, metavar="MS",
                    help="control period: the frames of this cycle time scale with it (default %(default)s)")
    bl.add_argument("--bitrate", type=positive(int), metavar="BIT_S",
                    help="the bus's (nominal) bit rate, e.g. a profile's bitrate (default: 500 k and 1 M)")
    bl.add_argument("--data-bitrate", type=positive(int), metavar="BIT_S",
                    help="CAN FD: the data phase's bit rate, e.g. a profile's data_bitrate (default: 2 M and 5 M)")
    bl.add_argument("--json", action="store_true", help="print one JSON object")
    bl.set_defaults(run=run_bus_load)


def _rates(args: argparse.Namespace) -> dict:
    """bus_load's bit rates from --bitrate / --data-bitrate (its defaults where not given)."""
    out: dict = {}
    if args.bitrate:
        out["bitrates"] = (args.bitrate,)
    if args.bitrate or args.data_bitrate:
        nominal = (args.bitrate,) if args.bitrate else sorted({n for n, _ in bench_busload.FD_BITRATES})
        data = (args.data_bitrate,) if args.data_bitrate else sorted({d for _, d in bench_busload.FD_BITRATES})
        out["fd_bitrates"] = tuple((n, d) for n in nominal for d in data)
    return out


def run_bus_load(args: argparse.Namespace) -> int:
    """`hil bench bus-load`: each DBC's load side by side."""
    dbcs = args.dbc or [DBC_DIR / "vccs.dbc", DBC_DIR / "vccs_fd.dbc"]
    out = {}
    for dbc in dbcs:
        try:
            out[str(dbc)] = bench_busload.bus_load(bench_busload.cyclic_frames(dbc), loop_period_ms=args.period_ms,
                                                   **_rates(args))
        except (OSError, ValueError) as exc:  # cantools: a missing or broken file
            print(f"hil bench bus-load: {dbc}: {exc}", file=sys.stderr)
            return 2
    if args.json:
        print_json(out)
        return 0
    for dbc, load in out.items():
        print(f"{dbc}: {load['loop_rate_Hz']:g} Hz loop")
        for rate, fig in load.items():
            if isinstance(fig, dict) and "load_pct" in fig:
                at = " / ".join(f"{int(x) // 1000} kbit/s" for x in rate.split("/"))
                print(f"  at {at:<28} {fig['load_pct']:5.1f} %   highest loop rate {fig['max_loop_rate_Hz']:.0f} Hz")
    for formula in dict.fromkeys(load["formula"] for load in out.values()):
        print(f"frame lengths: {formula}")
    return 0


def run_operator_socket(args: argparse.Namespace) -> int:
    """`hil bench operator-socket`: the e-stops sent with hil ctl's own client."""
    if args.clients < 0:
        print("hil bench operator-socket: --clients: expected 0 or more", file=sys.stderr)
        return 2
    result = bench_operator_socket.measure(
        ctl_request, clients=args.clients, estops=args.estops, interval_s=args.interval_s, dribble_s=args.dribble_s,
        reconnect_s=None if args.no_reconnect else args.reconnect_s, settle_s=args.settle_s, timeout_s=args.timeout)
    if args.json:
        print_json(result)
    else:
        print(bench_operator_socket.table(result))
    return 0 if result["target"]["met"] else 1


def emulator_safe_bus(profile: dict) -> bool:
    """Whether the bench may run the plant emulator on this bus: IP multicast (udp_multicast profiles) or a
    virtual CAN (vcan*).

    Never a rig's bus: the emulator would publish sensor frames beside the real sensors.
    """
    interface, channel = profile.get("interface"), str(profile.get("channel") or "")
    return is_ip_multicast(profile) or (interface == "socketcan" and channel.startswith("vcan"))


def run(args: argparse.Namespace) -> int:
    cfg = load_daemon_config(args.config)  # refuse a bad config before measuring anything
    profile = resolve_profile(args.bus, "--bus") if args.bus else cfg.bus
    if not emulator_safe_bus(profile):
        print(f"hil bench: refusing the bus {profile}: the bench runs the plant emulator on it; use udp_multicast "
              f"(default) or a vcan interface (--bus vcan), never a rig's bus", file=sys.stderr)
        return 2
    if is_ip_multicast(profile) and not only_loopback():
        reexec_in_private_netns()  # does not return
    emu_cfg = load_emulator_config(args.plant_config)
    sim, plant = load_sim_config(args.config, args.plant_config)
    quick = args.quick
    start = time.monotonic()
    machine = bench.machine()
    steps = bench.controller_step_us(sim, plant, steps=3_000 if quick else 20_000,
                                     progress=Progress("controller steps"))
    core = bench.daemon_core_step_us(cfg, plant, steps=2_000 if quick else 10_000)
    codec = bench_codec.codec_us(cfg.dbc_path, batches=40 if quick else 200, progress=Progress("codec"))
    free = bench.plant_real_time_factor(emu_cfg, duration_s=3.0 if quick else 15.0)
    offline = bench.offline_steps_per_s(sim, plant, duration_s=3.0 if quick else 15.0, law=cfg.controller.law)
    load = bench_busload.bus_load(bench_busload.cyclic_frames(cfg.dbc_path),
                                  loop_period_ms=cfg.controller.period_s * 1e3)
    durations = bench_bus.Durations.for_mode(quick)
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        workdir = Path(args.keep) if args.keep else Path(tmp)
        bus = bench_bus.bus_figures(args.config, args.plant_config, workdir, durations=durations,
                                    controller=cfg.controller.law, bus=args.bus, progress=Progress)
    result = bench_report.assemble(machine=machine, quick=quick, controller_step_us=steps, codec_us=codec,
                                   bus_load_pct=load, plant_free_running=free, offline=offline, bus=bus, daemon_core_us=core,
                                   wall_s=round(time.monotonic() - start, 1),
                                   loadavg_at_end=[round(x, 2) for x in os.getloadavg()])
    if args.out:
        args.out.write_text(jsonout.dumps(result, indent=2) + "\n")
    if args.json:
        print_json(result)
    elif args.markdown:
        print(bench_report.markdown(result))
    else:
        print(bench_report.table(result))
    if result["problems"]:
        print("hil bench: not every run was clean (notes below the table, `problems` in the JSON); "
              "their figures may not stand", file=sys.stderr)
    if not bench_report.targets_met(result):
        missed = [row["figure"] for row in result["targets"] if row["met"] is False]
        print(f"hil bench: {len(missed)} target(s) not met ({', '.join(missed) or 'none'}); runs faulted: "
              f"{', '.join(result['faulted_runs']) or 'none'}", file=sys.stderr)
        return 1
    return 0
