"""One way to make a daemon: the config with `hil run`'s overrides, and the core built from it.

`hil run`, `hil replay` and the benchmarks all build their core here, so a replayed or
benchmarked core is the one that runs on the bus: same codec (made once from the config's
DBC and signal map), same control law, same watchdog settings.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from hil.config import SequenceProfile
from hil.control import make_controller
from hil.daemon.core import DaemonCore
from hil.process_config import DaemonConfig, load_daemon_config
from hil.schema import ConfigError
from hil.transport.bus import resolve_profile

__all__ = ["build_daemon", "daemon_config"]


def daemon_config(path: str | Path, *, controller: str | None = None, gains: str | None = None,
                  lockstep: bool = False, listen_only: bool = False, control_socket: str | None = None,
                  bus: str | None = None, sequence: str | Path | None = None) -> DaemonConfig:
    """The daemon config of ``path`` with overrides: law, gain set (an unknown name is a ConfigError
    naming the choices), lock-step, listen-only, operator socket, bus profile (name or YAML path), a test
    sequence as the trajectory's profile (checked as the config's own profile is, before anything moves)."""
    cfg = load_daemon_config(path)
    ctl = cfg.controller
    if controller:
        ctl = replace(ctl, law=controller)
    if gains:
        ctl.gain_set(gains)
        ctl = replace(ctl, gains=gains)
    cfg = replace(cfg, controller=ctl, lockstep=cfg.lockstep or lockstep)
    if listen_only:
        cfg = replace(cfg, daemon=replace(cfg.daemon, listen_only=True))
    if control_socket is not None:
        cfg = replace(cfg, daemon=replace(cfg.daemon, control_socket=control_socket))
        for _key, expected, got in cfg.daemon.validate():
            raise ConfigError("command line", "--control-socket", expected, got)
    if sequence is not None:
        profile = SequenceProfile(str(Path(sequence).resolve()))
        cfg = replace(cfg, trajectory=replace(cfg.trajectory, profile=profile))
        for _key, expected, got in cfg.validate():
            raise ConfigError(str(sequence), "--sequence", expected, got)
    if bus:
        cfg = cfg.with_bus(resolve_profile(bus, "--bus", "bus"), "command line", "--bus")
    return cfg


def build_daemon(cfg: DaemonConfig, **core_options: Any) -> DaemonCore:
    """The daemon core of ``cfg``: its codec and its control law; ``core_options`` go to :class:`DaemonCore`
    (``duration_s``, ``keep_steps``)."""
    return DaemonCore(cfg, cfg.make_codec(), make_controller(cfg.controller), **core_options)
