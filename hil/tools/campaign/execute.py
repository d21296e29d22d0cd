"""Running a campaign on Dask (dask.distributed): a local cluster by default, any scheduler by address.

The runs go out in tasks of up to :data:`RUNS_PER_TASK` (a second or more each, so that scheduling costs little),
smaller towards the end (:func:`tasks_of`: no worker waits long for the last one);
every finished task is written at once as a Parquet part in ``DIR/parts/`` (atomically: a part is there
whole or not at all), so an interrupted campaign keeps what it finished and ``resume`` runs only the rest.
At the end the parts become ``DIR/results.parquet``, one row per run in run order, beside ``DIR/campaign.json``
(the spec, its digest, the package version).  The table does not depend on the number of workers.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import ConfigError
from hil.tools.campaign.run import BASE_TRAJECTORY, TRAJECTORY, RunInput, run_batch
from hil.tools.campaign.spec import CampaignSpec

__all__ = ["QUIET_WORKERS", "RUNS_PER_TASK", "TAIL_ROUNDS", "dask_client", "finished_runs", "tasks_of", "noise_seed",
           "run_campaign", "run_inputs", "warm_up"]

#: runs per Dask task while many remain: a 15 s run takes ~0.07-0.17 s compiled here, so a task lasts 1-3 s.
#: python -m hil.tools.bench.campaign, idle machine, 200 runs, medians of 3: Dask's cost per run 5.7 % with 8
#: (2 workers 1.97x one), 3.4 % with 16 (1.91x): it is mostly per task
RUNS_PER_TASK = 16
#: a task holds at most 1 / (TAIL_ROUNDS x workers) of the runs still to go (guided self-scheduling)
TAIL_ROUNDS = 2


#: what a worker does beside its tasks, turned down for the local cluster (its dashboard is off, so nobody reads
#: its profiles): Dask's statistical profiler walks every thread's stack every 10 ms holding the GIL, and the
#: memory and system monitors poll psutil every 0.1 s and 0.5 s.  With the defaults a worker took 5-17 % more CPU
#: for the same runs than a bare loop (its other threads 0.2-0.4 s per 6.5 s of runs), with these 0-5 %.  The
#: event loop's health check ("tick") wakes it every 20 ms, and each wake takes the GIL from the running task: with
#: it every second instead, the same tasks took +2.4 % and +2.4 % beyond a plain process (medians of 36 pairs, one
#: after the other), against +7.8 % and +14.2 % every 20 ms, interleaved; it only logs when the loop was blocked
#: for seconds.  And the nanny starts each worker with MALLOC_TRIM_THRESHOLD_=65536 (glibc hands freed memory
#: back to the system at once, for workers that hold large data): a run allocates and frees its 15,000-sample
#: records, which then fault back in page by page - the same runs in a plain process with it set took 4-13 %
#: longer, in interleaved probes (the sum of each task's fastest of 2-3).  Workers of a cluster of your own take
#: the same from a Dask config file (hil campaign --help)
QUIET_WORKERS = {"distributed.worker.profile.enabled": False, "distributed.worker.memory.monitor-interval": "1s",
                 "distributed.admin.system-monitor.interval": "5s", "distributed.admin.tick.interval": "1s",
                 "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}  # None: not set at all


def tasks_of(runs: list[RunInput], workers: int) -> list[list[RunInput]]:
    """``runs`` in order, in tasks of :data:`RUNS_PER_TASK` while many remain, then smaller down to one run: with
    equal tasks the last round kept one worker busy for a whole task while the others waited (200 runs in tasks
    of 8 on 2 workers: 13 rounds, the last one half idle).  A run is ~0.1 s, still worth a task of its own."""
    tasks, i = [], 0
    while i < len(runs):
        size = max(1, min(RUNS_PER_TASK, -(-(len(runs) - i) // (TAIL_ROUNDS * max(1, workers)))))
        tasks.append(runs[i:i + size])
        i += size
    return tasks


def run_inputs(spec: CampaignSpec) -> list[RunInput]:
    """Every run of the campaign, numbered plant by plant, law by law (the run id is the table's order)."""
    out: list[RunInput] = []
    for p, values in enumerate(spec.design()):
        factors = {f.name: f.labels[int(v)] if f.labels else float(v) for f, v in zip(spec.factors, values)}
        profile = spec.trajectories.get(str(factors.get(TRAJECTORY, BASE_TRAJECTORY)))
        for entry in spec.laws:
            out.append(RunInput(len(out), p, entry, factors, str(spec.config), str(spec.plant_config), spec.case,
                                spec.duration_s, noise_seed(spec.seed, p), profile))
    return out


def noise_seed(seed: int, plant: int) -> int:
    """The sensor noise's seed of plant ``plant``: a child of the spec's SeedSequence (the design draws from the
    parent), the same for every law on the plant, whoever runs it."""
    return int(np.random.SeedSequence(seed, spawn_key=(plant,)).generate_state(1)[0])


def finished_runs(out: Path) -> set[int]:
    """The run ids already in ``out``'s parts."""
    import pyarrow.parquet as pq
    done: set[int] = set()
    for part in sorted((out / "parts").glob("part-*.parquet")):
        done.update(pq.read_table(part, columns=["run"]).column("run").to_pylist())
    return done


@contextmanager
def dask_client(workers: int | None, scheduler: str | None) -> Iterator[Any]:
    """A Dask client: of ``scheduler`` (an existing cluster), else of a local cluster of ``workers`` processes,
    one thread each, on loopback only, no dashboard."""
    import dask
    from distributed import Client, LocalCluster
    if scheduler:
        with Client(scheduler) as client:
            yield client
        return
    with dask.config.set(QUIET_WORKERS), LocalCluster(
            n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True, host="127.0.0.1",
            dashboard_address=None, worker_dashboard_address=None, silence_logs=40) as cluster, Client(cluster) as client:
        yield client


def run_campaign(spec: CampaignSpec, out: Path, *, workers: int | None = None, scheduler: str | None = None,
                 resume: bool = False, progress: Callable[[int, int, float], None] | None = None) -> dict[str, Any]:
    """Run what is not yet in ``out`` (all of it unless ``resume``), then write the table; a summary of the run."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from distributed import as_completed
    from importlib.metadata import PackageNotFoundError, version
    parts = out / "parts"
    meta_file = out / "campaign.json"
    try:
        hil_version: str | None = version("vccs-hil")
    except PackageNotFoundError:
        hil_version = None
    meta = {"name": spec.name, "spec": spec.source, "digest": spec.digest(), "runs": spec.runs, "plants": spec.plants,
            "laws": [e.label for e in spec.laws], "factors": [f.name for f in spec.factors],
            "vccs-hil": hil_version}
    if spec.search is not None:  # what the ranking and the winner's file need (hil.tools.campaign.ranking)
        meta["search"] = dataclasses.asdict(spec.search) | {"case": spec.case, "duration_s": spec.duration_s}
    if resume:
        if not meta_file.exists():
            raise ConfigError(str(out), "--resume", "a campaign folder (campaign.json)", "none there")
        before = json.loads(meta_file.read_text())
        if before.get("digest") != meta["digest"]:
            raise ConfigError(str(out), "--resume", f"the campaign {before.get('spec')} that began here, unchanged",
                              "another spec or changed configs (digest differs)")
    elif parts.exists() and any(parts.iterdir()):
        raise ConfigError(str(out), "--out", "a new folder (or --resume to finish the campaign in it)",
                          f"{len(list(parts.iterdir()))} parts already there")
    parts.mkdir(parents=True, exist_ok=True)
    meta_file.write_text(json.dumps(meta, indent=2) + "\n")
    done = finished_runs(out) if resume else set()
    todo = [r for r in run_inputs(spec) if r.run not in done]
    start, finished, compute_s = time.monotonic(), 0, 0.0
    if todo:
        with dask_client(workers, scheduler) as client:
            tasks = tasks_of(todo, len(client.scheduler_info()["workers"]))
            client.run(warm_up, todo[0])  # every worker compiles its kernels (or loads numba's cache) once
            submitted = time.monotonic()  # the cluster is up: from here on, the runs and their scheduling
            futures = client.map(run_batch, tasks, pure=False)
            for future in as_completed(futures):
                rows = future.result()
                _write_part(parts, rows, pa, pq)
                finished += len(rows)
                if progress is not None:
                    progress(finished, len(todo), time.monotonic() - submitted)
            compute_s = time.monotonic() - submitted
    table = pa.concat_tables([pq.read_table(p) for p in sorted(parts.glob("part-*.parquet"))]).sort_by("run")
    pq.write_table(table.replace_schema_metadata({"campaign": json.dumps(meta)}), out / "results.parquet")
    wall = time.monotonic() - start
    return {"runs": table.num_rows, "ran_now": finished, "resumed_from": len(done), "wall_s": wall,
            "compute_s": compute_s, "runs_per_s": finished / compute_s if finished and compute_s > 0 else None,
            "table": str(out / "results.parquet")}


def warm_up(run: RunInput) -> None:
    """A worker's first run, thrown away: its kernels compiled before the clock of the campaign starts."""
    run_batch([run])


def _write_part(parts: Path, rows: list[dict[str, Any]], pa: Any, pq: Any) -> None:
    """One finished task's rows as ``part-FIRSTRUN.parquet``, written beside and renamed into place."""
    name = f"part-{rows[0]['run']:07d}.parquet"
    tmp = parts / (name + ".tmp")
    pq.write_table(pa.Table.from_pylist(rows), tmp)
    tmp.replace(parts / name)
