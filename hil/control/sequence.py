"""Test sequences (`hil test SEQUENCE.yaml`, a daemon's `trajectory.profile` of kind ``sequence``): segments of
reference motion in order, each with pass criteria (judged by hil.tools.sequence.evaluate).

A sequence file::

    name: acceptance                     # optional (default: the file's name)
    transition_s: 1.0                    # a minimum-jerk move inserted where a segment starts elsewhere
    segments:
      - {kind: hold, duration_s: 1.0}
      - {kind: move, to_m: 0.05, duration_s: 0.5}
      - kind: steps                      # the keys of trajectory.profile's kinds (hil.control.profiles)
        levels_m: [0.05, 0.1, 0.0]
        pass: {overshoot_pct_max: 5, settling_s_max: 0.8, steady_error_mm_max: 0.05}
      - kind: chirp
        amplitude_m: 0.0005
        f0_Hz: 0.2
        f1_Hz: 40.0
        duration_s: 30.0
        pass: {bandwidth_Hz_min: 10}
      - {kind: sine, amplitude_m: 0.3, frequency_Hz: 0.2, cycles: 2, pass: {max_error_mm: 1.0}}
      - {kind: file, path: drive.csv, pass: {rms_mm_max: 0.5}}

Kinds: ``hold`` (``duration_s``), ``move`` (``to_m``, ``duration_s``), ``sine`` (``amplitude_m``,
``frequency_Hz``, ``cycles``, ``offset_m``; faded in and out over ``taper_s`` so it starts and ends at
rest), and every kind of ``trajectory.profile`` (``steps``, ``ramp``, ``multisine`` with its
``duration_s``, ``chirp``, ``file``).  Criteria (``pass:``): ``max_error_mm`` and ``rms_mm_max`` on
any segment; ``overshoot_pct_max``, ``settling_s_max``, ``rise_s_max``, ``steady_error_mm_max`` on a
``steps`` segment (every step must meet them, hil.metrics.step_response); ``bandwidth_Hz_min`` on a
``chirp`` (hil.tools.frequency: a loop whose -3 dB point lies beyond the sweep meets any minimum inside it).
The whole sequence is checked like a profile before anything moves (hil.control.profiles.check_profile).
"""
from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.config import PROFILES, ChirpProfile, MultiSineProfile, parse_profile
from hil.control.profiles import Profile, hold, move, profile_of
from hil.errors import ConfigError
from hil.schema import NON_NEGATIVE, POSITIVE, Raw, build, check, load_yaml

__all__ = ["CRITERIA", "SEGMENT_KINDS", "Segment", "TestSequence", "load_sequence"]

#: the kinds of a segment: its own, and every kind of trajectory.profile but a sequence (no sequence inside one)
SEGMENT_KINDS = ("hold", "move", "sine", *(k for k in PROFILES if k != "sequence"))

#: criteria of ``pass:``: name -> (figure, "max" or "min", the segment kinds it applies to (None: any))
CRITERIA: dict[str, tuple[str, str, frozenset[str] | None]] = {
    "max_error_mm": ("max |e| [mm]", "max", None),
    "rms_mm_max": ("e_rms [mm]", "max", None),
    "overshoot_pct_max": ("overshoot [%]", "max", frozenset({"steps"})),
    "settling_s_max": ("settling 2 % [s]", "max", frozenset({"steps"})),
    "rise_s_max": ("rise 10-90 % [s]", "max", frozenset({"steps"})),
    "steady_error_mm_max": ("|steady error| [mm]", "max", frozenset({"steps"})),
    "bandwidth_Hz_min": ("-3 dB bandwidth [Hz]", "min", frozenset({"chirp"})),
}


@dataclass(frozen=True)
class _Hold:
    duration_s: float = check(POSITIVE)


@dataclass(frozen=True)
class _Move:
    to_m: float
    duration_s: float = check(POSITIVE)


@dataclass(frozen=True)
class _Sine:
    amplitude_m: float = check(NON_NEGATIVE)
    frequency_Hz: float = check(POSITIVE)
    cycles: float = check(POSITIVE, default=1.0)
    offset_m: float = 0.0
    taper_s: float = check(POSITIVE, default=0.5)


@dataclass(frozen=True)
class Segment:
    """One segment: its kind, its profile (times from 0), where it sits in the sequence, its criteria."""

    index: int
    kind: str
    name: str
    profile: Profile
    start_s: float
    criteria: dict[str, float]
    inserted: bool = False  # a move the sequence inserted to join two segments

    @property
    def end_s(self) -> float:
        return self.start_s + (self.profile.duration_s or 0.0)


@dataclass(frozen=True)
class TestSequence:
    """The segments in order as one profile: ``profile.sample(t)`` over the whole sequence."""

    name: str
    source: str
    segments: tuple[Segment, ...]
    profile: Profile = field(repr=False)

    @property
    def duration_s(self) -> float:
        return self.segments[-1].end_s if self.segments else 0.0


