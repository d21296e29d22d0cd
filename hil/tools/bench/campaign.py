"""Campaign throughput: runs per second as a bare serial loop, and on a local Dask cluster of 1 and 2 workers.

The same runs (the first N of a spec's design) each way; the cluster figures count from the moment the cluster
is up (its start-up, a few seconds once per campaign, is printed apart).  Dask's cost per run is the 1-worker
time per run beyond the serial one (each as the median of the ratios of neighbouring runs); the issue's targets:
2 workers at least 1.8x one worker, and Dask's cost under 5 % of a run.

Example::

    python -m hil.tools.bench.campaign --spec config/campaigns/robustness.yaml --runs 200
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from hil.jsonout import dumps
from hil.tools.campaign.execute import run_campaign, run_inputs
from hil.tools.campaign.run import run_one
from hil.tools.campaign.spec import load_spec

__all__ = ["main", "measure"]


def measure(spec_path: Path, runs: int, repeats: int = 3) -> dict[str, Any]:
    """Serial, 1 worker and 2 workers, ``repeats`` times in turn (this machine's speed drifts by up to 2x between
    minutes: a ratio of medians of interleaved runs is the figure to trust)."""
    spec = load_spec(spec_path)
    spec = replace(spec, plants=max(1, -(-runs // len(spec.laws))))
    inputs = run_inputs(spec)
    run_one(inputs[0])  # compile the kernels (or load numba's cache) before the clock starts
    times: dict[str, list[float]] = {"serial": [], "workers_1": [], "workers_2": []}
    startup: dict[str, list[float]] = {"workers_1": [], "workers_2": []}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(repeats):
            start = time.perf_counter()
            for r in inputs:
                run_one(r)
            times["serial"].append(time.perf_counter() - start)
            for workers in (1, 2):
                summary = run_campaign(spec, Path(tmp) / f"{rep}-{workers}", workers=workers)
                times[f"workers_{workers}"].append(summary["compute_s"])
                startup[f"workers_{workers}"].append(summary["wall_s"] - summary["compute_s"])
    out: dict[str, Any] = {"runs": len(inputs), "repeats": repeats}
    for way, seconds in times.items():
        median = statistics.median(seconds)
        out[way] = {"s": median, "runs_per_s": len(inputs) / median, "all_s": seconds,
                    **({"startup_s": statistics.median(startup[way])} if way in startup else {})}
    # ratios of the runs taken one right after the other, then their median: this machine's speed drifts between
    # minutes by more than the few per cent measured here, less between neighbours
    out["speedup_2_over_1"] = statistics.median(a / b for a, b in zip(times["workers_1"], times["workers_2"]))
    out["dask_cost_per_run_pct"] = statistics.median(100.0 * (a - b) / b
                                                     for a, b in zip(times["workers_1"], times["serial"]))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.tools.bench.campaign", description=__doc__.split("\n\n")[0],
                                epilog="example:\n  python -m hil.tools.bench.campaign --spec "
                                       "config/campaigns/robustness.yaml --runs 200",
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--spec", type=Path, default=Path(__file__).resolve().parents[3] / "config" / "campaigns" /
                   "robustness.yaml", help="the campaign spec whose first runs are measured")
    p.add_argument("--runs", type=int, default=200, help="runs each way (default 200)")
    p.add_argument("--repeats", type=int, default=3, help="each way this many times, in turn (default 3)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    out = measure(args.spec, args.runs, args.repeats)
    if args.json:
        print(dumps(out))
        return 0
    print(f"{out['runs']} runs, medians of {out['repeats']} in turn: serial {out['serial']['runs_per_s']:.2f} runs/s; 1 worker "
          f"{out['workers_1']['runs_per_s']:.2f} runs/s, 2 workers {out['workers_2']['runs_per_s']:.2f} runs/s "
          f"({out['speedup_2_over_1']:.2f}x one worker, target >= 1.8x); Dask's cost per run "
          f"{out['dask_cost_per_run_pct']:+.1f} % of a run (target < 5 %); cluster start-up "
          f"{out['workers_1']['startup_s']:.1f} / {out['workers_2']['startup_s']:.1f} s", file=sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
