"""The configuration sections of both processes, as typed and validated dataclasses.

SI units inside (m, m/s, Pa, N, V, s); each field name carries its unit.  The
daemon and the emulator each read one YAML file (``config/daemon.yaml``,
``config/emulator.yaml``); both use these classes, so one schema and one error
style serve both.  Numbers from the paper are cited in the shipped YAML files.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Iterator, Literal

from hil.schema import NON_NEGATIVE, POSITIVE, ConfigError, Raw, between, build, check, load_yaml
from hil.resources import DEFAULT_DAEMON_CONFIG, DEFAULT_EMULATOR_CONFIG

__all__ = ["UNIX_PATH_MAX", "Adaptation", "ControllerConfig", "CylinderGeometry", "DaemonSettings", "Disturbance",
           "DscGains", "EstimatorConfig", "GainSet", "LimitsConfig", "load_section", "load_sim_config",
           "PidGains", "PlantParams", "PlantSection", "Problems", "RealtimeConfig", "SimSection", "Trajectory",
           "PROFILES", "parse_profile", "TUNABLE_NAMES", "TunableRange", "Tuning",
           "ChirpProfile", "FileProfile", "MultiSineProfile", "RampProfile", "SequenceProfile",
           "StepsProfile"]

#: longest AF_UNIX socket path in bytes (sun_path is 108 bytes with the terminating NUL)
UNIX_PATH_MAX = 107

Problems = Iterator[tuple[str, str, Any]]


@dataclass(frozen=True)
class CylinderGeometry:
    """What is known of the cylinder from its data sheet (Table 1) and the stroke convention.

    Position x is measured from mid stroke (eq (35) swings +-0.3 m about it); the
    chamber volumes are V1 = V01 + A1*(x + volume_offset_m), V2 = V02 - A2*(x + volume_offset_m),
    i.e. measured from full retraction, so that both stay positive over the stroke.
    """

    supply_pressure_Pa: float = check(POSITIVE)
    area_cap_m2: float = check(POSITIVE)
    area_rod_m2: float = check(POSITIVE)
    volume_cap_0_m3: float = check(POSITIVE)
    volume_rod_0_m3: float = check(POSITIVE)
    volume_offset_m: float = check(NON_NEGATIVE)
    stroke_min_m: float = check()
    stroke_max_m: float = check()

    def validate(self) -> Problems:
        if not self.stroke_min_m < self.stroke_max_m:
            yield "stroke_max_m", f"a number above stroke_min_m ({self.stroke_min_m:g})", self.stroke_max_m
        v1_min = self.volume_cap_0_m3 + self.area_cap_m2 * (self.stroke_min_m + self.volume_offset_m)
        if v1_min <= 0:
            yield "volume_offset_m", "an offset that keeps V1 = V01 + A1*(x + offset) > 0 at stroke_min_m", self.volume_offset_m
        v2_min = self.volume_rod_0_m3 - self.area_rod_m2 * (self.stroke_max_m + self.volume_offset_m)
        if v2_min <= 0:
            yield "volume_offset_m", "an offset that keeps V2 = V02 - A2*(x + offset) > 0 at stroke_max_m", self.volume_offset_m

    def chamber_volumes_m3(self, x_m: float) -> tuple[float, float]:
        """(V1, V2) at position x: eq (1) with the volume offset."""
        xs = x_m + self.volume_offset_m
        return self.volume_cap_0_m3 + self.area_cap_m2 * xs, self.volume_rod_0_m3 - self.area_rod_m2 * xs


@dataclass(frozen=True)
class PlantParams:
    """The true plant of the emulator (or of `hil sim`): Table 1 and the initial state."""

    geometry: CylinderGeometry
    mass_kg: float = check(POSITIVE)
    friction_N_s_per_m: float = check(NON_NEGATIVE)
    bulk_modulus_Pa: float = check(POSITIVE)
    internal_leakage_m3_per_s_Pa: float = check(NON_NEGATIVE)
    flow_gain_m3_per_s_V_sqrtPa: float = check(POSITIVE)
    initial_position_m: float = check()
    initial_p1_Pa: float = check(NON_NEGATIVE)
    initial_p2_Pa: float = check(NON_NEGATIVE)
    step_s: float = check(between(1e-6, 0.01))
    substeps: int = check(between(1, 1000))

    def validate(self) -> Problems:
        g = self.geometry
        if not g.stroke_min_m <= self.initial_position_m <= g.stroke_max_m:
            yield ("initial_position_m", f"a position inside the stroke [{g.stroke_min_m:g}, {g.stroke_max_m:g}] m",
                   self.initial_position_m)
        for name in ("initial_p1_Pa", "initial_p2_Pa"):
            if getattr(self, name) > g.supply_pressure_Pa:
                yield name, f"a pressure <= supply_pressure_Pa ({g.supply_pressure_Pa:g})", getattr(self, name)

    @property
    def theta(self) -> tuple[float, float, float, float, float, float]:
        """The true parameter vector of eq (6): 1/m, b/m, beta*A1, beta*Ci, beta*kq, beta*A2."""
        beta, g = self.bulk_modulus_Pa, self.geometry
        return (1.0 / self.mass_kg, self.friction_N_s_per_m / self.mass_kg, beta * g.area_cap_m2,
                beta * self.internal_leakage_m3_per_s_Pa, beta * self.flow_gain_m3_per_s_V_sqrtPa,
                beta * g.area_rod_m2)


@dataclass(frozen=True)
class Disturbance:
    """f(t) = amplitude*sin(2*pi*frequency*t + phase) + offset, in N, eq (35) (case 2: 60 N at 0.4 Hz)."""

    amplitude_N: float = check(NON_NEGATIVE)
    frequency_Hz: float = check(NON_NEGATIVE)
    phase_rad: float = check(default=0.0)
    offset_N: float = check(default=0.0)

    def force_N(self, t_s: float) -> float:
        return self.amplitude_N * math.sin(2.0 * math.pi * self.frequency_Hz * t_s + self.phase_rad) + self.offset_N


@dataclass(frozen=True)
class StepsProfile:
    """Levels held ``hold_s`` each, joined by minimum-jerk moves of ``transition_s`` (hil.control.profiles)."""

    levels_m: tuple[float, ...] = check()
    hold_s: float = check(POSITIVE, default=1.0)
    transition_s: float = check(POSITIVE, default=0.5)

    def validate(self) -> Problems:
        if len(self.levels_m) < 1:
            yield "levels_m", "at least one level", list(self.levels_m)


@dataclass(frozen=True)
class RampProfile:
    """Points joined at ``speed_m_s`` with trapezoidal velocity of ``accel_m_s2``, ``hold_s`` at each."""

    points_m: tuple[float, ...] = check()
    speed_m_s: float = check(POSITIVE)
    accel_m_s2: float = check(POSITIVE, default=2.0)
    hold_s: float = check(NON_NEGATIVE, default=0.5)

    def validate(self) -> Problems:
        if len(self.points_m) < 2:
            yield "points_m", "at least two points", list(self.points_m)


@dataclass(frozen=True)
class MultiSineProfile:
    """offset + sum of amplitude_i sin(2 pi frequency_i t + phase_i)."""

    amplitudes_m: tuple[float, ...] = check(NON_NEGATIVE)
    frequencies_Hz: tuple[float, ...] = check(POSITIVE)
    phases_rad: tuple[float, ...] | None = None
    offset_m: float = 0.0

    def validate(self) -> Problems:
        n = len(self.amplitudes_m)
        if n < 1 or len(self.frequencies_Hz) != n or (self.phases_rad is not None and len(self.phases_rad) != n):
            yield "frequencies_Hz", f"one frequency (and phase) for each of the {n} amplitudes", \
                list(self.frequencies_Hz)


@dataclass(frozen=True)
class ChirpProfile:
    """A sine sweeping f0_Hz to f1_Hz over duration_s, faded in and out over taper_s (starts and ends at rest)."""

    amplitude_m: float = check(NON_NEGATIVE)
    f0_Hz: float = check(POSITIVE)
    f1_Hz: float = check(POSITIVE)
    duration_s: float = check(POSITIVE)
    sweep: Literal["linear", "logarithmic"] = "logarithmic"
    taper_s: float = check(POSITIVE, default=0.5)
    offset_m: float = 0.0

    def validate(self) -> Problems:
        if 2.0 * self.taper_s > self.duration_s:
            yield "taper_s", f"at most half the duration ({self.duration_s / 2:g} s)", self.taper_s


@dataclass(frozen=True)
class FileProfile:
    """A CSV of time_s, position_m (and optionally velocity_m_s); ``path`` relative to the config file (made
    absolute when the file is read)."""

    path: str


@dataclass(frozen=True)
class SequenceProfile:
    """A test sequence (hil.control.sequence: its segments joined in order, their pass criteria left to `hil test`);
    ``path`` relative to the config file (made absolute when the file is read)."""

    path: str


#: the profile kinds of ``trajectory.profile``, by their ``kind:``
PROFILES: dict[str, type] = {"steps": StepsProfile, "ramp": RampProfile, "multisine": MultiSineProfile,
                             "chirp": ChirpProfile, "file": FileProfile, "sequence": SequenceProfile}


def parse_profile(value: Any, file: str | Path, key: str) -> Any:
    """``trajectory.profile``: a mapping with ``kind`` (one of PROFILES) and that kind's keys."""
    if not isinstance(value, dict) or value.get("kind") not in PROFILES:
        got = value.get("kind") if isinstance(value, dict) else value
        raise ConfigError(file, f"{key}.kind" if isinstance(value, dict) else key,
                          "a profile: kind one of " + ", ".join(PROFILES) + " (none: the sine above)", got)
    profile = build(PROFILES[value["kind"]], {k: v for k, v in value.items() if k != "kind"}, file, key)
    if isinstance(profile, (FileProfile, SequenceProfile)) and not Path(profile.path).is_absolute():
        profile = type(profile)(str((Path(file).parent / profile.path).resolve()))  # relative to its config file
    return profile


