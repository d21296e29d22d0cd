"""Reference profiles x_d(t): the paper's sine by default, and the motions a test rig engineer brings.

Each profile is ``sample(t_s) -> (x_d in m, dx_d/dt in m/s)`` over its ``duration_s``
(None: endless, the sine) and holds its last position after it.  The
daemon's :class:`hil.control.reference.Reference` blends it in from where the
cylinder stands over ``trajectory.ramp_s``; :func:`check_profile` samples it
before anything moves against the soft limits and what the valve and the
supply allow (:class:`Capability`).

* ``sine``: eq (35), ``offset + amplitude sin(2 pi f t)`` (the same arithmetic as before profiles existed, so
  every recorded run replays bit-exact);
* ``steps``: levels held ``hold_s`` each, joined by minimum-jerk moves of ``transition_s`` (the quintic
  smoothstep: position, velocity and acceleration continuous);
* ``ramp``: points joined at ``speed_m_s`` with trapezoidal velocity (``accel_m_s2``), ``hold_s`` at each;
* ``multisine``: a sum of sines;
* ``chirp``: a sine sweeping ``f0_Hz`` to ``f1_Hz`` over ``duration_s``, linear or logarithmic, its amplitude
  faded in and out over ``taper_s`` so that it starts and ends at rest;
* ``file``: a CSV of ``time_s, position_m`` (and optionally ``velocity_m_s``), interpolated by cubic Hermite
  pieces (the velocities given, else Catmull-Rom slopes): position and velocity continuous.
"""
from __future__ import annotations

import bisect
import csv
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.config import (ChirpProfile, ControllerConfig, FileProfile, LimitsConfig, MultiSineProfile, RampProfile,
                        SequenceProfile, StepsProfile, Trajectory)
from hil.errors import ConfigError
from hil.schema import Raw

__all__ = ["Capability", "Profile", "check_profile", "hold", "make_profile", "move", "profile_of", "refusal"]

Sample = Callable[[float], tuple[float, float]]


@dataclass(frozen=True)
class Profile:
    """A reference: its sample function and how long it moves (None: endless)."""

    kind: str
    sample: Sample
    duration_s: float | None
    period_s: float | None = None  # an endless periodic one: the span a check samples
    segment: Callable[[float], str] | None = None  # which part of the profile a time falls in, for a person
    #: the steps of a step series: (start s, end s (the next step's start or the end), from m, to m), for the
    #: step-response figures (hil.metrics.step_response)
    moves: tuple[tuple[float, float, float, float], ...] = ()
    #: a chirp's sweep (f0, f1) in Hz: the band its frequency response holds (hil.tools.frequency)
    band_Hz: tuple[float, float] | None = None

    @property
    def span_s(self) -> float:
        """What a check samples: the whole profile, or one period of an endless one."""
        return self.duration_s if self.duration_s is not None else (self.period_s or 0.0)

    def envelope_m(self, step_s: float = 1e-3) -> tuple[float, float]:
        """The lowest and the highest position over :attr:`span_s` (sampled every ``step_s``)."""
        xs = [self.sample(min(k * step_s, self.span_s))[0] for k in range(int(math.ceil(self.span_s / step_s)) + 1)]
        return min(xs), max(xs)


def _smooth(r: float) -> tuple[float, float]:
    """The quintic smoothstep and its derivative at r in [0, 1] (minimum jerk from rest to rest)."""
    return r * r * r * (10.0 - 15.0 * r + 6.0 * r * r), 30.0 * r * r * (1.0 - r) * (1.0 - r)


def _sine(tr: Trajectory) -> Profile:
    amplitude, omega, offset = tr.amplitude_m, 2.0 * math.pi * tr.frequency_Hz, tr.offset_m

    def sample(t_s: float) -> tuple[float, float]:
        wt = omega * t_s
        return offset + amplitude * math.sin(wt), amplitude * omega * math.cos(wt)
    return Profile("sine", sample, None, 1.0 / tr.frequency_Hz if tr.frequency_Hz > 0 else None)


