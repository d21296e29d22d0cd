"""The result of `hil bench`: one JSON object from the measured parts, the targets, and the table.

:func:`assemble` puts the pieces measured by :mod:`hil.tools.bench.inprocess`,
:mod:`hil.tools.bench.codec`, :mod:`hil.tools.bench.busload` and :mod:`hil.tools.bench.bus_runs`
into the object that ``hil bench --json`` prints; :func:`rows` sets each
figure beside its target (the targets of this 2-core shared machine, Python
3.11; a target is a yardstick printed in the table, never an assertion);
:func:`table` renders them.  A figure measured in a bus run that faulted (a
fault in the daemon's summary, a non-zero exit or no summary) does not meet its
target, whatever its value: ``faulted_runs`` in the JSON says why.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["FIGURES", "TARGETS", "assemble", "markdown", "Row", "rows", "table", "targets_met"]

#: Keys of the JSON object, besides "machine".
FIGURES = ("controller_step_us", "codec_us", "latency_us", "e2e_latency_us", "loop", "cpu_pct",
           "lockstep_steps_per_s", "bus_load_pct")

#: The targets (figure -> limit); the table says which are met.
TARGETS = {
    "ardsc_step_median_us": 10.0,     # <=
    "codec_ratio": 2.0,               # <= (hil / plain cantools)
    "latency_p50_us": 60.0,           # <=
    "latency_p99_us": 250.0,          # <=
    "e2e_p50_us": 150.0,              # <=
    "e2e_p99_us": 400.0,              # <=
    "cpu_daemon_pct": 15.0,           # <=
    "cpu_emulator_pct": 20.0,         # <=
    "deadline_miss_rt_pct": 0.1,      # <=
    "lockstep_bus_steps_per_s": 5000.0,  # >=
}


def _get(obj: Any, *keys: Any) -> Any:
    for k in keys:
        if obj is None:
            return None
        obj = obj.get(k) if isinstance(obj, dict) else None
    return obj


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def assemble(*, machine: dict, quick: bool, controller_step_us: dict, codec_us: dict, bus_load_pct: dict,
             plant_free_running: dict, offline: dict, bus: dict, daemon_core_us: dict | None = None,
             wall_s: float | None = None,
             loadavg_at_end: list[float] | None = None) -> dict:
    """The JSON object of `hil bench --json` (``bus``: what :func:`hil.tools.bench.bus_runs.bus_figures` returned)."""
    lat = bus.get("latency") or {}
    machine = dict(machine)
    granted = _get(bus, "loop", "realtime", "realtime_granted") or _get(lat, "realtime", "daemon") or {}
    machine["sched_fifo_granted"] = {"daemon": granted.get("sched_fifo", False),
                                     "emulator": (_get(lat, "realtime", "emulator") or {}).get("sched_fifo", False)}
    machine["loadavg_at_end"] = loadavg_at_end
    durations = bus.get("durations_s", {})
    latency = lat.get("latency_us")
    e2e = lat.get("e2e_latency_us")
    lock_bus = _get(bus, "lockstep", "steps_per_s")
    result = {
        "machine": machine,
        "quick": quick,
        "controller_step_us": controller_step_us,
        "codec_us": codec_us,
        "daemon_core_us": daemon_core_us,
        "latency_us": None if latency is None else {**latency, "duration_s": durations.get("latency")},
        "e2e_latency_us": None if e2e is None else {**e2e, "duration_s": durations.get("latency")},
        "loop": {**(bus.get("loop") or {"realtime": None, "no_realtime": None}),
                 "duration_s": durations.get("loop_rt"), "trigger": "timer"},
        "cpu_pct": {**(lat.get("cpu_pct") or {"daemon": None, "emulator": None}),
                    "duration_s": durations.get("latency"),
                    "emulator_free_running": plant_free_running},
        "lockstep_steps_per_s": {"bus": lock_bus, "in_process": offline.get("steps_per_s"),
                                 "in_process_over_bus": _ratio(offline.get("steps_per_s"), lock_bus),
                                 "bus_run": bus.get("lockstep"), "in_process_run": offline},
        "bus_load_pct": bus_load_pct,
        "problems": bus.get("problems", {}),
        "faulted_runs": bus.get("faulted", {}),
        "wall_s": wall_s,
    }
    result["targets"] = [asdict(r) for r in rows(result)]
    return result


# ------------------------------------------------------------------ the table

@dataclass(frozen=True)
class Row:
    figure: str
    measured: str           # as printed
    target: str             # "-" when the figure has none
    met: bool | None        # None: no target, or not measured; False too when the run behind it faulted
    value: float | None = None
    run: str | None = None  # the bus run the figure comes from (hil.tools.bench.bus_runs), None: in-process


def _num(v: float | None, digits: int = 1) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{v:.{digits}f}"


def _check(value: float | None, op: str, limit: float) -> bool | None:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    return value <= limit if op == "<=" else value >= limit


def _row(figure: str, measured: str, value: float | None, op: str | None = None, limit: float | None = None,
         unit: str = "", run: str | None = None) -> Row:
    if op is None:
        return Row(figure, measured, "-", None, value, run)
    return Row(figure, measured, f"{op} {limit:g}{unit}", _check(value, op, limit), value, run)


def _faulted(row: Row, faulted: dict[str, list[str]]) -> Row:
    """A row whose bus run faulted: said so beside the figure, and its target not met."""
    if row.run is None or row.run not in faulted:
        return row
    return Row(row.figure, f"{row.measured} (run {row.run} faulted)", row.target,
               None if row.target == "-" else False, row.value, row.run)


def targets_met(r: dict) -> bool:
    """Every target met (or without a figure) and no bus run faulted: the exit status of `hil bench`."""
    return not r.get("faulted_runs") and all(row["met"] is not False for row in r.get("targets") or [])


def rows(r: dict) -> list[Row]:
    """Every figure of the result beside its target (not met where the run behind it faulted)."""
    return [_faulted(row, r.get("faulted_runs") or {}) for row in _rows(r)]


def _rows(r: dict) -> list[Row]:
    t = TARGETS
    out: list[Row] = []
    for law, fig in (r.get("controller_step_us") or {}).items():
        med, p99 = fig.get("median"), fig.get("p99")
        text = f"{_num(med, 2)} us (p99 {_num(p99, 2)})"
        if law == "ardsc":
            out.append(_row(f"controller step {law}, median", text, med, "<=", t["ardsc_step_median_us"], " us"))
        else:
            out.append(_row(f"controller step {law}, median", text, med))
    for msg, ops in (r.get("codec_us") or {}).items():
        for op, fig in ops.items():
            text = f"{_num(fig['hil'], 2)} us vs cantools {_num(fig['cantools'], 2)} us = {fig['ratio']:.2f}x"
            out.append(_row(f"codec {op} {msg}", text, fig["ratio"], "<=", t["codec_ratio"], "x cantools"))
    core = _get(r, "daemon_core_us", "encoder_to_command") or {}
    out.append(_row("daemon core in-process, encoder -> command", f"{_num(core.get('median'))} us "
                    f"(p99 {_num(core.get('p99'))})", core.get("median")))
    for key, label, target in (("latency_us", "daemon latency", "latency"), ("e2e_latency_us", "sample -> command", "e2e")):
        lat = r.get(key) or {}
        for q in ("p50", "p99"):
            out.append(_row(f"{label} {q}", f"{_num(lat.get(q))} us", lat.get(q), "<=", t[f"{target}_{q}_us"], " us",
                            run="latency"))
        out.append(_row(f"{label} p99.9 / max", f"{_num(lat.get('p99.9'))} / {_num(lat.get('max'))} us",
                        lat.get("p99.9"), run="latency"))
    loop = r.get("loop") or {}
    for key, label, run in (("realtime", "real-time on", "loop_rt"), ("no_realtime", "real-time off", "loop_no_rt")):
        fig = loop.get(key)
        jit = (fig or {}).get("jitter_us") or {}
        out.append(_row(f"timer jitter p99 / max, {label}",
                        f"{_num(jit.get('p99'))} / {_num(jit.get('max'))} us", jit.get("p99"), run=run))
        miss = (fig or {}).get("deadline_miss_pct")
        text = f"{_num(miss, 3)} % ({(fig or {}).get('deadline_misses', 'n/a')} of {(fig or {}).get('deadlines', 'n/a')})"
        faults = (fig or {}).get("faults") or []
        if faults:
            text += f", fault {faults[0]['code']} at {faults[0]['t_s']:.1f} s"
        if key == "realtime":
            out.append(_row(f"deadline misses, {label}", text, miss, "<=", t["deadline_miss_rt_pct"], " %", run=run))
        else:
            out.append(_row(f"deadline misses, {label}", text, miss, run=run))
    cpu = r.get("cpu_pct") or {}
    out.append(_row("cpu daemon at 1 kHz", f"{_num(cpu.get('daemon'))} % of a core", cpu.get("daemon"), "<=",
                    t["cpu_daemon_pct"], " %", run="latency"))
    out.append(_row("cpu emulator at 1 kHz", f"{_num(cpu.get('emulator'))} % of a core", cpu.get("emulator"), "<=",
                    t["cpu_emulator_pct"], " %", run="latency"))
    free = cpu.get("emulator_free_running") or {}
    out.append(_row("emulator plant free-running", f"{_num(free.get('real_time_factor'))}x real time",
                    free.get("real_time_factor")))
    lock = r.get("lockstep_steps_per_s") or {}
    out.append(_row("lock-step over the bus", f"{_num(lock.get('bus'), 0)} steps/s", lock.get("bus"), ">=",
                    t["lockstep_bus_steps_per_s"], " steps/s", run="lockstep"))
    out.append(_row("lock-step in-process (hil sim)",
                    f"{_num(lock.get('in_process'), 0)} steps/s = {_num(lock.get('in_process_over_bus'))}x the bus",
                    lock.get("in_process")))
    load = r.get("bus_load_pct") or {}
    for rate, fig in load.items():
        if isinstance(fig, dict) and "load_pct" in fig:  # "500000", or "1000000/5000000" (CAN FD nominal/data)
            at = " / ".join(f"{int(x) // 1000} kbit/s" for x in rate.split("/"))
            out.append(_row(f"bus load at {at}, {load['loop_rate_Hz']:g} Hz loop",
                            f"{fig['load_pct']:.1f} % (max loop {fig['max_loop_rate_Hz']:.0f} Hz)", fig["load_pct"]))
    return out


def table(r: dict) -> str:
    """The human-readable output: the machine, then figure / measured / target / met."""
    m = r["machine"]
    fifo = m.get("sched_fifo_granted") or {}
    lines = [
        f"machine: {m['cpu']}, {m['cores']} cores ({m.get('cores_usable')} usable), kernel {m['kernel']}, "
        f"Python {m['python']}, {m['date']}",
        f"SCHED_FIFO: allowed {'yes' if m.get('sched_fifo_allowed') else 'no'}, granted to daemon "
        f"{fifo.get('daemon') or 'no'}, emulator {fifo.get('emulator') or 'no'}; load average at start "
        f"{m.get('loadavg_at_start')}, at end {m.get('loadavg_at_end')}"
        + ("  (quick run: short samples)" if r.get("quick") else ""),
    ]
    rs = [Row(**x) if isinstance(x, dict) else x for x in r.get("targets") or rows(r)]
    w1 = max(len("figure"), *(len(x.figure) for x in rs))
    w2 = max(len("measured"), *(len(x.measured) for x in rs))
    w3 = max(len("target"), *(len(x.target) for x in rs))
    lines.append(f"{'figure':<{w1}}  {'measured':<{w2}}  {'target':<{w3}}  met")
    lines.append(f"{'-' * w1}  {'-' * w2}  {'-' * w3}  ---")
    for x in rs:
        met = "-" if x.target == "-" else ("yes" if x.met else ("n/a" if x.met is None else "no"))
        lines.append(f"{x.figure:<{w1}}  {x.measured:<{w2}}  {x.target:<{w3}}  {met}")
    load = r.get("bus_load_pct") or {}
    if load:
        lines.append(f"bus load: {load.get('formula')} [{load.get('source')}]")
    for run, problems in (r.get("problems") or {}).items():
        for p in problems:
            lines.append(f"note: run {run}: {p}")
    for run, why in (r.get("faulted_runs") or {}).items():
        lines.append(f"faulted: run {run}: {'; '.join(why)} (its targets are not met)")
    return "\n".join(lines)


def markdown(r: dict) -> str:
    """The same table as Markdown (for docs/performance.md), the machine line above it."""
    m = r["machine"]
    fifo = m.get("sched_fifo_granted") or {}
    head = (f"Machine: {m['cpu']}, {m['cores']} cores, kernel {m['kernel']}, Python {m['python']}; "
            f"SCHED_FIFO granted: daemon {fifo.get('daemon') or 'no'}, emulator {fifo.get('emulator') or 'no'}; "
            f"load average {m.get('loadavg_at_start')} at start; {m['date']}"
            + (" (--quick)" if r.get("quick") else "") + ".")
    lines = [head, "", "| figure | measured | target | met |", "| --- | --- | --- | --- |"]
    for x in (Row(**d) if isinstance(d, dict) else d for d in r.get("targets") or rows(r)):
        met = "-" if x.target == "-" else ("yes" if x.met else ("n/a" if x.met is None else "**no**"))
        lines.append(f"| {x.figure} | {x.measured} | {x.target} | {met} |")
    return "\n".join(lines)