@dataclass(frozen=True)
class Trajectory:
    """x_d(t) = offset + amplitude*sin(2*pi*frequency*t), eq (35): 0.3 m at 0.2 Hz (0.4*pi rad/s); or a
    ``profile`` (hil.control.profiles), blended in from the start position over ``ramp_s`` all the same."""

    amplitude_m: float = check(NON_NEGATIVE)
    frequency_Hz: float = check(NON_NEGATIVE)
    offset_m: float = check(default=0.0)
    ramp_s: float = check(NON_NEGATIVE, default=2.0)
    profile: Any = check(default=None, parse=parse_profile)


@dataclass(frozen=True)
class PidGains:
    """u = kp*e + ki*int(e) + kd*de/dt with e = x_d - x, clamped to +-u_max with anti-windup."""

    kp_V_per_m: float = check(NON_NEGATIVE)
    ki_V_per_m_s: float = check(NON_NEGATIVE)
    kd_V_s_per_m: float = check(NON_NEGATIVE)


@dataclass(frozen=True)
class DscGains:
    """Gains of the dynamic surface law, eqs (10)-(20), and of its smooth robust terms (docs/control.md)."""

    k1_per_s: float = check(POSITIVE)
    k2_per_s: float = check(POSITIVE)
    k3_m_per_s_sqrtPa: float = check(POSITIVE)
    tau2_s: float = check(POSITIVE)
    tau3_s: float = check(POSITIVE)
    eps2_m2_per_s3: float = check(POSITIVE)
    eps3_N2_per_s: float = check(POSITIVE)
    disturbance_bound_m_s2: float = check(NON_NEGATIVE)


