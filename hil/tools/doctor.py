"""`hil doctor`: can this machine hold the daemon's loop?  Measured before a valve is trusted to it.

Why: the daemon's watchdogs are wall-clock bounds (``daemon.stale_timeout_s``, the
valve amplifier's command timeout); a computer that wakes the loop up later than
one of them trips it, whatever the controller does.  In the spirit of cyclictest,
with the daemon config's own real-time settings applied (:func:`hil.realtime.realtime_applied`),
this module measures what the loop depends on:

* wake-up lateness: a loop sleeping to absolute deadlines ``start + k*period_s`` on
  ``time.perf_counter``, waiting in ``select`` with the time left as timeout (as the
  daemon's loop waits in ``select``/``recv``); percentiles in a
  :class:`~hil.metrics.DurationHistogram` and exact counts beyond each bound;
* the transport's round trip (:mod:`hil.tools.round_trip`): a ping to a child process on the
  same bus profile that sends it back;
* the machine facts that explain both (:mod:`hil.tools.machine`: PREEMPT_RT, isolated CPUs, a VM, ...).

The verdict (:func:`assess`) is a pure function of those figures, so the tests
check it on synthetic lateness.
"""
from __future__ import annotations

import math
import select
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any


from hil.config import DaemonSettings, RealtimeConfig
from hil.metrics import DurationHistogram
from hil.tools.machine import cpu_list

__all__ = ["CONFIDENCE", "EVENTS_KEPT", "HISTOGRAM_MAX_US", "VALVE_BOUND_NAME", "assess", "Bound", "bounds_of",
           "LatenessRecorder", "measure_lateness", "poisson_cdf", "rate_per_min",
           "rate_upper_per_min", "suggested_timeout_s"]

#: The valve amplifier's command timeout (``daemon.valve_command_timeout_s``): no valid ValveCommand this long
#: and it drives the spool to 0 (plant_emulator.physics.valve.ValveAmpConfig.command_timeout_s models it).
VALVE_BOUND_NAME = "valve amplifier command timeout"
#: range of the 1 us lateness and round-trip histograms; beyond it the overflow bin (the exact max is kept)
HISTOGRAM_MAX_US = 200_000
#: late wake-ups kept with their time (the first ones beyond the smallest bound), for the report
EVENTS_KEPT = 20
#: one-sided confidence of the projected rate's upper bound
CONFIDENCE = 0.95


@dataclass(frozen=True)
class Bound:
    """A wall-clock bound that a wake-up that late trips: its config key (or name) and its value in s."""

    name: str
    bound_s: float


def bounds_of(daemon: DaemonSettings) -> list[Bound]:
    """The bounds of a daemon config: stale_timeout_s, stall_timeout_s and the valve's."""
    return [Bound("daemon.stale_timeout_s", daemon.stale_timeout_s),
            Bound("daemon.stall_timeout_s", daemon.stall_timeout_s),
            Bound(VALVE_BOUND_NAME, daemon.valve_command_timeout_s)]


class LatenessRecorder:
    """Wake-up lateness in constant memory: a 1 us histogram, exact counts beyond each bound, the first events."""

    __slots__ = ("bounds", "period_s", "histogram", "beyond", "events", "periods_missed", "_smallest_s")

    def __init__(self, bounds: Sequence[Bound], period_s: float) -> None:
        if not bounds:
            raise ValueError("LatenessRecorder needs at least one bound")
        self.bounds = tuple(bounds)
        self.period_s = period_s
        self.histogram = DurationHistogram(max_us=HISTOGRAM_MAX_US)
        self.beyond = [0] * len(self.bounds)
        self.events: list[tuple[float, float]] = []  # (t_s since the start, late_s)
        self.periods_missed = 0
        self._smallest_s = min(b.bound_s for b in self.bounds)

    def record(self, late_s: float, t_s: float) -> int:
        """One wake-up ``late_s`` after its deadline at ``t_s``; returns the whole periods it missed."""
        self.histogram.record(late_s)
        if late_s > self._smallest_s:
            for i, bound in enumerate(self.bounds):
                if late_s > bound.bound_s:
                    self.beyond[i] += 1
            if len(self.events) < EVENTS_KEPT:
                self.events.append((t_s, late_s))
        missed = int(late_s / self.period_s)
        self.periods_missed += missed
        return missed

    def figures(self, measured_s: float) -> dict[str, Any]:
        """The lateness part of the report over ``measured_s`` seconds of measurement."""
        summary = self.histogram.summary()
        return {
            "measured_s": round(measured_s, 3),
            "period_s": self.period_s,
            "wakeups": summary.pop("n"),
            "periods_missed": self.periods_missed,
            "lateness_us": summary,
            "late_beyond": [{"name": b.name, "bound_s": b.bound_s, "count": n,
                             "per_min": rate_per_min(n, measured_s),
                             "per_min_upper_95": rate_upper_per_min(n, measured_s)}
                            for b, n in zip(self.bounds, self.beyond)],
            "late_events": [{"t_s": round(t, 4), "late_ms": round(late * 1e3, 3)} for t, late in self.events],
        }


