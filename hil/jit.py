"""Compiled numeric kernels: numba where it is on, the very same Python source where it is off.

The per-period arithmetic (the plant's ode3 sub-steps, the DSC law) is where
CPython spends most of a 1 ms period; compiled with ``numba.njit`` (no
fastmath: the IEEE operations of the Python source in its order, so results
are bit for bit those of the source, which tests/test_plant.py and
tests/test_control_laws.py check) it costs a few percent of that.

``VCCS_HIL_JIT=0`` in the environment turns compiling off: the kernels run as
plain Python on lists (same source, same results, the speed of the earlier
pure-Python code) and numba is not even imported - for machines where
importing and compiling is dearer than running, e.g. the TCG virtual machine
of scripts/with-vcan, where ``import numba`` alone takes longer than the tests it serves.
Compiled code is cached beside the sources (``cache=True``; or in
``NUMBA_CACHE_DIR``), so only the first process on a machine compiles.
"""
from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

__all__ = ["ENABLED", "F", "array", "kernel", "prefer_plain"]

F = TypeVar("F", bound=Callable[..., Any])

#: Whether kernels are compiled (environment ``VCCS_HIL_JIT``, default on; a command may prefer_plain()).
ENABLED = os.environ.get("VCCS_HIL_JIT", "1").strip() not in ("0", "false", "no", "off")
_ASKED = "VCCS_HIL_JIT" in os.environ
_used = False  # a kernel or an array was made: ENABLED is fixed from then on (they must agree)


def prefer_plain() -> None:
    """For a process that runs the kernels too little to pay for numba - `hil replay` and `hil report` step the
    daemon's law once per sample (1.1 us compiled, 8 us plain), but numba and its cache take 70 MB and its
    import a second or two: the plain Python of the same source (the same bits), unless ``VCCS_HIL_JIT`` says
    otherwise or a kernel was already made (in-process callers, e.g. the tests, keep what they have)."""
    global ENABLED
    if not _ASKED and not _used:
        ENABLED = False


def kernel(fn: F) -> F:
    """Decorator: ``numba.njit(cache=True)`` when :data:`ENABLED`, else ``fn`` itself."""
    global _used
    _used = True
    if not ENABLED:
        return fn
    from numba import njit
    return njit(cache=True)(fn)


def array(values: Iterable[float]) -> Any:
    """The container kernels index: a float64 array when compiled, a list of floats when not."""
    global _used
    _used = True
    values = [float(v) for v in values]
    if not ENABLED:
        return values
    import numpy as np  # only with numba: the plain-Python path imports neither (the VM's start-up time)
    return np.array(values)
