"""What a replayed daemon runs with: the trace's sidecar (TRACE.meta.json, written by `hil run --record`),
checked, and the command line's overrides, each setting with where it came from."""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from hil.control import LAWS
from hil.daemon.build import daemon_config
from hil.errors import TraceError
from hil.process_config import DaemonConfig
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.trace.reader import meta_path, read_meta

__all__ = ["ReplaySettings", "checked_meta", "replay_settings"]


@dataclass
class ReplaySettings:
    """What the replayed daemon runs with, and where each setting came from."""

    cfg: DaemonConfig
    config_path: Path
    duration_s: float | None
    trigger: str
    sources: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)   # the sidecar as read ({} when none or not used)
    tuning: list[dict[str, Any]] = field(default_factory=list)  # gains changed live in the run, each at its step

    def as_dict(self) -> dict[str, Any]:
        c = self.cfg.controller
        return {"controller": c.law, "gains": c.gains, "lockstep": self.cfg.lockstep, "duration_s": self.duration_s,
                "trigger": self.trigger, "config": str(self.config_path), "sources": dict(self.sources)}


def _sha256(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _is_duration(v: Any) -> bool:
    return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0)


def _is_change(c: Any) -> bool:
    """One entry of the sidecar's ``tuning`` (hil.daemon.tuning.Tuner.log)."""
    return isinstance(c, dict) and set(c) == {"step", "name", "value", "ramp"} and isinstance(c["step"], int) \
        and not isinstance(c["step"], bool) and c["step"] >= 0 and isinstance(c["name"], str) \
        and isinstance(c["value"], (int, float)) and not isinstance(c["value"], bool) and math.isfinite(c["value"]) \
        and isinstance(c["ramp"], bool)


#: what each sidecar key replay reads must hold: (test, what a person should have written)
_META_KEYS: dict[str, tuple[Any, str]] = {
    "config": (lambda v: isinstance(v, str), "a path"),
    "config_relative": (lambda v: isinstance(v, str), "a path"),
    "config_sha256": (lambda v: isinstance(v, str), "a sha256 hex digest"),
    "controller": (lambda v: v in LAWS, "one of " + ", ".join(LAWS)),
    "gains": (lambda v: isinstance(v, str), "the name of a gain set"),
    "lockstep": (lambda v: isinstance(v, bool), "true or false"),
    "duration_s": (_is_duration, "a finite number of seconds > 0, or null"),
    "trigger": (lambda v: v in ("sensor", "timer"), "sensor or timer"),
    "sequence": (lambda v: v is None or isinstance(v, str), "the path of a test sequence, or null"),
    "tuning": (lambda v: isinstance(v, list) and all(_is_change(c) for c in v),
               'a list of {"step": N, "name": "law.NAME", "value": X, "ramp": true/false}'),
    "result": (lambda v: isinstance(v, dict) and all(isinstance(v.get(k, {}), dict) for k in ("steady", "total"))
               and isinstance(v.get("commands_sha256", ""), str), "the recorded run's summary (an object)"),
}


def checked_meta(meta: dict[str, Any], trace_path: Path) -> dict[str, Any]:
    """``meta`` when every key replay reads holds what `hil run --record` writes; else a TraceError naming the
    sidecar, the key and what it should hold (a hand-edited or foreign sidecar: one line, not a traceback)."""
    for key, (ok, expected) in _META_KEYS.items():
        if key in meta and not ok(meta[key]):
            got = json.dumps(meta[key])
            raise TraceError(meta_path(trace_path), f"key {key!r}",
                             f"expected {expected}, got {got[:60] + '...' if len(got) > 60 else got}")
    return meta


def _meta_config(trace_path: Path, meta: dict[str, Any]) -> Path | None:
    for key, base in (("config_relative", trace_path.resolve().parent), ("config", None)):
        value = meta.get(key)
        if value:
            path = (base / value) if base is not None else Path(value)
            if path.is_file():
                return path
    return None


def replay_settings(trace_path: str | Path, *, config: Path | None = None, controller: str | None = None,
                    gains: str | None = None, lockstep: bool | None = None, duration_s: float | None = None,
                    trigger: str | None = None, use_meta: bool = True) -> ReplaySettings:
    """The daemon config for replaying ``trace_path``: its sidecar by default, arguments override.

    Uses `hil run`'s own config handling (:func:`hil.daemon.build.daemon_config`); a
    ConfigError (bad file, unknown gain set) propagates.
    """
    trace_path = Path(trace_path)
    meta = read_meta(trace_path) if use_meta else None
    meta = checked_meta(meta, trace_path) if meta else {}
    sources: dict[str, str] = {}
    warnings: list[str] = []

    def pick(name: str, flag: Any, from_meta: Any) -> Any:
        if flag is not None:
            sources[name] = "command line"
            return flag
        if from_meta is not None:
            sources[name] = "sidecar"
            return from_meta
        sources[name] = "config"
        return None

    if config is not None:
        config_path, sources["config"] = Path(config), "command line"
    else:
        found = _meta_config(trace_path, meta) if meta else None
        if found is not None:
            config_path, sources["config"] = found, "sidecar"
        else:
            config_path, sources["config"] = DEFAULT_DAEMON_CONFIG, "default"
            if meta.get("config"):
                warnings.append(f"config {meta['config']} of the recording not found; using {DEFAULT_DAEMON_CONFIG}")
    if meta.get("config_sha256") and sources["config"] != "command line":
        if _sha256(Path(config_path)) != meta["config_sha256"]:
            warnings.append(f"{config_path} changed since the recording (sha256 differs): replay may diverge")
    law = pick("controller", controller, meta.get("controller"))
    gain_set = pick("gains", gains, meta.get("gains"))
    lock = pick("lockstep", lockstep, meta.get("lockstep"))
    duration = pick("duration_s", duration_s, meta.get("duration_s"))
    if duration is None and sources["duration_s"] != "command line":
        sources["duration_s"] = "sidecar" if "duration_s" in meta else "none"
    trig = pick("trigger", trigger, meta.get("trigger"))
    sequence = meta.get("sequence")  # the run followed a test sequence (hil run --sequence)
    if sequence is not None:
        sources["sequence"] = "sidecar"
    cfg = daemon_config(config_path, controller=law, gains=gain_set, lockstep=bool(lock), sequence=sequence)
    if lock is not None and bool(lock) != cfg.lockstep:
        cfg = replace(cfg, lockstep=bool(lock))
    if trig is not None and trig != cfg.daemon.trigger:
        cfg = replace(cfg, daemon=replace(cfg.daemon, trigger=trig))
    tuning = list(meta.get("tuning") or [])
    gains = [f.name for f in fields(getattr(cfg.controller.gain_set(), cfg.controller.law))]
    for change in tuning:  # a change the replayed law cannot take: the run's law was another
        if change["name"].removeprefix("law.") not in gains:
            raise TraceError(meta_path(trace_path), "key 'tuning'", f"{change['name']} is no gain of "
                             f"{cfg.controller.law} ({', '.join(gains)}): the run's law was another")
    if not meta and use_meta:
        warnings.append(f"no sidecar {trace_path.name}.meta.json: settings from {config_path} (and the command line)")
    return ReplaySettings(cfg=cfg, config_path=Path(config_path).resolve(), duration_s=duration, trigger=cfg.daemon.trigger,
                          sources=sources, warnings=warnings, meta=meta, tuning=tuning)
