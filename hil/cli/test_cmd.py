"""`hil test SEQUENCE.yaml`: a rig engineer's test sequence, offline, with a verdict per segment and overall."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.cli.output import print_json
from hil.config import load_sim_config
from hil.control import LAWS
from hil.control.profiles import Capability, check_profile
from hil.resources import DEFAULT_DAEMON_CONFIG, DEFAULT_EMULATOR_CONFIG
from hil.schema import ConfigError, Raw

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "test", help="run a test sequence (segments with pass criteria) offline: verdicts, JUnit XML, JSON, pictures",
        description="Run a test sequence (hil/tools/sequence.py: holds, moves, step series, ramps, sines, chirps, "
                    "multisines, CSV drive cycles, each with pass criteria) through the offline closed loop of "
                    "`hil sim` (the true plant of the emulator config, the daemon config's law and gains). The "
                    "whole sequence is checked against what the cylinder can follow before it runs. Prints a "
                    "verdict per segment and overall; --out DIR writes result.json, junit.xml and a picture "
                    "per segment.",
        epilog="examples:\n"
               "  hil test config/sequences/acceptance.yaml --gains tuned --out report/\n"
               "  hil test config/sequences/acceptance.yaml --controller pid --json\n\n"
               "exit status: 0 every criterion met, 1 a criterion failed, 2 the sequence or a config refused",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sequence", type=Path, help="the sequence YAML")
    p.add_argument("--config", type=Path, default=DEFAULT_DAEMON_CONFIG, help="daemon YAML (default: %(default)s)")
    p.add_argument("--plant-config", type=Path, default=DEFAULT_EMULATOR_CONFIG, help="emulator YAML (the plant)")
    p.add_argument("--controller", choices=LAWS, help="control law (default: the config's)")
    p.add_argument("--gains", help="gain set in controller.gain_sets (default: the config's)")
    p.add_argument("--case", type=int, choices=(1, 2), default=1, help="disturbance: 1 none (default), 2 the paper's")
    p.add_argument("--out", type=Path, metavar="DIR", help="write result.json, junit.xml and segment_NN_KIND.png")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from hil.tools.sequence import evaluate, load_sequence
    from hil.tools.sim import run_offline
    seq = load_sequence(args.sequence)
    sim, plant = load_sim_config(args.config, args.plant_config)
    if sim.limits is not None:
        problem = check_profile(seq.profile, Capability.of(sim.limits, sim.controller))
        if problem is not None:
            t, what, value = problem
            raise ConfigError(seq.source, "segments", f"a sequence the cylinder can follow: at t = {t:.3f} s "
                              f"({seq.profile.segment(t)}) {what}", Raw(f"{value:.4g}"))
    rec = run_offline(sim, plant, law=args.controller, case=args.case, gains=args.gains, duration_s=seq.duration_s,
                      profile=seq.profile)
    segments = evaluate(seq, rec.t_s, rec.x_m, rec.xd_m)
    result = {"sequence": seq.source, "sequence_name": seq.name, "controller": rec.controller, "gains": rec.gains,
              "case": rec.case, "config": str(args.config), "duration_s": seq.duration_s,
              "passed": all(s["passed"] for s in segments), "segments": segments}
    if args.out:
        from hil.tools.verdicts import junit_xml, write_pictures
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "result.json").write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
        (args.out / "junit.xml").write_text(junit_xml(result))
        result["pictures"] = [str(p) for p in write_pictures(result, rec.t_s, rec.x_m, rec.xd_m, args.out)]
    if args.json:
        print_json(result)
    else:
        print(_table(result))
    return 0 if result["passed"] else 1


def _table(result: dict) -> str:
    lines = [f"{result['sequence_name']}: {result['controller']} / gains {result['gains']}, case {result['case']}, "
             f"{result['duration_s']:g} s"]
    for seg in result["segments"]:
        mark = "-" if not seg["criteria"] else ("pass" if seg["passed"] else "FAIL")
        lines.append(f"  {mark:<5}{seg['name']:<34}{seg['t_start_s']:8.2f} .. {seg['t_end_s']:7.2f} s   "
                     f"e {seg['figures']['e_min_mm']:+.3f} .. {seg['figures']['e_max_mm']:+.3f} mm")
        for v in seg["criteria"]:
            value = "not reached" if v["measured"] is None else f"{v['measured']:.4g}"
            lines.append(f"         {'ok ' if v['passed'] else 'NO '} {v['figure']}: {value} (limit {v['limit']:g})")
    lines.append("PASSED" if result["passed"] else "FAILED")
    return "\n".join(lines)
