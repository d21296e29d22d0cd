"""`hil test SEQUENCE.yaml`: a rig engineer's test sequence - offline, over the bus against the emulator in lock-step,
or judged from a recording of the daemon that followed it (on the rig) - with a verdict per segment and overall."""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.cli.output import Progress, print_json
from hil.config import load_sim_config
from hil.control import LAWS
from hil.control.profiles import Capability, check_profile
from hil.errors import TraceError
from hil.process_config import load_daemon_config
from hil.resources import DEFAULT_DAEMON_CONFIG, DEFAULT_EMULATOR_CONFIG
from hil.schema import ConfigError, Raw

if TYPE_CHECKING:
    from hil.control.sequence import TestSequence
    from hil.tools.frequency import FrequencyResponse

__all__ = ["add_parser", "run"]

#: a law's run of the sequence: its result (JSON) and each chirp segment's frequency response by segment index
Judged = tuple[dict[str, Any], dict[int, "FrequencyResponse"]]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "test", help="run a test sequence (segments with pass criteria) offline, in lock-step or from a recording: "
                     "verdicts, JUnit XML, JSON, pictures",
        description="Run a test sequence (hil/control/sequence.py: holds, moves, step series, ramps, sines, chirps, "
                    "multisines, CSV drive cycles, each with pass criteria) through the offline closed loop of "
                    "`hil sim` (the true plant of the emulator config, the daemon config's law and gains). The "
                    "whole sequence is checked against what the cylinder can follow before it runs. --lockstep runs "
                    "it over the bus instead: the daemon (hil run --sequence) against plant-emulator, "
                    "deterministic, its recording replayed bit-exact for the figures. --trace judges a recording of "
                    "a daemon that followed the sequence (hil run --sequence F --record run.log, e.g. on the rig). "
                    "Prints a verdict per segment and overall; --out DIR writes result.json, junit.xml and a "
                    "picture per segment (with --lockstep also the recording, run.log).",
        epilog="examples:\n"
               "  hil test config/sequences/acceptance.yaml --gains tuned --out report/\n"
               "  hil test config/sequences/acceptance.yaml --controller pid --json\n"
               "  hil test config/sequences/acceptance.yaml --lockstep --gains tuned --out report/\n"
               "  hil test config/sequences/acceptance.yaml --compare --lockstep --out report/   # PID, RC, ARDSC\n"
               "  hil run --config rig.yaml --sequence config/sequences/acceptance.yaml --record run.log  # the rig\n"
               "  hil test config/sequences/acceptance.yaml --trace run.log --out report/\n\n"
               "exit status: 0 every criterion met, 1 a criterion failed or the run did not end clean, 2 the "
               "sequence, a config or the recording refused",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sequence", type=Path, help="the sequence YAML")
    p.add_argument("--config", type=Path, default=DEFAULT_DAEMON_CONFIG, help="daemon YAML (default: %(default)s)")
    p.add_argument("--plant-config", type=Path, default=DEFAULT_EMULATOR_CONFIG, help="emulator YAML (the plant)")
    p.add_argument("--controller", choices=LAWS, help="control law (default: the config's)")
    p.add_argument("--gains", help="gain set in controller.gain_sets (default: the config's)")
    p.add_argument("--case", type=int, choices=(1, 2), default=1, help="disturbance: 1 none (default), 2 the paper's")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--lockstep", action="store_true",
                     help="over the bus: hil run --sequence against plant-emulator in lock-step (udp_multicast in a "
                          "private network namespace, as hil demo)")
    how.add_argument("--trace", type=Path, metavar="FILE",
                     help="judge a recording of hil run --sequence (its sidecar names law, gains and sequence)")
    p.add_argument("--bus", metavar="PROFILE", help="with --lockstep: both processes' bus profile (default: the config's)")
    p.add_argument("--compare", action="store_true",
                   help="run it with each law (pid, rc, ardsc; offline or --lockstep): each law's report in DIR/LAW, "
                        "the chirp's Bode plot of all three in DIR/bode.png, a verdict per law")
    p.add_argument("--out", type=Path, metavar="DIR", help="write result.json, junit.xml and segment_NN_KIND.png")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from hil.control.sequence import load_sequence
    seq = load_sequence(args.sequence)
    sim, plant = load_sim_config(args.config, args.plant_config)
    if sim.limits is not None:
        problem = check_profile(seq.profile, Capability.of(sim.limits, sim.controller))
        if problem is not None:
            t, what, value = problem
            raise ConfigError(seq.source, "segments", f"a sequence the cylinder can follow: at t = {t:.3f} s "
                              f"({seq.profile.segment(t)}) {what}", Raw(f"{value:.4g}"))
    if args.compare and args.trace:
        raise ConfigError("command line", "--compare", "offline or --lockstep runs (a recording is one law's)",
                          Raw("--trace"))
    judged = {}
    for law in LAWS if args.compare else (args.controller,):
        out = args.out / law if args.compare and args.out else args.out
        try:
            one = _judged(args, seq, sim, plant, law, out)
        except TraceError as exc:  # a recording of another reference, or one that does not replay exactly
            print(f"hil test: {exc}", file=sys.stderr)
            return 2
        if one is None:
            return 1
        judged[law] = one
    results = [result for result, _ in judged.values()]
    if args.compare:
        result = {"sequence": seq.source, "sequence_name": seq.name, "run": results[0]["run"], "compare": results,
                  "passed": all(r["passed"] for r in results)}
        if args.out:
            result["bode"] = _bode(seq, judged, args.out / "bode.png")
    else:
        result = results[0]
    if args.json:
        print_json(result)
    else:
        print("\n\n".join(_table(r) for r in results))
        if args.compare:
            print("\n" + _comparison(result))
    return 0 if result["passed"] else 1


