"""A process's whole config file: its sections (hil.config), the bus profile, the signal map and the DBC it names.

Loading one checks everything a process needs before it opens the bus: the bus profile
resolved, the DBC present and accepted by the codec, every name of the signal map found in it.
It sits above the codec and the transport, which :mod:`hil.config` must not import.
"""
from __future__ import annotations

import itertools

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

from hil.codec import Codec
from hil.codec.binding import SignalBinding
from hil.codec.signals import load_signal_map
from hil.control.profiles import refusal
from hil.config import ControllerConfig, DaemonSettings, EstimatorConfig, LimitsConfig, Problems, Trajectory
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.schema import ConfigError, Raw, build, load_yaml
from hil.transport.bus import resolve_profile

__all__ = ["DaemonConfig", "ProcessFiles", "load_daemon_config", "load_process_config"]

#: (DBC path, max counter delta) -> (the signal map, the codec built to check it): handed to the first
#: make_codec of a config with that very map object (dataclasses.replace keeps it), then gone
_P = TypeVar("_P", bound="ProcessFiles")
_checked: dict[tuple[str, int], tuple[Any, Codec]] = {}


class ProcessFiles:
    """What both processes' config files have: a DBC path relative to the file, the signal map, the file itself."""

    dbc: str
    signals: Any
    source: str

    @property
    def dbc_path(self) -> Path:
        """The DBC file, relative to the directory of the config file."""
        return (Path(self.source).parent / self.dbc).resolve()

    #: AUTOSAR E2E MaxDeltaCounter of the frames this process receives (the daemon's is configurable)
    max_counter_delta = 1

    @property
    def _codec_key(self) -> tuple[str, int]:
        return str(self.dbc_path), self.max_counter_delta

    def check_codec(self, codec: Codec) -> Problems:
        """What the file asks of the DBC beyond the signal map's names (none here; the daemon's: its commands)."""
        return iter(())

    def check_bus(self, codec: Codec) -> Problems:
        """A DBC with CAN FD messages on a bus profile that carries only classical frames (socketcan and
        udp_multicast need ``fd: true``; python-can's virtual bus carries both)."""
        bus = self.bus if isinstance(self.bus, dict) else {}
        if codec.fd_names and bus.get("interface") != "virtual" and not bus.get("fd"):
            yield "bus", (f"a bus profile with fd: true (e.g. udp_multicast_fd, vcan_fd): the DBC has CAN FD "
                          f"messages ({', '.join(codec.fd_names)})"), Raw(str(bus.get("interface", "a profile")))

    def with_bus(self: _P, profile: dict[str, Any], file: str, key: str) -> _P:
        """This config on another bus profile (a command line's ``--bus``), checked as the file's own is
        (:meth:`check_bus`: a ConfigError naming ``file`` and ``key``); the codec built for the check is kept
        for the process's first :meth:`make_codec`."""
        cfg = replace(self, bus=profile)
        codec = cfg.make_codec()
        for _key, expected, got in cfg.check_bus(codec):
            raise ConfigError(file, key, expected, got)
        _checked[cfg._codec_key] = (cfg.signals, codec)
        return cfg

    def make_codec(self) -> Codec:
        """The DBC's codec with the signal map's E2E settings (after :func:`load_process_config`): the first
        call of a loaded config takes the codec the load built to check the file, later calls build their own.

        A DBC that cantools or the codec refuses is a ConfigError on ``dbc``; a
        map that does not fit the DBC one on the map's key.
        """
        held = _checked.pop(self._codec_key, None)
        if held is not None and held[0] is self.signals:
            return held[1]
        try:
            return self.signals.make_codec(self.dbc_path, max_counter_delta=self.max_counter_delta)
        except ConfigError:
            raise
        except Exception as exc:  # noqa: BLE001 - cantools raises many kinds for a broken DBC
            raise ConfigError(self.source, "dbc", "a DBC file the codec accepts", Raw(str(exc))) from None


