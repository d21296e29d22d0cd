"""`hil sim`: the offline closed loop of the paper (no bus, full-state feedback)."""
from __future__ import annotations

import argparse
import csv
from pathlib import Path

from hil.cli.output import Progress, non_negative, positive, print_json, results_table
from hil.config import load_sim_config
from hil.control.profiles import refusal
from hil.schema import ConfigError
from hil.resources import DEFAULT_DAEMON_CONFIG, DEFAULT_EMULATOR_CONFIG
from hil.control import LAWS
from hil.tools.sim import RunRecord, run_offline

__all__ = ["add_parser", "run", "write_csv"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim", help="offline closed loop of one controller and the plant (no bus)",
        description="Couple one control law and the VCCS plant in one process, as the paper's "
                    "Simulink runs (sec. 4): ode3, 1 ms, full-state feedback. Error e = x - x_d.",
        epilog="examples:\n  hil sim --controller ardsc --case 2 --duration 15 --json\n"
               "  hil sim --controller rc --case 1 --plot rc_case1.png --csv rc_case1.csv\n"
               "  hil sim --config chirp.yaml --duration 30 --bode bode.png   # trajectory.profile of kind chirp\n"
               "  hil sim --gains tuned\n"
               "  hil sim --gains tuned --delay-ms 10     # the command 10 ms late: the set's margin for a late computer",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", choices=LAWS, default=None, help="control law (default: controller.law of the config)")
    p.add_argument("--case", type=int, choices=(1, 2), default=2, help="paper case: 1 no disturbance, 2 f(t) of eq (35)")
    p.add_argument("--gains", default=None, help="gain set name in controller.gain_sets (default: controller.gains)")
    p.add_argument("--duration", type=positive(), default=15.0, metavar="S", help="simulated seconds (default 15)")
    p.add_argument("--delay-ms", type=non_negative, default=0.0, metavar="MS",
                   help="transport delay of the command, a whole number of control periods (default 0)")
    p.add_argument("--config", type=Path, default=DEFAULT_DAEMON_CONFIG, help="daemon config with controller and trajectory")
    p.add_argument("--plant-config", type=Path, default=DEFAULT_EMULATOR_CONFIG,
                   help="emulator config with plant and disturbance")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--plot", type=Path, metavar="FILE.png", help="draw the paper's Fig. 3/4 layout")
    p.add_argument("--bode", type=Path, metavar="FILE.png",
                   help="a chirp profile's closed-loop frequency response x / x_d as a Bode plot, with its -3 dB "
                        "bandwidth (trajectory.profile kind chirp)")
    p.add_argument("--csv", type=Path, metavar="FILE", help="write the time series")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.duration <= 0:
        raise SystemExit("hil sim: --duration must be positive")
    sim, plant = load_sim_config(args.config, args.plant_config)
    if sim.limits is not None:  # the reference against what the cylinder can follow, as hil run checks it
        problem = refusal(sim.trajectory, sim.limits, sim.controller)
        if problem is not None:
            raise ConfigError(args.config, *problem)
    period_ms = sim.controller.period_s * 1e3
    delay_periods = round(args.delay_ms / period_ms)
    if args.delay_ms < 0 or abs(delay_periods * period_ms - args.delay_ms) > 1e-9:
        raise SystemExit(f"hil sim: --delay-ms {args.delay_ms:g}: expected a whole number of control periods "
                         f"(controller.period_s = {period_ms:g} ms), >= 0")
    rec = run_offline(sim, plant, law=args.controller, case=args.case, gains=args.gains,
                      duration_s=args.duration, delay_periods=delay_periods, progress=Progress("hil sim"))
    summary = rec.summary()
    summary["wall_s"] = rec.wall_s
    if args.csv:
        write_csv(rec, args.csv)
    if args.plot:
        from hil.tools.plots import plot_run  # matplotlib only when asked for
        plot_run(rec, args.plot)
    if args.bode:
        response = rec.frequency_response()
        if response is None:
            raise SystemExit("hil sim: --bode: the reference is no chirp (trajectory.profile: {kind: chirp, ...})")
        from hil.tools.plots import plot_bode
        plot_bode({rec.controller: response}, args.bode, title=f"closed loop x / x_d, {rec.controller}, "
                                                               f"case {rec.case}, gains {rec.gains}")
    if args.json:
        print_json(summary)
    else:
        print(results_table(summary))
    return 0


def write_csv(rec: RunRecord, path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "xd_m", "x_m", "e_m", "u_V", "p1_Pa", "p2_Pa"] + [f"theta{i + 1}_hat" for i in range(6)])
        for i, t in enumerate(rec.t_s):
            th = rec.theta_hat[i] or (float("nan"),) * 6
            w.writerow([f"{t:.6f}", rec.xd_m[i], rec.x_m[i], rec.x_m[i] - rec.xd_m[i], rec.u_V[i],
                        rec.p1_Pa[i], rec.p2_Pa[i], *th])