def _judged(args: argparse.Namespace, seq: TestSequence, sim: Any, plant: Any, law: str | None,
            out: Path | None) -> Judged | None:
    """One law's run of the sequence (offline, lock-step or the recording) with its verdicts, and its chirps'
    frequency responses; written to ``out`` when given.  None: the lock-step run did not end clean (said why)."""
    from hil.tools.sequence import evaluate
    result: dict[str, Any] = {"sequence": seq.source, "sequence_name": seq.name}
    if args.lockstep or args.trace:
        record = args.trace or _lockstep_run(args, law, seq.duration_s, out)
        if record is None:
            return None
        controller, gains, t_s, x_m, xd_m = _replayed(record, seq.source)
        result |= {"run": "recording" if args.trace else "lock-step", "trace": str(record), "controller": controller,
                   "gains": gains, "case": args.case if args.lockstep else None}
    else:
        from hil.tools.sim import run_offline
        rec = run_offline(sim, plant, law=law, case=args.case, gains=args.gains, duration_s=seq.duration_s,
                          profile=seq.profile)
        t_s, x_m, xd_m = rec.t_s, rec.x_m, rec.xd_m
        result |= {"run": "offline", "controller": rec.controller, "gains": rec.gains, "case": rec.case}
    segments, responses = evaluate(seq, t_s, x_m, xd_m)
    result |= {"config": str(args.config), "duration_s": seq.duration_s, "passed": all(s["passed"] for s in segments),
               "segments": segments}
    if out:
        from hil.tools.verdicts import junit_xml, write_pictures
        out.mkdir(parents=True, exist_ok=True)
        (out / "result.json").write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
        (out / "junit.xml").write_text(junit_xml(result))
        result["pictures"] = [str(p) for p in write_pictures(result, t_s, x_m, xd_m, out)]
    return result, responses


