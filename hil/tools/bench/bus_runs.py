"""Bus figures: the real daemon against the real emulator process, one :func:`hil.tools.experiment.run_pair` each.

Four runs, one after the other (never two at once: they would share the cores):

``latency``      real time at 1 kHz, the daemon as configured (sensor trigger):
                 daemon latency (encoder frame received -> command handed to the
                 bus), sample -> command at the emulator, CPU of both processes.
``loop_rt``      real time, ``daemon.trigger: timer``, ``daemon.realtime`` as
                 configured: period jitter and deadline-miss ratio.
``loop_no_rt``   the same with every real-time setting off.
``lockstep``     lock-step: closed-loop steps per wall second over the bus.

Each run gets a daemon config derived from the given one (trigger and real-time
settings changed, the DBC path made absolute and the bus profile written out,
so the file works from a temporary directory).  The caller makes sure that a
udp_multicast bus runs inside a private network namespace.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from hil.process_config import load_daemon_config
from hil.tools.experiment import PairResult, PairSpec, run_pair
from hil.schema import load_yaml

__all__ = ["REALTIME_OFF", "bus_figures", "derived_config", "Durations", "latency_figures", "lockstep_figures",
           "loop_figures"]

#: daemon.realtime with every setting off (the "without" side of the loop figure).
REALTIME_OFF = {"sched_fifo_priority": 0, "lock_memory": False, "cpu_affinity": [], "gc_freeze": False}


@dataclass(frozen=True)
class Durations:
    """Seconds of closed loop per run (lock-step: simulated seconds)."""

    latency_s: float
    loop_s: float
    lockstep_s: float

    @classmethod
    def for_mode(cls, quick: bool) -> Durations:
        return cls(5.0, 5.0, 3.0) if quick else cls(30.0, 30.0, 15.0)


def derived_config(base: Path, out: Path, *, trigger: str, realtime: dict | None = None) -> Path:
    """Write a copy of the daemon config ``base`` to ``out`` with the trigger (and real-time settings) set."""
    cfg = load_daemon_config(base)            # checks the original, resolves its DBC and bus profile
    data = load_yaml(base)
    data["dbc"] = str(cfg.dbc_path)
    data["bus"] = dict(cfg.bus)
    daemon = dict(data.get("daemon") or {})
    daemon["trigger"] = trigger
    if realtime is not None:
        daemon["realtime"] = dict(realtime)
    data["daemon"] = daemon
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(f"# derived from {base} by hil bench\n" + yaml.safe_dump(data, sort_keys=False))
    load_daemon_config(out)                   # the derived file must load as well
    return out


def _problems(pair: PairResult) -> list[str]:
    """Why a run's figures may not stand for a clean run: exit status, faults, lost or rejected frames."""
    out = []
    if pair.dae_status != 0 or pair.emu_status != 0:
        out.append(f"exit status daemon {pair.dae_status}, emulator {pair.emu_status}")
    if pair.daemon is not None:
        out += [f"daemon fault {f['code']}: {f['reason']}" for f in pair.daemon.get("faults", [])]
        if pair.daemon.get("missed_samples"):
            out.append(f"{pair.daemon['missed_samples']} encoder samples missed")
        if pair.daemon["frames"].get("rejected"):
            out.append(f"daemon rejected {pair.daemon['frames']['rejected']}")
    if not pair.complete:
        tail = "\n".join(f"--- {n} log (end) ---\n{t[-1500:]}" for n, t in pair.logs.items())
        out.append("a process ended without its summary\n" + tail)
    return out


def _faulted(pair: PairResult) -> list[str]:
    """Why a run counts as faulted (its figures cannot meet a target): a non-zero exit, a fault, no summary."""
    out = []
    if pair.dae_status != 0 or pair.emu_status != 0:
        out.append(f"exit status daemon {pair.dae_status}, emulator {pair.emu_status}")
    if pair.daemon is None:
        out.append("no daemon summary")
    else:
        out += [f"fault {f['code']}: {f['reason']}" for f in pair.daemon.get("faults") or []]
    return out


def _pct(summary: dict | None, key: str) -> float | None:
    return None if summary is None else summary.get(key)


