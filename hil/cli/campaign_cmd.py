"""`hil campaign`: a Monte-Carlo campaign of offline closed-loop runs over many plants, on Dask."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.cli.output import Progress, positive, print_json
from hil.schema import ConfigError, Raw

__all__ = ["add_parser", "run"]

EPILOG = """\
forms:
  hil campaign SPEC.yaml [--out DIR] [--workers N | --scheduler ADDRESS] [--resume]
  hil campaign report DIR [--band-mm 0.5]     the figures and pictures of a campaign's table
  hil campaign rerun DIR RUN                  one run of the campaign again, alone (its row as JSON)

examples:
  hil campaign config/campaigns/robustness.yaml --out robustness/          # a local cluster, one worker per core
  hil campaign config/campaigns/robustness.yaml --out robustness/ --resume # finish an interrupted one
  hil campaign config/campaigns/robustness.yaml --out robustness/ --scheduler tcp://10.0.0.5:8786
  hil campaign report robustness/
  hil campaign config/campaigns/gain_search.yaml --out gain_search/ --workers 2
      # a robust gain search (the spec's search section): every candidate gain set on the same plants, the
      # ranking by the objective (default p95 of steady_abs_max_mm), the winner as gain_search/gain_set.yaml

a cluster of your own (on machines you may use; this project's own runs stay on 127.0.0.1):
  dask scheduler --host 10.0.0.5 --port 8786 --dashboard-address :0      # on the scheduler machine
  dask worker tcp://10.0.0.5:8786 --nworkers 8 --nthreads 1               # on each worker machine, with vccs-hil
                                                                           # installed (pip install 'vccs-hil[campaign]')
  (the local cluster turns down what costs each run a few %: the workers' profiler, monitors and event-loop
  tick, and the nanny's MALLOC_TRIM_THRESHOLD_; for yours, on each worker machine, write
  ~/.config/dask/vccs-hil.yaml:
  distributed: {worker: {profile: {enabled: false}, memory: {monitor-interval: 1s}},
                admin: {system-monitor: {interval: 5s}, tick: {interval: 1s}},
                nanny: {pre-spawn-environ: {MALLOC_TRIM_THRESHOLD_: null}}})

exit status: 0 done, 2 the spec, a config or the folder refused
"""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("campaign", help="a Monte-Carlo campaign over many plants on Dask: results table, report",
                       description="Run the offline closed loop of `hil sim` for every plant of a spec's design (Table 1 "
                                   "parameters, the disturbance, the sensors' resolution and noise, the initial "
                                   "estimates, a transport delay, the reference, drawn from one seed or a grid; the "
                                   "keys: hil/tools/campaign/spec.py) with each of its law entries, on a Dask "
                                   "cluster (a local one of one process per core by default); "
                                   "each finished task is written at once to DIR/parts/, and DIR/results.parquet holds "
                                   "one row per run (factors, steady and total error, peak command, time saturated, "
                                   "final estimates). The table does not depend on the number of workers. A spec "
                                   "with a search section (hil/tools/campaign/search.py) runs candidate gain sets "
                                   "on the same plants and ranks them: DIR/gain_set.yaml holds the winner, "
                                   "DIR/search.png the objective per candidate.",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("target", nargs="+", metavar="SPEC.yaml | report DIR | rerun DIR RUN")
    p.add_argument("--out", type=Path, metavar="DIR", help="the campaign's folder (default: campaign-NAME)")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--workers", type=positive(int), metavar="N", help="local worker processes (default: one per core)")
    how.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://10.0.0.5:8786")
    p.add_argument("--resume", action="store_true", help="finish the campaign in --out without redoing its runs")
    p.add_argument("--band-mm", type=positive(), default=0.5,
                   help="report, a search's ranking: the band whose share they give (default 0.5)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    form, rest = (args.target[0], args.target[1:]) if args.target[0] in ("report", "rerun") else ("run", args.target)
    wanted = {"run": 1, "report": 1, "rerun": 2}[form]
    if len(rest) != wanted:
        raise ConfigError("command line", form, {"run": "one SPEC.yaml", "report": "report DIR",
                                                 "rerun": "rerun DIR RUN"}[form], Raw(" ".join(args.target)))
    if form == "report":
        from hil.tools.campaign.ranking import ranking_text, search_result
        from hil.tools.campaign.report import campaign_report, report_text
        report = campaign_report(Path(rest[0]), band_mm=args.band_mm)
        search = search_result(Path(rest[0]), args.band_mm)  # None: no search campaign
        if search is not None:
            report["search"] = search
        print_json(report) if args.json else print(report_text(report) +
                                                   ("" if search is None else "\n" + ranking_text(search)))
        return 0
    if form == "rerun":
        return _rerun(Path(rest[0]), rest[1])
    from hil.tools.campaign.execute import run_campaign
    from hil.tools.campaign.spec import load_spec
    spec = load_spec(rest[0])
    out = args.out or Path(f"campaign-{spec.name}")
    summary = run_campaign(spec, out, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                           progress=None if args.json else Progress(spec.name, unit="runs").count)
    lines = [f"{spec.name}: {summary['runs']} runs in {summary['table']} ({summary['ran_now']} now, "
             f"{summary['wall_s']:.1f} s)"]
    if spec.search is not None:
        from hil.tools.campaign.ranking import ranking_text, search_result
        summary["search"] = search_result(out, args.band_mm)
        lines.append(ranking_text(summary["search"]))
    print_json(summary) if args.json else print("\n".join(lines))
    return 0


def _rerun(out: Path, run_id: str) -> int:
    from hil.tools.campaign.execute import run_inputs
    from hil.tools.campaign.run import run_one
    from hil.tools.campaign.spec import load_spec
    meta = json.loads((out / "campaign.json").read_text())
    spec = load_spec(meta["spec"])
    if spec.digest() != meta["digest"]:
        raise ConfigError(meta["spec"], "(spec)", f"the spec and configs the campaign in {out} ran with, unchanged",
                          Raw("changed since (digest differs)"))
    runs = run_inputs(spec)
    if not run_id.isdigit() or int(run_id) >= len(runs):
        raise ConfigError("command line", "RUN", f"a run id of {out} (0 .. {len(runs) - 1})", run_id)
    print_json(run_one(runs[int(run_id)]))
    return 0