def _bode(seq: TestSequence, judged: dict[str, Judged], path: Path) -> str | None:
    """The first chirp segment's x / x_d of every law in one Bode plot, as the evaluation estimated it; None when
    the sequence has no chirp (or no law has samples in it)."""
    from hil.tools.plots import plot_bode
    chirp = next((s for s in seq.segments if s.profile.band_Hz is not None), None)
    responses = {result["controller"]: by_segment[chirp.index] for result, by_segment in judged.values()
                 if chirp is not None and chirp.index in by_segment}
    if not responses:
        return None
    run = judged[next(iter(judged))][0]["run"]
    return str(plot_bode(responses, path, title=f"closed loop x / x_d, {chirp.name} ({run})"))


def _comparison(result: dict[str, Any]) -> str:
    """One line per law: verdict, criteria met, and the chirp's -3 dB bandwidth."""
    lines = [f"{result['sequence_name']} ({result['run']}), the laws side by side:"]
    for r in result["compare"]:
        judged = [v for s in r["segments"] for v in s["criteria"]]
        chirp = next((s for s in r["segments"] if "frequency_response" in s["figures"]), None)
        bw = chirp["figures"]["frequency_response"]["bandwidth_Hz"] if chirp else None
        band = "" if chirp is None else "  bandwidth " + ("beyond the sweep" if bw is None else f"{bw:.2f} Hz")
        lines.append(f"  {r['controller']:<6}{'PASSED' if r['passed'] else 'FAILED':<8}"
                     f"{sum(v['passed'] for v in judged)} of {len(judged)} criteria met{band}")
    if result.get("bode"):
        lines.append(f"  Bode plot: {result['bode']}")
    return "\n".join(lines)


def _lockstep_run(args: argparse.Namespace, law: str | None, duration_s: float, out: Path | None) -> Path | None:
    """The daemon following the sequence against the emulator in lock-step: its recording (in ``out``, else in a
    folder of its own, left for a look); None (the logs and why printed) when the run did not end clean."""
    from hil.tools.experiment import PairSpec, enter_private_netns, run_pair
    cfg = load_daemon_config(args.config)
    enter_private_netns(args.bus, cfg.bus)
    workdir = out or Path(tempfile.mkdtemp(prefix="hil-test-"))
    spec = PairSpec(config=args.config, plant_config=args.plant_config, duration_s=duration_s,
                    controller=law or cfg.controller.law, case=args.case, gains=args.gains, lockstep=True,
                    bus=args.bus, record=workdir / "run.log", sequence=args.sequence)
    pair = run_pair(spec, workdir, Progress(f"hil test --lockstep ({spec.controller}, case {args.case})"))
    if pair.complete and pair.dae_status == 0 and pair.emu_status == 0 and pair.cut_at_s is None:
        return spec.record
    pair.write_logs(sys.stderr)
    print(f"hil test: the lock-step run did not end clean ({pair.exits}); logs above, files in {workdir}",
          file=sys.stderr)
    return None


def _replayed(record: Path, sequence: str) -> tuple[str, str, list[float], list[float], list[float]]:
    """(law, gains, t, x, x_d) of every active control step of a recording of the sequence, replayed bit-exact as
    `hil replay` does; a TraceError when the recording is of another reference or does not replay exactly."""
    from hil.trace.reader import TraceStream
    from hil.trace.replay import run_core
    from hil.trace.settings import replay_settings
    settings = replay_settings(record)
    followed = settings.meta.get("sequence")
    if followed is None or Path(followed).resolve() != Path(sequence).resolve():
        raise TraceError(record, None, f"not a recording of hil run --sequence {sequence} (its sidecar names "
                                       f"{followed or 'no sequence'})")
    run = run_core(TraceStream(record), settings, keep=True)
    mismatches = run.comparison()["mismatches"]
    if mismatches:
        raise TraceError(record, None, f"the replay differs from the recording in {mismatches} commands, so its "
                                       "figures would not be the run's (`hil replay` shows where)")
    core = run.core
    return core.controller.name, core.cfg.controller.gains, list(core.t_s), list(core.x_m), list(core.xd_m)


def _table(result: dict) -> str:
    case = "" if result["case"] is None else f", case {result['case']}"
    lines = [f"{result['sequence_name']} ({result['run']}): {result['controller']} / gains {result['gains']}{case}, "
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
