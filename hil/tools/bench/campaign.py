"""Campaign throughput: runs per second as a bare serial loop, and on a local Dask cluster of 1 and 2 workers.

The same runs (the first N of a spec's design) each way; the cluster figures count from the moment the cluster
is up (its start-up, a few seconds once per campaign, is printed apart).  Dask's cost per run is measured task by
task, each task through Dask and in a plain process at the same time (:func:`task_by_task`): this machine runs at
two speeds, switching within seconds (a fixed loop takes 100 or 200 ms), more than the few per cent sought, so
whole campaigns one after the other (also printed: the 1-worker time per run beyond the serial one, the median
of the ratios of neighbouring runs; the same serial loop took 19.6 s and 29.3 s a minute apart) tell the machine
more than Dask.  The issue's targets: 2 workers at least 1.8x one worker, and Dask's cost under 5 % of a run.

Example::

    python -m hil.tools.bench.campaign --spec config/campaigns/robustness.yaml --runs 200
"""
from __future__ import annotations

import argparse
import multiprocessing
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

from hil.jsonout import dumps
from hil.tools.bench.paired import median_with_ci
from hil.tools.campaign.execute import RUNS_PER_TASK, dask_client, run_campaign, run_inputs, tasks_of, warm_up
from hil.tools.campaign.run import RunInput, run_batch, run_one
from hil.tools.campaign.spec import load_spec

__all__ = ["SCALING_CHUNK_RUNS", "main", "measure", "scaling_pairs", "task_by_task"]


def _timed(runs: list[RunInput]) -> float:
    """Wall s of a task's runs, timed where they run."""
    start = time.perf_counter()
    run_batch(runs)
    return time.perf_counter() - start


def _whole_chunks(inputs: list[RunInput], size: int) -> list[list[RunInput]]:
    """``inputs`` in consecutive chunks of ``size``, a shorter rest left out (every pair times the same work)."""
    return [inputs[i:i + size] for i in range(0, len(inputs) - size + 1, size)]


def task_by_task(inputs: list[RunInput], repeats: int) -> dict[str, Any]:
    """Dask's cost per run with this machine's changes of speed cancelled: the same task (:data:`RUNS_PER_TASK`
    runs) at the same moment through a 1-worker local cluster (from submit until its rows are back here) and in a
    plain process of its own (spawned, timed inside it: no Dask, no pipe), one on each core, so that both see the
    machine as it is then; ``repeats`` such pairs per task.  (One after the other, pairs told less: the machine's
    speed changes within a task, and the interval of 36 such pairs was 4 to 13 points wide, against 5 side by
    side.)  The figure is the median over the pairs of the Dask time over the plain time, with its 95 %
    confidence interval (:func:`hil.tools.bench.paired.median_with_ci`); of it, what the cluster adds around the
    runs (scheduling, transfer: the time from submit to result beyond the runs' own time in the worker), the rest
    being the runs themselves going slower in a worker."""
    tasks = _whole_chunks(inputs, RUNS_PER_TASK)
    ratios: list[float] = []
    around: list[float] = []
    plain_s = dask_s = 0.0
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as plain, \
            dask_client(1, None) as client:
        plain.submit(warm_up, inputs[0]).result()
        client.run(warm_up, inputs[0])
        for _ in range(repeats):
            for task in tasks:
                start = time.perf_counter()
                alone = plain.submit(_timed, task)
                inside = client.submit(_timed, task, pure=False).result()
                through_dask = time.perf_counter() - start
                by_itself = alone.result()
                ratios.append(through_dask / by_itself)
                around.append((through_dask - inside) / inside)
                plain_s += by_itself
                dask_s += through_dask
    median, low, high, coverage = median_with_ci(ratios)
    return {"tasks": len(tasks), "runs_per_task": RUNS_PER_TASK, "pairs": len(ratios), "plain_s": plain_s,
            "dask_s": dask_s, "cost_per_run_pct": 100.0 * (median - 1.0),
            "cost_per_run_ci_pct": [100.0 * (low - 1.0), 100.0 * (high - 1.0)], "ci_coverage": coverage,
            "around_runs_pct": 100.0 * statistics.median(around)}


