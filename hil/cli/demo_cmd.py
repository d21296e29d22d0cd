"""`hil demo`: the main job. The emulator as a separate process, the daemon against it, one table.

On the embedded default bus (udp_multicast) the command first re-executes itself
inside a private network namespace with loopback alone (network rule), so no
datagram can leave the machine; `--bus vcan` runs on SocketCAN vcan0.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from hil.cli.output import Progress, print_json, results_table
from hil.cli.run_cmd import add_daemon_options
from hil.process_config import load_daemon_config
from hil.resources import DEFAULT_EMULATOR_CONFIG
from hil.tools.experiment import PairSpec, enter_private_netns, run_pair
from hil.trace.recorder import check_record
from plant_emulator.faults import load_scenario

__all__ = ["TIMING_FAULTS", "add_parser", "demo_table", "fault_outcome", "merge", "run", "start_monitor",
           "interrupt_process", "timing_fault_hint"]

#: Fault codes that say the machine did not keep the loop's timing (not the plant or the bus content).
TIMING_FAULTS = ("stale_encoder", "stale_pressure", "scheduling_stall")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="run the daemon against the plant emulator (separate processes) and report",
        description="Start plant-emulator as a separate process and the daemon (hil run) against it on the "
                    "bus, run one experiment of the paper, print the table of hil sim plus latency, overruns "
                    "and frame counts, and stop both cleanly. The IP multicast buses (profiles udp_multicast, "
                    "udp_multicast_stock) run inside a private network namespace that the command makes for itself.",
        epilog="examples:\n  hil demo\n  hil demo --controller ardsc --case 2 --gains tuned --lockstep --json\n"
               "  hil demo --config config/rig_example/daemon.yaml --plant-config config/rig_example/emulator.yaml"
               "   # another DBC\n"
               "  hil demo --bus vcan --lockstep      # SocketCAN vcan0 (scripts/with-vcan where there is none)\n"
               "  hil demo --bus udp_multicast_stock --lockstep   # python-can's own udp_multicast interface\n"
               "  hil demo --faults config/faults/encoder_jump.yaml --lockstep --duration 4 --json\n"
               "  hil demo --monitor                 # the live view of hil monitor while it runs, then the table\n"
               "  hil demo --duration 600 --json      # soak: RSS growth, lost/rejected frames, overruns, band\n\n"
               "exit status: 0 both processes ran the experiment and stopped cleanly (a fault scenario: its fault "
               "latched),\n1 otherwise: a fault, a process without its summary, or a daemon stopped at the "
               "wall-clock limit\n(lock-step: 120 s + 120 s per second of --duration) before its duration",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_daemon_options(p)
    p.set_defaults(duration=15.0, controller="ardsc")
    p.add_argument("--case", type=int, choices=(1, 2), default=2, help="paper case (default 2)")
    p.add_argument("--plant-config", type=Path, default=DEFAULT_EMULATOR_CONFIG,
                   help="emulator YAML, with the same DBC and signal map as --config (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--monitor", action="store_true",
                   help="while the demo runs, show the live view of `hil monitor` (instead of the progress bar) in "
                        "the demo's own network namespace, the only place its udp_multicast traffic can be seen; "
                        "with --json the view goes to stderr")
    p.add_argument("--keep", type=Path, metavar="DIR", help="keep both processes' summaries and logs in DIR")
    p.add_argument("--faults", type=Path, metavar="FILE",
                   help="fault scenario for the emulator (docs/reliability.md); a run ending in the expected "
                        "fault exits 0 and reports final_state, faults and valve_zero_after_fault_ms")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.record:  # the daemon records: refused here, before the emulator starts
        check_record(args.record)
    cfg = load_daemon_config(args.config)  # refuse a bad config before starting anything
    scenario = load_scenario(args.faults) if args.faults else None
    enter_private_netns(args.bus, cfg.bus)
    workdir = Path(args.keep or tempfile.mkdtemp(prefix="hil-demo-"))
    spec = PairSpec(config=args.config, plant_config=args.plant_config, duration_s=args.duration,
                    controller=args.controller, case=args.case, gains=args.gains, lockstep=args.lockstep,
                    bus=args.bus, record=args.record, faults=args.faults,
                    sequence=args.sequence)
    monitor = start_monitor(args) if args.monitor else None
    try:
        progress = (lambda _f: None) if monitor else Progress(f"hil demo ({args.controller}, case {args.case})")
        pair = run_pair(spec, workdir, progress)
    finally:
        if monitor is not None:
            interrupt_process(monitor)
    dae_status, emu_status = pair.dae_status, pair.emu_status
    emulator_exits = scenario is not None and any(e.fault == "exit" for e in scenario.entries)
    if emulator_exits and pair.daemon is not None and pair.emulator is None and emu_status == -signal.SIGKILL:
        pair.emulator = {"frames": {"sent": {}, "received": {}, "rejected": {}}, "faults": None,
                         "exited": "the scenario's exit fault killed the emulator (SIGKILL): no summary"}
        emu_status = 0  # what the scenario asked for
    if not pair.complete:
        pair.write_logs(sys.stderr)
        print(f"hil demo: a process ended without its summary ({pair.exits}); logs above", file=sys.stderr)
        return 1
    summary = merge(pair.daemon, pair.emulator, case=args.case, dae_status=dae_status, emu_status=emu_status,
                    encoder_message=cfg.signals.encoder_message)
    if scenario is not None:
        summary.update(fault_outcome(pair.daemon, pair.emulator))
    summary["cut_at_wall_limit_s"] = pair.cut_at_s
    if args.json:
        print_json(summary)
    else:
        print(results_table(summary))
        print(demo_table(summary))
    pair.write_logs(sys.stderr, troubled_only=True)
    hint = None if scenario is not None else timing_fault_hint(summary, args.config)  # a scenario asks for its fault
    if hint:
        print(hint, file=sys.stderr)
    if pair.cut_at_s is not None:  # a stop that looks clean (exit 0) but is not the run that was asked for
        print(f"hil demo: the daemon was stopped after {pair.cut_at_s:g} s of wall time, at {summary['duration_s']:g} "
              f"of {args.duration:g} s of closed loop: this machine ran the experiment too slowly", file=sys.stderr)
        return 1
    if scenario is not None:  # a latched fault (daemon exit 1) is the expected end of a fault scenario
        return 0 if dae_status in (0, 1) and emu_status == 0 else 1
    return 0 if dae_status == 0 and emu_status == 0 else 1


def start_monitor(args: argparse.Namespace) -> subprocess.Popen:
    """`hil monitor` as a child of the demo: in the same network namespace, on the same config and bus.

    It draws on the terminal (stdout; stderr with --json, so the JSON on stdout stays one object), at
    nice 10: an observer that yields the cores to the loop (on 2 cores it still costs the loop some margin).
    """
    cmd = [sys.executable, "-m", "hil.cli.main", "monitor", "--config", str(args.config),
           *(["--bus", args.bus] if args.bus else [])]
    return subprocess.Popen(cmd, stdout=sys.stderr if args.json else None, preexec_fn=lambda: os.nice(10))


def interrupt_process(proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """End a process this one started as Ctrl-C would (the monitor draws its last view, a Dask scheduler closes),
    by its PID; killed if it has not ended within ``timeout_s``."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def fault_outcome(daemon: dict, emulator: dict) -> dict:
    """What a fault scenario adds: the faults raised, and the time from the first injection to a zero command.

    ``valve_zero_after_fault_ms`` is measured by the emulator on its monotonic
    clock: from the first injection to the first ValveCommand with Enable 0 or
    SpoolCommand 0 it received after it.  It is null, with
    ``valve_zero_reason`` saying why, when there was none or no fault was raised.
    """
    faults = emulator.get("faults") or {}
    zero, zero_sim = faults.get("zero_command_after_ms"), faults.get("zero_command_after_sim_ms")
    reason = None
    if "exited" in emulator:
        zero, reason = None, emulator["exited"]
    elif not daemon["faults"]:
        zero, zero_sim, reason = None, None, "no fault was raised (ride-through)"
    elif zero is None:
        reason = "no zero or disabled ValveCommand reached the emulator after the injection"
    return {"final_state": daemon["final_state"], "state_at_stop": daemon["state_at_stop"],
            "faults": daemon["faults"], "valve_zero_after_fault_ms": zero, "valve_zero_reason": reason,
            "valve_zero_after_fault_sim_ms": zero_sim,
            "injected": faults.get("injected", []), "status_fault": faults.get("status_fault")}