@dataclass(frozen=True)
class TunableRange:
    """What `hil ctl set` accepts for one parameter: a value in [min, max], in the parameter's own unit."""

    min: float
    max: float

    def validate(self) -> Problems:
        if not self.min < self.max:
            yield "max", f"a bound above min ({self.min:g})", self.max


#: the names `controller.tuning.parameters` may hold: ``law.`` and a gain of one of the laws
TUNABLE_NAMES = tuple(f"law.{f.name}" for cls in (PidGains, DscGains) for f in fields(cls))


@dataclass(frozen=True)
class Tuning:
    """The gains `hil ctl set` may change on a running daemon, each within its range; a change is ramped in over
    ``ramp_s`` from the value in force, so the command does not jump (hil.daemon.tuning)."""

    ramp_s: float = check(POSITIVE, default=0.5)
    parameters: dict[str, TunableRange] = field(default_factory=dict)

    def validate(self) -> Problems:
        for name in self.parameters:
            if name not in TUNABLE_NAMES:
                yield f"parameters.{name}", "a gain of a law: " + ", ".join(TUNABLE_NAMES), Raw("an unknown name")


@dataclass(frozen=True)
class Adaptation:
    """Parameter estimates of eq (6): initial values, bounds of eq (7) and the rates Gamma of eq (23)."""

    theta_initial: tuple[float, ...] = check(length=6)
    theta_min: tuple[float, ...] = check(POSITIVE, length=6)
    theta_max: tuple[float, ...] = check(POSITIVE, length=6)
    gamma: tuple[float, ...] = check(NON_NEGATIVE, length=6)

    def validate(self) -> Problems:
        for i, (lo, x0, hi) in enumerate(zip(self.theta_min, self.theta_initial, self.theta_max)):
            if not lo <= hi:
                yield f"theta_max[{i}]", f"a bound >= theta_min[{i}] ({lo:g})", hi
            elif not lo <= x0 <= hi:
                yield f"theta_initial[{i}]", f"a value inside [theta_min, theta_max] = [{lo:g}, {hi:g}]", x0