def measure_lateness(recorder: LatenessRecorder, duration_s: float, *,
                     progress: Callable[[float], None] | None = None) -> float:
    """Sleep to absolute deadlines for ``duration_s``, recording every wake-up's lateness; the seconds measured.

    A wake-up late by whole periods skips those deadlines (``periods_missed``), as
    the daemon's timer loop does.  ``select`` may return a little early (its timeout
    is in whole microseconds): then it waits again for the rest.
    """
    clock, wait, record, period_s = time.perf_counter, select.select, recorder.record, recorder.period_s
    start = clock()
    end = start + duration_s
    deadline = start + period_s
    next_progress = start
    while deadline <= end:
        now = clock()
        while now < deadline:
            wait((), (), (), deadline - now)
            now = clock()
        missed = record(now - deadline, deadline - start)
        deadline += (missed + 1) * period_s
        if progress is not None and now >= next_progress:
            progress(min(1.0, (now - start) / duration_s))
            next_progress = now + 0.1
    if progress is not None:
        progress(1.0)
    return clock() - start


def rate_per_min(count: int, measured_s: float) -> float | None:
    """Events per minute over a measurement of ``measured_s`` seconds (None for none)."""
    return round(count * 60.0 / measured_s, 3) if measured_s > 0 else None


def rate_upper_per_min(count: int, measured_s: float, confidence: float = CONFIDENCE) -> float | None:
    """The one-sided upper confidence bound of a Poisson rate seen ``count`` times in ``measured_s``, per minute.

    The rate at which ``count`` or fewer events in ``measured_s`` had probability
    ``1 - confidence`` (exact Poisson; for none: -ln(0.05) = 3.0 events, the "rule of three").
    """
    if measured_s <= 0:
        return None
    alpha = 1.0 - confidence
    lo, hi = 0.0, count + 10.0 * math.sqrt(count + 1.0) + 10.0
    for _ in range(60):  # bisection on the mean: P(X <= count; mean) falls as the mean grows
        mid = 0.5 * (lo + hi)
        if poisson_cdf(count, mid) > alpha:
            lo = mid
        else:
            hi = mid
    return round(hi * 60.0 / measured_s, 3)


def poisson_cdf(k: int, mean: float) -> float:
    """P(X <= k) for X Poisson with ``mean`` (terms in log space: no underflow for large means)."""
    if mean <= 0:
        return 1.0
    log_mean = math.log(mean)
    return min(1.0, math.fsum(math.exp(i * log_mean - mean - math.lgamma(i + 1.0)) for i in range(k + 1)))


# --- the round trip -------------------------------------------------------------------------------------------


# --- the machine ----------------------------------------------------------------------------------------------


# --- the verdict ----------------------------------------------------------------------------------------------


def suggested_timeout_s(worst_s: float) -> float:
    """A bound with margin over the worst lateness seen: twice it, rounded up to the millisecond."""
    return math.ceil(round(2.0 * worst_s * 1e3, 6)) / 1e3


