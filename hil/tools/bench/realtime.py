"""How often a real-time demo succeeds on this machine, idle and with CPU load (a benchmark, not a test).

``python -m hil.tools.bench.realtime [--runs 20] [--duration 15] [--gains paper tuned] [--load 0|1|both] [--json]``

Runs ``hil demo --json`` (real time at 1 kHz, the emulator and the daemon as two
processes) ``--runs`` times for each gain set, once with the machine as it is
(load 0) and once with one busy process per core at normal priority
(``python3 -c 'while 1: pass'`` x ``os.cpu_count()``, load 1; started here and
ended by their PIDs when the condition is done).  A run succeeds when the demo
exits 0 and the daemon raised no fault.  Per condition it prints the runs, the
successes, the failure reasons (fault codes with their reasons), the steady
band of each success (worst |e| in mm over t >= 5 s against the paper's band
+-0.5 mm for ``paper``, +-0.2 mm for ``tuned``) and the daemon's scheduling
stalls (``stalls`` of its summary, when it has them).

The demos use udp_multicast, so the command first re-executes itself inside a
private network namespace with loopback alone (hil.transport.netns); the busy processes
run in it too.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from collections import Counter
from typing import Any

from hil import jsonout
from hil.transport.netns import reexec_in_private_netns

__all__ = ["BANDS_MM", "BUSY", "condition_summary", "demo_command", "judge", "main", "parse_args", "run_demo",
           "start_load", "stop_load", "table"]

#: The steady error band each gain set is held to [mm] (paper: sec. 4; tuned: README "Beat the paper").
BANDS_MM = {"paper": 0.5, "tuned": 0.2}
BUSY = "while 1: pass"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m hil.tools.bench.realtime",
        description="Success rate of N real-time `hil demo` runs per gain set, idle and with one busy process "
                    "per core: successes, failure reasons, steady band, daemon stalls. A benchmark: minutes per "
                    "run set, never part of the test suite.",
        epilog="examples:\n  python -m hil.tools.bench.realtime                       # 20 runs x 15 s x 2 gain sets x 2 loads\n"
               "  python -m hil.tools.bench.realtime --runs 1 --duration 3 --load 0   # a quick look\n"
               "  python -m hil.tools.bench.realtime --gains tuned --load 1 --json",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=20, help="demos per condition (default %(default)s)")
    p.add_argument("--duration", type=float, default=15.0, help="seconds of closed loop per demo (default %(default)s)")
    p.add_argument("--gains", nargs="+", default=["paper", "tuned"], metavar="NAME",
                   help="gain sets of the daemon config (default: paper tuned)")
    p.add_argument("--load", choices=("0", "1", "both"), default="both",
                   help="0: as the machine is; 1: one busy process per core; both (default)")
    p.add_argument("--controller", default="ardsc", help="control law (default %(default)s)")
    p.add_argument("--config", help="daemon YAML for hil demo (default: its own)")
    p.add_argument("--plant-config", help="emulator YAML for hil demo (default: its own)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if args.runs < 1 or not args.duration > 0:
        p.error("--runs must be at least 1 and --duration positive")
    return args


def demo_command(args: argparse.Namespace, gains: str) -> list[str]:
    return [sys.executable, "-m", "hil.cli.main", "demo", "--json", "--duration", str(args.duration),
            "--controller", args.controller, "--gains", gains,
            *(["--config", args.config] if args.config else []),
            *(["--plant-config", args.plant_config] if args.plant_config else [])]


def run_demo(cmd: list[str], timeout_s: float) -> dict[str, Any]:
    """One demo: its exit status, its JSON summary (None when it printed none) and its stderr's last line."""
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        status, out, err = proc.returncode, proc.stdout, proc.stderr
    except subprocess.TimeoutExpired as exc:  # subprocess.run kills the demo (by its PID) before raising
        status, out = None, exc.stdout or ""
        err = (exc.stderr or "") + f"\n(killed after {timeout_s:.0f} s)"
        out, err = (out.decode() if isinstance(out, bytes) else out), (err.decode() if isinstance(err, bytes) else err)
    summary = None
    for line in reversed(out.splitlines()):
        if line.startswith("{"):
            try:
                summary = json.loads(line)
            except ValueError:
                pass
            break
    tail = next((ln for ln in reversed(err.splitlines()) if ln.strip()), "")
    return {"exit_status": status, "summary": summary, "stderr_tail": tail}


def judge(result: dict[str, Any], gains: str) -> dict[str, Any]:
    """What one demo counts as: success, its faults, its steady band and its stalls."""
    s = result["summary"]
    faults = [] if s is None else [{"code": f["code"], "reason": f["reason"], "t_s": f.get("t_s")}
                                   for f in s.get("faults") or []]
    ok = result["exit_status"] == 0 and s is not None and not faults
    worst = None
    if s is not None and s.get("steady"):
        e_min, e_max = s["steady"].get("e_min_mm"), s["steady"].get("e_max_mm")
        if e_min is not None and e_max is not None and not (math.isnan(e_min) or math.isnan(e_max)):
            worst = round(max(abs(e_min), abs(e_max)), 4)
    stalls = (s or {}).get("stalls") or None
    reasons = [f"{f['code']}: {f['reason']}" for f in faults]
    if not ok and not faults:
        reasons.append(f"exit status {result['exit_status']}" + ("" if s is not None else ", no summary")
                       + (f" ({result['stderr_tail']})" if result["stderr_tail"] else ""))
    return {"success": ok, "exit_status": result["exit_status"], "faults": faults, "reasons": reasons,
            "steady_worst_mm": worst, "stalls": stalls}