@dataclass(frozen=True)
class GainSet:
    """One set of gains per law; ``adaptation``: the eq (7) bounds and the rates of eq (23) this set was tuned with
    (the DSC laws' robust terms scale with the bounds' widths, so gains and bounds go together), None: the
    controller's own ``adaptation``."""

    pid: PidGains
    rc: DscGains
    ardsc: DscGains
    adaptation: Adaptation | None = None


@dataclass(frozen=True)
class ControllerConfig:
    law: Literal["pid", "rc", "ardsc"]
    gains: str
    period_s: float = check(between(1e-5, 0.1))
    u_max_V: float = check(POSITIVE)
    geometry: CylinderGeometry
    adaptation: Adaptation
    gain_sets: dict[str, GainSet]
    tuning: Tuning = field(default_factory=Tuning)

    def validate(self) -> Problems:
        if self.gains not in self.gain_sets:
            yield "gains", "the name of a set in gain_sets (" + ", ".join(self.gain_sets) + ")", self.gains

    def gain_set(self, name: str | None = None) -> GainSet:
        name = name or self.gains
        try:
            return self.gain_sets[name]
        except KeyError:
            raise ConfigError("controller", "gains", "one of " + ", ".join(self.gain_sets), name) from None

    def adaptation_of(self, gains: str | None = None) -> Adaptation:
        """The estimates, bounds and rates the DSC laws run with under the gain set ``gains`` (default: the
        config's): the set's own ``adaptation``, else the controller's."""
        return self.gain_set(gains).adaptation or self.adaptation


@dataclass(frozen=True)
class EstimatorConfig:
    """Velocity estimator of the daemon (hil/control/estimator.py): a steady-state Kalman filter."""

    accel_noise_m_s2: float = check(POSITIVE, default=2.0)
    position_noise_m: float = check(POSITIVE, default=5e-7)


@dataclass(frozen=True)
class SimSection:
    """What `hil sim` takes from the daemon file: the law, its gains and the reference (checked against the soft
    limits where the file has them), and the velocity estimator a run with a sensor model puts before the law."""

    controller: ControllerConfig
    trajectory: Trajectory
    limits: LimitsConfig | None = None
    estimator: EstimatorConfig = EstimatorConfig()


@dataclass(frozen=True)
class PlantSection:
    """What `hil sim` takes from the emulator file: the true plant and the disturbance."""

    plant: PlantParams
    disturbance: Disturbance


def load_section(cls: type, path: str | Path, keys: tuple[str, ...]) -> Any:
    """Build ``cls`` from the top-level ``keys`` of the YAML file ``path`` (other keys belong to other readers)."""
    data = load_yaml(path)
    return build(cls, {k: data[k] for k in keys if k in data}, path, "")