#: runs per pair of :func:`scaling_pairs` (4 tasks of 16: a few seconds on one worker)
SCALING_CHUNK_RUNS = 4 * RUNS_PER_TASK


def scaling_pairs(inputs: list[RunInput], repeats: int) -> dict[str, Any]:
    """2 workers against 1 with this machine's drift cancelled as far as pairs can: on one local cluster of 2
    workers, the same :data:`SCALING_CHUNK_RUNS` runs on one of its workers only (the tasks of a 1-worker
    campaign) and right before or after on both (a 2-worker campaign's), which first in turn, ``repeats`` pairs
    per chunk; the median over the pairs of the 1-worker time over the 2-worker time, with its interval
    (:func:`hil.tools.bench.paired.median_with_ci`).  Pairs seconds apart, not whole campaigns minutes apart."""
    from distributed import wait
    chunks = _whole_chunks(inputs, SCALING_CHUNK_RUNS)
    ratios: list[float] = []
    with dask_client(2, None) as client:
        client.run(warm_up, inputs[0])
        one = sorted(client.scheduler_info()["workers"])[:1]

        def timed(runs: list[RunInput], workers: int) -> float:
            start = time.perf_counter()
            wait(client.map(run_batch, tasks_of(runs, workers), pure=False,
                            workers=one if workers == 1 else None))
            return time.perf_counter() - start

        for rep in range(repeats):
            for k, chunk in enumerate(chunks):
                first, second = (1, 2) if (k + rep) % 2 == 0 else (2, 1)
                pair = {first: timed(chunk, first), second: timed(chunk, second)}
                ratios.append(pair[1] / pair[2])
    median, low, high, coverage = median_with_ci(ratios)
    return {"pairs": len(ratios), "runs_per_pair": SCALING_CHUNK_RUNS, "speedup": median, "ci": [low, high],
            "ci_coverage": coverage}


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
    out["campaign_dask_cost_per_run_pct"] = statistics.median(100.0 * (a - b) / b
                                                              for a, b in zip(times["workers_1"], times["serial"]))
    out["scaling_pairs"] = scaling_pairs(inputs, repeats)
    out["task_by_task"] = task_by_task(inputs, repeats)
    out["dask_cost_per_run_pct"] = out["task_by_task"]["cost_per_run_pct"]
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
          f"({out['speedup_2_over_1']:.2f}x one worker, target >= 1.8x); cluster start-up "
          f"{out['workers_1']['startup_s']:.1f} / {out['workers_2']['startup_s']:.1f} s", file=sys.stdout)
    sc = out["scaling_pairs"]
    print(f"2 workers over 1, pair by pair: {sc['speedup']:.2f}x ({100 * sc['ci_coverage']:.0f} % CI "
          f"{sc['ci'][0]:.2f}-{sc['ci'][1]:.2f}x; {sc['pairs']} pairs of {sc['runs_per_pair']} runs on one cluster, "
          f"on one of its workers and on both, one right after the other; target >= 1.8x)", file=sys.stdout)
    tbt = out["task_by_task"]
    low, high = tbt["cost_per_run_ci_pct"]
    print(f"Dask's cost per run {out['dask_cost_per_run_pct']:+.1f} % of a run ({100 * tbt['ci_coverage']:.0f} % CI "
          f"{low:+.1f} to {high:+.1f} %; target < 5 %), of which {tbt['around_runs_pct']:+.1f} % around the runs "
          f"(scheduling, transfer): the median of {tbt['pairs']} pairs of the same task of {tbt['runs_per_task']} "
          f"runs through Dask and in a plain process at the same time (in whole campaigns one after the other: "
          f"{out['campaign_dask_cost_per_run_pct']:+.1f} %)", file=sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
