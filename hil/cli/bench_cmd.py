"""`hil bench`: the figures a rig engineer asks for first, measured in one run on this machine."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil import bench
from hil.cli.output import Progress, print_json
from hil.config import DEFAULT_DAEMON_CONFIG, DEFAULT_EMULATOR_CONFIG, load_sim_config


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench", help="measure controller step time and offline run speed",
        description="Measure the timing figures of this project on this machine: percentiles "
                    "over many samples. Timings on shared machines are noisy; compare ratios.",
        epilog="examples:\n  hil bench\n  hil bench --quick --json --out bench.json",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="fewer samples (CI smoke run)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", type=Path, help="also write the JSON object to this file")
    p.add_argument("--config", type=Path, default=DEFAULT_DAEMON_CONFIG)
    p.add_argument("--plant-config", type=Path, default=DEFAULT_EMULATOR_CONFIG)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    sim, plant = load_sim_config(args.config, args.plant_config)
    steps = 3_000 if args.quick else 20_000
    result = {
        "machine": bench.machine(),
        "controller_step_us": bench.controller_step_us(sim, plant, steps=steps, progress=Progress("controller steps")),
        "offline_run": bench.offline_run_wall_s(sim, plant, duration_s=10.0),
    }
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    if args.json:
        print_json(result)
    else:
        m = result["machine"]
        print(f"machine: {m['cpu']}, {m['cores']} cores, kernel {m['kernel']}, Python {m['python']}")
        print(f"{'law':<8}{'step median [us]':>18}{'step p99 [us]':>16}")
        for law, fig in result["controller_step_us"].items():
            print(f"{law:<8}{fig['median']:>18.2f}{fig['p99']:>16.2f}")
        off = result["offline_run"]
        print(f"offline run: {off['simulated_s']:g} s simulated in {off['wall_s']:.3f} s wall "
              f"({off['real_time_factor']:.1f}x real time)")
    return 0