def assess(lateness: dict[str, Any], machine: dict[str, Any], realtime: dict[str, Any], rt_cfg: RealtimeConfig,
           round_trip: dict[str, Any] | None = None) -> dict[str, Any]:
    """The verdict: can this machine hold the config, why not, and which settings it would need.

    It can when no wake-up was late beyond any bound (``lateness["late_beyond"]``)
    in the measured time.  ``lateness`` is :meth:`LatenessRecorder.figures`,
    ``machine`` :func:`machine_facts`, ``realtime`` what :func:`hil.realtime.apply_realtime`
    granted, ``rt_cfg`` what the config asked for, ``round_trip`` :func:`ping`'s figures.
    """
    if not lateness["wakeups"]:
        return {"can_hold": False, "reasons": ["no wake-up was measured (a duration shorter than one period)"],
                "needs": [], "notes": [], "suggested_stale_timeout_s": None}
    measured_s = lateness["measured_s"]
    worst_s = lateness["lateness_us"]["max"] * 1e-6
    reasons, needs, notes = [], [], []
    for b in lateness["late_beyond"]:
        if b["count"]:
            reasons.append(f"{b['count']} wake-up{'s' if b['count'] != 1 else ''} late beyond {b['name']} "
                           f"({b['bound_s'] * 1e3:g} ms) in {measured_s:g} s, {b['per_min']:g} per minute; "
                           f"the worst {worst_s * 1e3:.2f} ms")
    can_hold = not reasons
    suggested = None
    if can_hold:
        upper = lateness["late_beyond"][0]["per_min_upper_95"]  # none beyond any bound: the same for each
        notes.append(f"no wake-up late beyond any bound in {measured_s:g} s: at {CONFIDENCE * 100:g} % confidence "
                     f"fewer than {upper:.3g} per minute beyond each; a longer run narrows it (--duration 600)")
        if not machine["preempt_rt"]:
            notes.append("not a PREEMPT_RT kernel: a clean run is evidence, not a bound on the worst case")
    else:
        if not machine["preempt_rt"]:
            needs.append(f"an RT kernel (PREEMPT_RT); this one is {machine['kernel_release']} "
                         f"({machine['kernel_version']})")
        isolated = cpu_list(machine["isolcpus"])
        wanted = set(rt_cfg.cpu_affinity)
        if not (isolated and wanted and wanted <= isolated):
            cpu = max(isolated) if isolated else max(0, (machine["cpus"] or 1) - 1)
            needs.append(f"an isolated CPU for the daemon: isolcpus={cpu} nohz_full={cpu} on the kernel command line "
                         f"and daemon.realtime.cpu_affinity: [{cpu}]")
        if not realtime.get("sched_fifo"):
            needs.append("SCHED_FIFO: daemon.realtime.sched_fifo_priority is 0" if rt_cfg.sched_fifo_priority == 0
                         else "SCHED_FIFO (refused here): CAP_SYS_NICE or an rtprio limit, as the systemd unit of "
                              "deploy/ grants")
        if rt_cfg.lock_memory and not realtime.get("mlockall"):
            needs.append("locked memory (mlockall refused here): LimitMEMLOCK=infinity, as the systemd unit of "
                         "deploy/ sets")
        if machine["virtualised"]:
            needs.append("a machine that is not a VM, or a VM with dedicated vCPUs: the hypervisor can stall the guest")
        suggested = suggested_timeout_s(worst_s)
        longer = [f"{b['name']}: {suggested:g}" for b in lateness["late_beyond"]
                  if b["count"] and b["name"].startswith("daemon.")]
        if longer:
            needs.append("longer timeouts, twice the worst wake-up rounded up to the ms: " + ", ".join(longer))
        valve_s = next((b["bound_s"] for b in lateness["late_beyond"] if b["name"] == VALVE_BOUND_NAME), math.inf)
        if suggested > valve_s:
            needs.append(f"the worst wake-up with that margin exceeds the {VALVE_BOUND_NAME} "
                         f"({valve_s * 1e3:g} ms, the amplifier's own): no timeout in our config "
                         f"can hold the loop here; the machine must get faster")
        needs.append("--lockstep for deterministic runs against the emulator (it waits for each command, so a late "
                     "wake-up trips nothing; never on a rig)")
    if round_trip and round_trip.get("measured"):
        if round_trip["lost"]:
            notes.append(f"{round_trip['lost']} of {round_trip['pings_sent']} pings lost on the bus: the daemon "
                         f"counts such losses as missed samples")
        rtt_max_us = round_trip["round_trip_us"]["max"]
        stale = lateness["late_beyond"][0]
        if rtt_max_us is not None and not math.isnan(rtt_max_us) and rtt_max_us * 1e-6 > stale["bound_s"]:
            notes.append(f"the worst round trip ({rtt_max_us / 1e3:.2f} ms) exceeds {stale['name']} "
                         f"({stale['bound_s'] * 1e3:g} ms): samples can reach the daemon older than the bound")
    return {"can_hold": can_hold, "reasons": reasons, "needs": needs, "notes": notes,
            "suggested_stale_timeout_s": suggested}
