"""A process's whole config file: its sections (hil.config), the bus profile, the signal map and the DBC it names.

Loading one checks everything a process needs before it opens the bus: the bus profile
resolved, the DBC present and accepted by the codec, every name of the signal map found in it.
It sits above the codec and the transport, which :mod:`hil.config` must not import.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from hil.codec import Codec
from hil.codec.signals import load_signal_map
from hil.config import ControllerConfig, DaemonSettings, EstimatorConfig, LimitsConfig, Trajectory
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.schema import ConfigError, Raw, build, load_yaml
from hil.transport.bus import resolve_profile

__all__ = ["DaemonConfig", "ProcessFiles", "load_daemon_config", "load_process_config"]

#: (DBC path, max counter delta) -> (the signal map, the codec built to check it): handed to the first
#: make_codec of a config with that very map object (dataclasses.replace keeps it), then gone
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
    _checked[cfg._codec_key] = (cfg.signals, cfg.make_codec())
    return cfg