def load_sim_config(daemon_path: str | Path = DEFAULT_DAEMON_CONFIG,
                    emulator_path: str | Path = DEFAULT_EMULATOR_CONFIG) -> tuple[SimSection, PlantSection]:
    """The controller side and the plant side of an offline run."""
    return (load_section(SimSection, daemon_path, ("controller", "trajectory", "limits", "estimator")),
            load_section(PlantSection, emulator_path, ("plant", "disturbance")))


@dataclass(frozen=True)
class RealtimeConfig:
    """Real-time settings, each tried at start-up with a logged fallback where the OS refuses."""

    sched_fifo_priority: int = check(between(0, 99), default=80)
    lock_memory: bool = True
    cpu_affinity: tuple[int, ...] = check(NON_NEGATIVE, default=())
    gc_freeze: bool = True


@dataclass(frozen=True)
class LimitsConfig:
    """Checked on every cycle; a trip latches a fault with zero command."""

    position_min_m: float = check()
    position_max_m: float = check()
    pressure_max_Pa: float = check(POSITIVE)
    command_max_V: float = check(POSITIVE, default=10.0)
    #: a rate limiter, as a valve amplifier's ramp: the command moves at most this fast (limited steps counted)
    command_slew_V_per_s: float = check(POSITIVE, default=5000.0)
    #: the limiter engaged this many steady control steps running (one period each, not the first after going
    #: active or after a gap): the law is fighting the plant -> command_slew fault
    command_slew_fault_steps: int = check(between(1, 100000), default=3)
    tracking_error_max_m: float = check(POSITIVE, default=0.02)
    estimator_disagreement_max_m: float = check(POSITIVE, default=0.001)
    spool_feedback_error_max_V: float = check(POSITIVE, default=1.0)

    def validate(self) -> Problems:
        if not self.position_min_m < self.position_max_m:
            yield "position_max_m", f"a number above position_min_m ({self.position_min_m:g})", self.position_max_m


@dataclass(frozen=True)
class DaemonSettings:
    trigger: Literal["sensor", "timer"] = "sensor"
    #: no sensor frame *arrived* (kernel receive time) for this long -> stale fault
    stale_timeout_s: float = check(POSITIVE, default=0.005)
    #: a frame that waited this long in the socket means the daemon itself was not scheduled: a stall,
    #: drained and counted (not a sensor fault)
    stall_detect_s: float = check(POSITIVE, default=0.002)
    #: the daemon itself not scheduled for longer than this (the valve held its last command) -> fault
    stall_timeout_s: float = check(POSITIVE, default=0.005)
    #: the valve amplifier's own command timeout (no valid command this long: it zeroes the spool), a fact
    #: of the rig (against the emulator: its valve.command_timeout_s); hil doctor's third bound
    valve_command_timeout_s: float = check(POSITIVE, default=0.02)
    #: AUTOSAR E2E MaxDeltaCounter of received frames: an alive counter step of up to this is accepted
    #: (the frames between counted lost), beyond it the frame is rejected (counter_skip)
    e2e_max_counter_delta: int = check(between(1, 255), default=1)
    lockstep_stale_timeout_s: float = check(POSITIVE, default=30.0)
    startup_timeout_s: float = check(POSITIVE, default=10.0)
    status_period_s: float = check(POSITIVE, default=0.01)
    auto_start: bool = True
    listen_only: bool = False
    activate_after_frames: int = check(between(1, 100000), default=20)
    e2e_fault_count: int = check(between(1, 100000), default=5)
    e2e_fault_window_s: float = check(POSITIVE, default=1.0)
    #: operator control socket (``hil ctl``), AF_UNIX, mode 0660; "" for none
    control_socket: str = ""
    #: ``hil ctl stop``: the reference comes to rest over this long, then the valve is zeroed
    stop_ramp_s: float = check(between(0.001, 60.0), default=0.5)
    realtime: RealtimeConfig = RealtimeConfig()

    def validate(self) -> Problems:
        if len(os.fsencode(self.control_socket)) > UNIX_PATH_MAX:
            yield "control_socket", f"a path of at most {UNIX_PATH_MAX} bytes (the AF_UNIX limit)", self.control_socket
