"""Real-time settings where the OS allows them, each with a logged fallback where refused.

Measured on these machines (issue 3): SCHED_FIFO cut skipped 1 ms slots from about
1-2 % to about 0.13 %; gc.freeze() plus gc.disable() removed 1-3 ms gen-1 pauses.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager

from hil.config import RealtimeConfig

__all__ = ["MCL_CURRENT", "MCL_FUTURE", "apply_realtime", "freeze_gc", "realtime_applied", "restore_scheduler"]

log = logging.getLogger(__name__)

MCL_CURRENT, MCL_FUTURE = 1, 2


def apply_realtime(cfg: RealtimeConfig) -> dict[str, object]:
    """Ask for SCHED_FIFO, mlockall and CPU affinity; report what was granted."""
    granted: dict[str, object] = {"sched_fifo": False, "mlockall": False, "cpu_affinity": None}
    if cfg.sched_fifo_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.sched_fifo_priority))
            granted["sched_fifo"] = cfg.sched_fifo_priority
            log.info("real-time: SCHED_FIFO priority %d granted", cfg.sched_fifo_priority)
        except (OSError, AttributeError) as exc:
            log.warning("real-time: SCHED_FIFO refused (%s); running with the default scheduler", exc)
    if cfg.lock_memory:
        try:
            libc = _libc()
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            granted["mlockall"] = True
            log.info("real-time: memory locked (mlockall)")
        except OSError as exc:
            log.warning("real-time: mlockall refused (%s); pages may be swapped", exc)
    if cfg.cpu_affinity:
        try:
            os.sched_setaffinity(0, set(cfg.cpu_affinity))
            granted["cpu_affinity"] = sorted(os.sched_getaffinity(0))
            log.info("real-time: CPU affinity %s", granted["cpu_affinity"])
        except OSError as exc:
            log.warning("real-time: CPU affinity %s refused (%s)", list(cfg.cpu_affinity), exc)
    return granted


def freeze_gc(cfg: RealtimeConfig) -> bool:
    """After start-up: move every object to the permanent generation and stop the cyclic collector."""
    if not cfg.gc_freeze:
        return False
    gc.collect()
    gc.freeze()
    gc.disable()
    log.info("real-time: gc frozen and disabled")
    return True


def restore_scheduler() -> None:
    """Back to SCHED_OTHER (shutdown work need not preempt the rest of the machine)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


@contextmanager
def realtime_applied(cfg: RealtimeConfig) -> Iterator[dict[str, object]]:
    """The daemon's real-time settings (:func:`apply_realtime`, :func:`freeze_gc`) for a measurement in this
    process, and the process as it was afterwards (`hil doctor`: a measuring command must not leave itself
    SCHED_FIFO, locked or with the collector off).  Yields what was granted, with ``gc_frozen``."""
    policy, param, affinity = os.sched_getscheduler(0), os.sched_getparam(0), os.sched_getaffinity(0)
    gc_was_enabled = gc.isenabled()
    granted = apply_realtime(cfg)
    granted["gc_frozen"] = freeze_gc(cfg)
    try:
        yield granted
    finally:
        if granted["gc_frozen"]:
            gc.unfreeze()
            if gc_was_enabled:
                gc.enable()
        if granted["mlockall"]:
            _libc().munlockall()
        if granted["cpu_affinity"] is not None:
            os.sched_setaffinity(0, affinity)
        os.sched_setscheduler(0, policy, param)  # the policy this process started with


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