def latency_figures(pair: PairResult) -> dict[str, Any]:
    d, e = pair.daemon, pair.emulator
    return {
        "latency_us": None if d is None else d["latency_us"],
        "e2e_latency_us": None if e is None else e.get("e2e_latency_us"),
        "cpu_pct": {"daemon": _pct(d, "cpu_pct"), "emulator": _pct(e, "cpu_pct")},
        "overruns": None if d is None else d["overruns"],
        "realtime": {"daemon": None if d is None else d.get("realtime"),
                     "emulator": None if e is None else e.get("realtime")},
    }


def loop_figures(pair: PairResult) -> dict[str, Any] | None:
    d = pair.daemon
    if d is None or not d.get("loop"):
        return None
    return {**d["loop"], "realtime_granted": d.get("realtime"), "cpu_pct_daemon": d.get("cpu_pct"),
            "overruns": d.get("overruns"), "wall_s": d.get("wall_s"), "faults": d.get("faults", [])}


def lockstep_figures(pair: PairResult, period_s: float) -> dict[str, Any] | None:
    """Daemon control steps (ValveCommand frames sent) per wall second of its loop.

    The loop's wall time runs from the daemon's first frame to its last; besides
    the active phase it holds the ``activate_after_frames`` inactive steps (20)
    and the start handshake, a fraction of a percent of a 15 s run.
    """
    d = pair.daemon
    if d is None or not d.get("wall_s"):
        return None
    steps = d["frames"]["sent"].get("ValveCommand", 0)
    return {"steps": steps, "active_steps": round(d.get("duration_s", 0.0) / period_s), "wall_s": d["wall_s"],
            "steps_per_s": steps / d["wall_s"]}


def bus_figures(config: Path, plant_config: Path, workdir: Path, *, durations: Durations, controller: str,
                bus: str | None = None, progress: Callable[[str], Callable[[float], None]]) -> dict[str, Any]:
    """The four runs; per run its figures and the problems seen (an empty list for a clean run)."""
    runs = {
        "latency": (derived_config(config, workdir / "latency" / "daemon.yaml", trigger="sensor"),
                    durations.latency_s, False),
        "loop_rt": (derived_config(config, workdir / "loop_rt" / "daemon.yaml", trigger="timer"),
                    durations.loop_s, False),
        "loop_no_rt": (derived_config(config, workdir / "loop_no_rt" / "daemon.yaml", trigger="timer",
                                      realtime=REALTIME_OFF), durations.loop_s, False),
        "lockstep": (derived_config(config, workdir / "lockstep" / "daemon.yaml", trigger="sensor"),
                     durations.lockstep_s, True),
    }
    labels = {"latency": "bus: latency at 1 kHz", "loop_rt": "bus: timer loop, real-time on",
              "loop_no_rt": "bus: timer loop, real-time off", "lockstep": "bus: lock-step"}
    out: dict[str, Any] = {}
    for name, (cfg_path, duration, lockstep) in runs.items():
        # a daemon that latched a fault runs on (zero command) until signalled: end it soon after its
        # duration, so a fault costs no more time than a clean run (lock-step keeps the generous default)
        spec = PairSpec(config=cfg_path, plant_config=plant_config, duration_s=duration, controller=controller,
                        case=2, lockstep=lockstep, bus=bus,
                        wall_limit_s=None if lockstep else 5.0 + 1.1 * duration)
        pair = run_pair(spec, cfg_path.parent, progress(f"{labels[name]} ({duration:g} s)"))
        out[name] = {"pair": pair, "problems": _problems(pair), "faulted": _faulted(pair), "duration_s": duration}
    period_s = load_daemon_config(config).controller.period_s
    return {
        "latency": latency_figures(out["latency"]["pair"]),
        "loop": {"realtime": loop_figures(out["loop_rt"]["pair"]),
                 "no_realtime": loop_figures(out["loop_no_rt"]["pair"])},
        "lockstep": lockstep_figures(out["lockstep"]["pair"], period_s),
        "durations_s": {name: run["duration_s"] for name, run in out.items()},
        "problems": {name: run["problems"] for name, run in out.items() if run["problems"]},
        "faulted": {name: run["faulted"] for name, run in out.items() if run["faulted"]},
    }