@dataclass(frozen=True)
class DaemonConfig(ProcessFiles):
    """Everything `hil run` reads from its one YAML file."""

    dbc: str
    signals: Any                     # a SignalMap after load (hil/codec/signals.py): file, shipped name or mapping
    bus: Any
    lockstep: bool
    daemon: DaemonSettings
    estimator: EstimatorConfig
    limits: LimitsConfig
    controller: ControllerConfig
    trajectory: Trajectory
    source: str = ""

    @property
    def max_counter_delta(self) -> int:  # type: ignore[override]
        return self.daemon.e2e_max_counter_delta

    def validate(self) -> Problems:
        """Settings the loop could not honour safely: soft limits beyond the stroke, a trajectory beyond the soft
        limits (the reference would drive the cylinder into a limit fault, or an end stop)."""
        lim, geo, tr = self.limits, self.controller.geometry, self.trajectory
        if lim.position_min_m < geo.stroke_min_m:
            yield "limits.position_min_m", f"a soft limit inside the stroke (>= {geo.stroke_min_m:g} m, " \
                "controller.geometry.stroke_min_m)", lim.position_min_m
        if lim.position_max_m > geo.stroke_max_m:
            yield "limits.position_max_m", f"a soft limit inside the stroke (<= {geo.stroke_max_m:g} m, " \
                "controller.geometry.stroke_max_m)", lim.position_max_m
        lo, hi = tr.offset_m - tr.amplitude_m, tr.offset_m + tr.amplitude_m
        if tr.profile is None and (lo < lim.position_min_m or hi > lim.position_max_m):
            yield "trajectory.amplitude_m", (f"a trajectory inside the soft limits [{lim.position_min_m:g}, "
                                             f"{lim.position_max_m:g}] m (offset_m +- amplitude_m spans "
                                             f"[{lo:g}, {hi:g}] m)"), tr.amplitude_m
            return
        problem = refusal(tr, lim, self.controller)  # the whole profile, against the stroke, the valve, the supply
        if problem is not None:
            yield problem

    def check_codec(self, codec: Codec) -> Problems:
        """The commands the loop may send within what the command signal carries: controller.u_max_V and
        limits.command_max_V inside the DBC range of the map's command.valve_V (else encode would refuse a
        command in the running loop)."""
        ref = self.signals.command.valve_V
        lo, hi = SignalBinding.signal_range(codec, ref)
        for key, u in (("controller.u_max_V", self.controller.u_max_V), ("limits.command_max_V", self.limits.command_max_V)):
            if -u < lo or u > hi:
                yield key, (f"a command range within [{lo:g}, {hi:g}] V, what {ref.message}.{ref.signal} carries "
                            "(its DBC range through the signal map)"), u


def load_daemon_config(path: str | Path = DEFAULT_DAEMON_CONFIG) -> DaemonConfig:
    """Load and check the daemon's YAML file: bus profile resolved, DBC present, signal map checked against it."""
    return load_process_config(DaemonConfig, path)


def load_process_config(cls: type, path: str | Path) -> Any:
    """A process's whole config file (a ProcessFiles dataclass): built, bus profile resolved, DBC present,
    signal map loaded and checked against the DBC."""
    cfg = build(cls, load_yaml(path), path, "")
    cfg = replace(cfg, source=str(path), bus=resolve_profile(cfg.bus, path), signals=load_signal_map(cfg.signals, path))
    if not cfg.dbc_path.is_file():
        raise ConfigError(path, "dbc", "a DBC file (relative to the config file)", str(cfg.dbc_path))
    # every name of the map against the DBC, now rather than when the bus is open; the codec is kept for the
    # config's first make_codec (a process builds its codec once)
    codec = cfg.make_codec()
    for key, expected, got in itertools.chain(cfg.check_bus(codec), cfg.check_codec(codec)):
        raise ConfigError(path, key, expected, got)
    _checked[cfg._codec_key] = (cfg.signals, codec)
    return cfg