def merge(daemon: dict, emulator: dict, *, case: int, dae_status: int, emu_status: int,
          encoder_message: str) -> dict:
    """The demo's JSON: the daemon's run summary, the case, the emulator's view and frame losses.

    Losses: what the daemon sent (command, status) and the emulator did not receive, by message
    (null when the emulator exited early: a fault scenario); encoder frames the daemon missed
    (alive counter gaps) under the encoder message's name.
    """
    sent, received = daemon["frames"]["sent"], emulator["frames"]["received"]
    lost = {name: None if "exited" in emulator else count - received.get(name, 0) for name, count in sent.items()}
    lost[encoder_message] = daemon["missed_samples"]
    return {**daemon, "case": case, "e2e_latency_us": emulator.get("e2e_latency_us"),
            "stalls": daemon.get("stalls"),
            "emulator_late": {"late_periods": emulator.get("late_periods"),
                              "max_lateness_us": emulator.get("max_lateness_us")},
            "frames_lost": lost, "emulator": emulator,
            "exit_status": {"daemon": dae_status, "emulator": emu_status}}


def demo_table(s: dict) -> str:
    lat, e2e = s["latency_us"], s.get("e2e_latency_us") or {}
    rejected = sum(s["frames"]["rejected"].values()) + sum(s["emulator"]["frames"]["rejected"].values())
    faults = [f"fault {f['code']} at t={f['t_s']:.3f} s: {f['reason']}" for f in s["faults"]]
    if "valve_zero_after_fault_ms" in s:
        zero = s["valve_zero_after_fault_ms"]
        faults.append(f"state at stop {s['state_at_stop']}; valve zero after the first injection: "
                      + (f"{zero:.1f} ms" if zero is not None else s["valve_zero_reason"]))
    return "\n".join(faults + [
        f"bus round trip: {'lock-step' if s.get('lockstep') else 'real time'}, final state {s['final_state']}",
        f"latency in daemon [us]  p50 {lat['p50']:.0f}  p99 {lat['p99']:.0f}  max {lat['max']:.0f}",
        f"sample -> command [us]  p50 {e2e.get('p50', float('nan')):.0f}  p99 {e2e.get('p99', float('nan')):.0f}",
        f"overruns {s['overruns']}  frames lost {sum(n or 0 for n in s['frames_lost'].values())}  rejected {rejected}  "
        f"cpu daemon {s['cpu_pct']:.1f} %  emulator {s['emulator'].get('cpu_pct', float('nan')):.1f} %  "
        f"RSS daemon {s['rss_kB']['start']} -> {s['rss_kB']['end']} kB",
        f"stalls of the daemon {_stalls_text(s.get('stalls'))}  "
        f"emulator late periods {_or_dash(s['emulator'].get('late_periods'), 'd')}  "
        f"max lateness {_or_dash(s['emulator'].get('max_lateness_us'), '.0f', ' us')}",
    ])


def _or_dash(value, fmt: str, unit: str = "") -> str:
    return "-" if value is None else f"{value:{fmt}}{unit}"


def _stalls_text(stalls: dict | None) -> str:
    """The daemon's scheduling stalls: count and longest, "-" where the summary has none."""
    if not stalls:
        return "-"
    return (f"{_or_dash(stalls.get('count'), 'd')} (longest {_or_dash(stalls.get('longest_ms'), '.1f', ' ms')})")


def timing_fault_hint(summary: dict, config: Path) -> str | None:
    """One line for stderr when the run ended in a timing fault: the machine may be the cause, not the law."""
    faults = summary.get("faults") or []
    if not faults or faults[0].get("code") not in TIMING_FAULTS:
        return None
    return (f"hil demo: the run ended in the timing fault {faults[0]['code']}: this machine may not hold the "
            f"configured bounds: run `hil doctor --config {config}`")