def condition_summary(gains: str, load: int, runs: list[dict[str, Any]]) -> dict[str, Any]:
    band = BANDS_MM.get(gains)
    successes = [r for r in runs if r["success"]]
    worst = [r["steady_worst_mm"] for r in successes]
    counted = [r["stalls"] for r in runs if r["stalls"]]
    longest = [st.get("longest_ms") for st in counted if st.get("longest_ms") is not None]
    return {
        "gains": gains, "load": load, "runs": len(runs), "successes": len(successes),
        "failure_reasons": dict(Counter(reason for r in runs for reason in r["reasons"])),
        "fault_codes": dict(Counter(f["code"] for r in runs for f in r["faults"])),
        "band_mm": band,
        "steady_worst_mm": worst,
        "in_band": None if band is None else sum(1 for w in worst if w is not None and w <= band),
        "stalls": None if not counted else {"runs_with_summary": len(counted),
                                            "count": sum(st.get("count") or 0 for st in counted),
                                            "longest_ms": max(longest) if longest else None},
        "per_run": runs,
    }


def start_load(n: int, procs: list[subprocess.Popen]) -> None:
    """``n`` busy processes at normal priority, appended to ``procs`` one by one (so all started get ended)."""
    for _ in range(n):
        procs.append(subprocess.Popen([sys.executable, "-c", BUSY]))


def stop_load(procs: list[subprocess.Popen]) -> None:
    for p in procs:      # each by its own PID
        if p.poll() is None:
            p.kill()
    for p in procs:
        p.wait()


def table(result: dict[str, Any]) -> str:
    lines = [f"real-time demos: {result['runs_per_condition']} x {result['duration_s']:g} s per condition, "
             f"controller {result['controller']}, {result['cpu_count']} cores; load 1 = {result['cpu_count']} busy "
             f"processes at normal priority"]
    for c in result["conditions"]:
        worst = c["steady_worst_mm"]
        shown = ", ".join("n/a" if w is None else f"{w:.3f}" for w in worst) or "-"
        measured = sum(1 for w in worst if w is not None)
        band = "" if c["band_mm"] is None else (f" (band +-{c['band_mm']:g} mm: {c['in_band']} of {measured} "
                                                f"measured inside" + ("; n/a: runs shorter than 5 s"
                                                                      if measured < len(worst) else "") + ")")
        st = c["stalls"]
        stalls = "- (no stalls in the summaries)" if st is None else (
            f"{st['count']} in {st['runs_with_summary']} runs, longest "
            + ("-" if st["longest_ms"] is None else f"{st['longest_ms']:.1f} ms"))
        lines += [f"gains {c['gains']}, load {c['load']}: {c['successes']} of {c['runs']} succeeded",
                  f"  steady worst |e| [mm] of the successes: {shown}{band}",
                  f"  stalls: {stalls}"]
        lines += [f"  failed {n}x: {reason}" for reason, n in c["failure_reasons"].items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    reexec_in_private_netns()   # the demos use udp_multicast; returns at once when already inside one
    loads = {"0": [0], "1": [1], "both": [0, 1]}[args.load]
    cores = os.cpu_count() or 1
    total = len(loads) * len(args.gains) * args.runs
    timeout_s = 120.0 + 3.0 * args.duration
    conditions, done, start = [], 0, time.monotonic()
    for load in loads:
        busy: list[subprocess.Popen] = []
        try:
            start_load(cores if load else 0, busy)
            for gains in args.gains:
                runs = []
                for i in range(args.runs):
                    done += 1
                    print(f"[{done}/{total}] gains {gains}, load {load}, run {i + 1}/{args.runs} ...",
                          end="", file=sys.stderr, flush=True)
                    r = judge(run_demo(demo_command(args, gains), timeout_s), gains)
                    runs.append(r)
                    verdict = ("ok" + ("" if r["steady_worst_mm"] is None else f", |e| <= {r['steady_worst_mm']:.3f} mm")
                               if r["success"] else "FAILED: " + "; ".join(r["reasons"]))
                    print(f" {verdict}  ({time.monotonic() - start:.0f} s)", file=sys.stderr, flush=True)
                conditions.append(condition_summary(gains, load, runs))
        finally:
            stop_load(busy)
    result = {"runs_per_condition": args.runs, "duration_s": args.duration, "controller": args.controller,
              "cpu_count": cores, "loadavg_at_end": [round(x, 2) for x in os.getloadavg()],
              "wall_s": round(time.monotonic() - start, 1), "conditions": conditions}
    if args.json:
        print(jsonout.dumps(result))
    else:
        print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