def _segment_profile(kind: str, spec: dict[str, Any], x0: float, file: str, key: str) -> Profile:
    if kind == "hold":
        return hold(x0, build(_Hold, spec, file, key).duration_s)
    if kind == "move":
        m = build(_Move, spec, file, key)
        return move(x0, m.to_m, m.duration_s)
    if kind == "sine":
        s = build(_Sine, spec, file, key)
        duration = s.cycles / s.frequency_Hz
        if 2.0 * s.taper_s > duration:
            raise ConfigError(file, f"{key}.taper_s", f"at most half the segment ({duration / 2:g} s)", s.taper_s)
        return profile_of(ChirpProfile(s.amplitude_m, s.frequency_Hz, s.frequency_Hz, duration, "linear", s.taper_s,
                                       s.offset_m))
    if kind == "multisine":
        rest = {k: v for k, v in spec.items() if k != "duration_s"}
        duration = spec.get("duration_s")
        if not isinstance(duration, (int, float)) or isinstance(duration, bool) or not duration > 0:
            raise ConfigError(file, f"{key}.duration_s", "a positive number of seconds (a multisine never ends)",
                              duration if duration is not None else Raw("nothing"))
        p = profile_of(build(MultiSineProfile, rest, file, key))
        return Profile(p.kind, p.sample, float(duration))
    return profile_of(parse_profile({"kind": kind, **spec}, file, key))


def load_sequence(path: str | Path) -> TestSequence:
    """The checked sequence of ``path`` (a ConfigError names the file, ``segments[i].key`` and what was wanted)."""
    data = load_yaml(path)
    file = str(path)
    known = {"name", "transition_s", "segments"}
    for k in data:
        if k not in known:
            raise ConfigError(file, k, "one of the known keys (name, segments, transition_s)", Raw("an unknown key"))
    items = data.get("segments")
    if not isinstance(items, list) or not items:
        raise ConfigError(file, "segments", "a list of segments {kind: ..., pass: {...}}", items)
    transition = data.get("transition_s", 1.0)
    if isinstance(transition, bool) or not isinstance(transition, (int, float)) or not transition > 0:
        raise ConfigError(file, "transition_s", "a positive number of seconds", transition)
    kinds = list(SEGMENT_KINDS)
    segments: list[Segment] = []
    t, x = 0.0, 0.0
    for i, item in enumerate(items):
        key = f"segments[{i}]"
        if not isinstance(item, dict) or item.get("kind") not in kinds:
            got = item.get("kind") if isinstance(item, dict) else item
            raise ConfigError(file, f"{key}.kind" if isinstance(item, dict) else key,
                              "a segment: kind one of " + ", ".join(kinds), got)
        kind = item["kind"]
        criteria = _criteria(item.get("pass") or {}, kind, file, f"{key}.pass")
        spec = {k: v for k, v in item.items() if k not in ("kind", "pass", "name")}
        profile = _segment_profile(kind, spec, x, file, key)
        x_start = profile.sample(0.0)[0]
        if abs(x_start - x) > 1e-9:  # starts elsewhere: joined by a minimum-jerk move from rest to rest
            joint = move(x, x_start, float(transition))
            segments.append(Segment(len(segments), "move", f"move to {x_start:g} m (inserted)", joint, t, {}, True))
            t += float(transition)
        segments.append(Segment(len(segments), kind, str(item.get("name") or f"{i + 1}: {kind}"), profile, t,
                                criteria))
        t += profile.duration_s or 0.0
        x = profile.sample(profile.duration_s or 0.0)[0]
    name = str(data.get("name") or Path(path).stem)
    return TestSequence(name, file, tuple(segments), _joined(segments))


def _criteria(given: Any, kind: str, file: str, key: str) -> dict[str, float]:
    if not isinstance(given, dict):
        raise ConfigError(file, key, "a mapping of criteria (" + ", ".join(CRITERIA) + ")", given)
    out = {}
    for name, limit in given.items():
        if name not in CRITERIA:
            raise ConfigError(file, f"{key}.{name}", "one of the criteria " + ", ".join(CRITERIA), Raw("an unknown key"))
        kinds = CRITERIA[name][2]
        if kinds is not None and kind not in kinds:
            raise ConfigError(file, f"{key}.{name}", f"a criterion of a {' or '.join(sorted(kinds))} segment", kind)
        if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not limit >= 0:
            raise ConfigError(file, f"{key}.{name}", "a number >= 0", limit)
        out[name] = float(limit)
    return out


def _joined(segments: Sequence[Segment]) -> Profile:
    starts = [s.start_s for s in segments]
    end = segments[-1].end_s

    def sample(t_s: float) -> tuple[float, float]:
        k = max(0, bisect.bisect_right(starts, t_s) - 1)
        seg = segments[k]
        return seg.profile.sample(t_s - seg.start_s)

    def segment(t_s: float) -> str:
        seg = segments[max(0, bisect.bisect_right(starts, t_s) - 1)]
        inner = seg.profile.segment(t_s - seg.start_s) if seg.profile.segment is not None else None
        return f"segment {seg.name}" + (f", {inner}" if inner else "")
    return Profile("sequence", sample, end, segment=segment)