def _steps(p: StepsProfile) -> Profile:
    levels, hold, move = p.levels_m, p.hold_s, p.transition_s
    cycle = hold + move

    def sample(t_s: float) -> tuple[float, float]:
        k = int(t_s // cycle) if t_s > 0 else 0
        if k >= len(levels) - 1:
            return levels[-1], 0.0
        into = t_s - k * cycle
        if into <= hold:
            return levels[k], 0.0
        s, ds = _smooth((into - hold) / move)
        gap = levels[k + 1] - levels[k]
        return levels[k] + gap * s, gap * ds / move

    def segment(t_s: float) -> str:
        k = min(int(t_s // cycle), len(levels) - 1)
        if k == len(levels) - 1 or t_s - k * cycle <= hold:
            return f"level {k + 1} ({levels[k]:g} m)"
        return f"step {k + 1} ({levels[k]:g} -> {levels[k + 1]:g} m in {move:g} s)"
    end = (len(levels) - 1) * cycle + hold
    moves = tuple((k * cycle + hold, min((k + 1) * cycle + hold, end), levels[k], levels[k + 1])
                  for k in range(len(levels) - 1))
    return Profile("steps", sample, end, segment=segment, moves=moves)


def _trapezoid(distance: float, speed: float, accel: float) -> tuple[float, Callable[[float], tuple[float, float]]]:
    """A move of ``distance`` from rest to rest at most ``speed`` and ``accel``: its duration, (x, v) at time t."""
    d, sign = abs(distance), 1.0 if distance >= 0 else -1.0
    t_acc = speed / accel
    if accel * t_acc * t_acc >= d:  # never reaches the speed: a triangle
        t_acc = math.sqrt(d / accel)
        speed = accel * t_acc
    t_cruise = (d - accel * t_acc * t_acc) / speed if speed > 0 else 0.0
    total = 2.0 * t_acc + t_cruise

    def at(t: float) -> tuple[float, float]:
        if t <= t_acc:
            return sign * 0.5 * accel * t * t, sign * accel * t
        if t <= t_acc + t_cruise:
            return sign * (0.5 * accel * t_acc * t_acc + speed * (t - t_acc)), sign * speed
        r = max(0.0, total - t)
        return sign * (d - 0.5 * accel * r * r), sign * accel * r
    return total, at


def _ramp(p: RampProfile) -> Profile:
    starts, moves, t = [], [], 0.0
    for a, b in zip(p.points_m, p.points_m[1:]):
        t += p.hold_s
        duration, at = _trapezoid(b - a, p.speed_m_s, p.accel_m_s2)
        starts.append(t)
        moves.append((a, duration, at))
        t += duration
    end = t + p.hold_s

    def sample(t_s: float) -> tuple[float, float]:
        k = bisect.bisect_right(starts, t_s) - 1
        if k < 0:
            return p.points_m[0], 0.0
        a, duration, at = moves[k]
        into = t_s - starts[k]
        if into >= duration:
            return p.points_m[k + 1], 0.0
        x, v = at(into)
        return a + x, v

    def segment(t_s: float) -> str:
        k = max(0, bisect.bisect_right(starts, t_s) - 1)
        return f"move {k + 1} ({p.points_m[k]:g} -> {p.points_m[k + 1]:g} m at {p.speed_m_s:g} m/s)"
    return Profile("ramp", sample, end, segment=segment)


def _multisine(p: MultiSineProfile) -> Profile:
    parts = [(a, 2.0 * math.pi * f, phase) for a, f, phase in
             zip(p.amplitudes_m, p.frequencies_Hz, p.phases_rad or (0.0,) * len(p.amplitudes_m))]

    def sample(t_s: float) -> tuple[float, float]:
        x, v = p.offset_m, 0.0
        for a, w, phase in parts:
            x += a * math.sin(w * t_s + phase)
            v += a * w * math.cos(w * t_s + phase)
        return x, v
    slowest = min(p.frequencies_Hz)
    return Profile("multisine", sample, None, 1.0 / slowest)


def _chirp(p: ChirpProfile) -> Profile:
    f0, f1, span, taper = p.f0_Hz, p.f1_Hz, p.duration_s, p.taper_s
    log = p.sweep == "logarithmic"
    k = math.log(f1 / f0) / span if log else (f1 - f0) / span

    def phase(t: float) -> tuple[float, float]:
        """Phase in rad and its rate in rad/s."""
        if log:
            return 2.0 * math.pi * f0 * (math.exp(k * t) - 1.0) / k, 2.0 * math.pi * f0 * math.exp(k * t)
        return 2.0 * math.pi * (f0 * t + 0.5 * k * t * t), 2.0 * math.pi * (f0 + k * t)

    def envelope(t: float) -> tuple[float, float]:
        """The amplitude's fade in and out (minimum jerk over taper_s each) and its rate."""
        if t < taper:
            w, dw = _smooth(t / taper)
            return w, dw / taper
        if t > span - taper:
            w, dw = _smooth((span - t) / taper)
            return w, -dw / taper
        return 1.0, 0.0

    def sample(t_s: float) -> tuple[float, float]:
        if t_s <= 0.0 or t_s >= span:
            return p.offset_m, 0.0
        w, dw = envelope(t_s)
        ph, rate = phase(t_s)
        a = p.amplitude_m
        return p.offset_m + a * w * math.sin(ph), a * (dw * math.sin(ph) + w * rate * math.cos(ph))

    def segment(t_s: float) -> str:
        return f"the sweep at {phase(t_s)[1] / (2.0 * math.pi):.3g} Hz"
    return Profile("chirp", sample, span, segment=segment, band_Hz=(min(f0, f1), max(f0, f1)))


def _file(p: FileProfile) -> Profile:
    t, x, v = _read_csv(Path(p.path))
    n = len(t)
    if v is None:  # Catmull-Rom slopes, one-sided at the ends
        v = [(x[min(i + 1, n - 1)] - x[max(i - 1, 0)]) / (t[min(i + 1, n - 1)] - t[max(i - 1, 0)]) for i in range(n)]

    def sample(t_s: float) -> tuple[float, float]:
        if t_s <= t[0]:
            return x[0], v[0] if t_s == t[0] else 0.0
        if t_s >= t[-1]:
            return x[-1], 0.0
        i = bisect.bisect_right(t, t_s) - 1
        h = t[i + 1] - t[i]
        s = (t_s - t[i]) / h
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
        pos = h00 * x[i] + h10 * h * v[i] + h01 * x[i + 1] + h11 * h * v[i + 1]
        vel = (d00 * x[i] + d01 * x[i + 1]) / h + d10 * v[i] + d11 * v[i + 1]
        return pos, vel

    def segment(t_s: float) -> str:
        i = max(0, min(bisect.bisect_right(t, t_s) - 1, n - 2))
        return f"{Path(p.path).name} rows {i + 2}..{i + 3} (header row 1)"
    return Profile("file", sample, t[-1], segment=segment)


def _read_csv(path: Path) -> tuple[list[float], list[float], list[float] | None]:
    """time_s, position_m and maybe velocity_m_s columns; ConfigError naming the file and row otherwise."""
    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(path, "(file)", "a readable CSV file (time_s, position_m[, velocity_m_s])", str(exc)) \
            from None
    header = [h.strip() for h in rows[0]] if rows else []
    if header[:2] != ["time_s", "position_m"] or header[2:] not in ([], ["velocity_m_s"]):
        raise ConfigError(path, "row 1", "the header time_s,position_m (and optionally velocity_m_s)",
                          ",".join(header)[:80])
    t: list[float] = []
    x: list[float] = []
    v: list[float] = []
    for number, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        try:
            values = [float(c) for c in row]
        except ValueError:
            raise ConfigError(path, f"row {number}", "numbers", ",".join(row)[:80]) from None
        if len(values) != len(header) or not all(math.isfinite(c) for c in values):
            raise ConfigError(path, f"row {number}", f"{len(header)} finite numbers", ",".join(row)[:80])
        if t and values[0] <= t[-1]:
            raise ConfigError(path, f"row {number}", f"a time after {t[-1]:g} s (strictly increasing)", values[0])
        t.append(values[0])
        x.append(values[1])
        if len(values) == 3:
            v.append(values[2])
    if len(t) < 2 or t[0] != 0.0:
        raise ConfigError(path, "(file)", "at least two rows, the first at time_s = 0", len(t))
    return t, x, (v or None)


def make_profile(tr: Trajectory) -> Profile:
    """The profile of a ``trajectory`` section: its ``profile:`` entry, else the sine of eq (35)."""
    return _sine(tr) if tr.profile is None else profile_of(tr.profile)


def profile_of(p: StepsProfile | RampProfile | MultiSineProfile | ChirpProfile | FileProfile | SequenceProfile) \
        -> Profile:
    """The profile a profile section describes (one of hil.config.PROFILES)."""
    if isinstance(p, SequenceProfile):
        from hil.control.sequence import load_sequence  # it builds its segments with this module
        return load_sequence(p.path).profile
    if isinstance(p, StepsProfile):
        return _steps(p)
    if isinstance(p, RampProfile):
        return _ramp(p)
    if isinstance(p, MultiSineProfile):
        return _multisine(p)
    if isinstance(p, ChirpProfile):
        return _chirp(p)
    return _file(p)


@dataclass(frozen=True)
class Capability:
    """What the cylinder can follow, from the controller's own model (theta_initial, eq (6)) and geometry: the
    stroke's soft limits; the speed with the valve fully open and the supply across it, kq u_max sqrt(p_s) / A
    (theta5/theta3 = kq/A1 extending, theta5/theta6 = kq/A2 retracting); the acceleration of the supply on the
    full area, p_s A / m (theta1 = 1/m)."""

    position_min_m: float
    position_max_m: float
    speed_out_m_s: float
    speed_in_m_s: float
    accel_out_m_s2: float
    accel_in_m_s2: float

    @classmethod
    def of(cls, limits: LimitsConfig, controller: ControllerConfig) -> Capability:
        th = controller.adaptation_of().theta_initial  # the running gain set's model of the plant
        geo, u = controller.geometry, controller.u_max_V
        flow = th[4] * u * math.sqrt(geo.supply_pressure_Pa)  # beta kq u sqrt(ps): over beta A gives the speed
        return cls(limits.position_min_m, limits.position_max_m, flow / th[2], flow / th[5],
                   th[0] * geo.supply_pressure_Pa * geo.area_cap_m2, th[0] * geo.supply_pressure_Pa * geo.area_rod_m2)


def hold(x_m: float, duration_s: float) -> Profile:
    """Standing at ``x_m`` for ``duration_s``."""
    return Profile("hold", lambda _t: (x_m, 0.0), duration_s)


def move(a_m: float, b_m: float, duration_s: float) -> Profile:
    """From rest at ``a_m`` to rest at ``b_m`` in ``duration_s``, minimum jerk."""
    gap = b_m - a_m

    def sample(t_s: float) -> tuple[float, float]:
        if t_s >= duration_s:
            return b_m, 0.0
        if t_s <= 0.0:
            return a_m, 0.0
        s, ds = _smooth(t_s / duration_s)
        return a_m + gap * s, gap * ds / duration_s
    return Profile("move", sample, duration_s)


def check_profile(profile: Profile, can: Capability, *, step_s: float = 1e-3) -> tuple[float, str, float] | None:
    """Sample ``profile`` every ``step_s`` over :attr:`Profile.span_s`: None when the cylinder can follow it,
    else (time in s, what is exceeded, the value)."""
    end = profile.span_s
    n = max(1, int(math.ceil(end / step_s)))
    prev_v = None
    for k in range(n + 1):
        t = min(k * step_s, end)
        x, v = profile.sample(t)
        if not can.position_min_m <= x <= can.position_max_m:
            return t, f"the position leaves the soft limits [{can.position_min_m:g}, {can.position_max_m:g}] m", x
        if v > can.speed_out_m_s or -v > can.speed_in_m_s:
            limit = can.speed_out_m_s if v > 0 else can.speed_in_m_s
            return t, (f"the speed exceeds what the valve and the supply allow ({limit:.3g} m/s "
                       f"{'extending' if v > 0 else 'retracting'}, kq u_max sqrt(p_s) / A)"), v
        if prev_v is not None and k:
            a = (v - prev_v) / step_s
            if a > can.accel_out_m_s2 or -a > can.accel_in_m_s2:
                limit = can.accel_out_m_s2 if a > 0 else can.accel_in_m_s2
                return t, f"the acceleration exceeds what the supply allows ({limit:.3g} m/s^2, p_s A / m)", a
        prev_v = v
    return None


def refusal(tr: Trajectory, limits: LimitsConfig, controller: ControllerConfig) -> tuple[str, str, Any] | None:
    """Why the cylinder cannot follow the reference of ``tr`` (key, expected, got for a ConfigError), or None."""
    profile = make_profile(tr)
    problem = check_profile(profile, Capability.of(limits, controller))
    if problem is None:
        return None
    t, what, value = problem
    where = f" ({profile.segment(t)})" if profile.segment is not None else ""
    key = "trajectory.profile" if tr.profile is not None else "trajectory"
    return key, f"a reference the cylinder can follow: at t = {t:.3f} s{where} {what}", Raw(f"{value:.4g}")
