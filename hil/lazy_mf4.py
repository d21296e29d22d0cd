"""python-can's MF4 backend (asammdf) loaded when an .mf4 file is read or written, not by every ``import can``.

Why: python-can 4.x's ``can/io/mf4.py`` imports asammdf at module level, and ``import can`` imports it, so with
the optional ``mf4`` extra installed every process of ours paid for asammdf's own imports (pandas, sympy,
canmatrix): 0.74 s and about 140 MB of RSS measured here (``import can``: 0.85 s / 168 MB, against 0.14 s /
28 MB without them), the live daemon, ``hil ctl`` and a replay alike; the replay of a 1,000,000-frame trace
peaked at 177 MB instead of 40.

How: :func:`install` (called by ``hil/__init__.py``, before anything of ours imports python-can) puts a finder
on ``sys.meta_path`` that runs ``can.io.mf4`` with asammdf hidden, unless asammdf is imported already.
python-can then takes asammdf for absent, exactly as on a machine without the extra: its MF4Writer and
MF4Reader exist but refuse to be made.  :func:`load_mf4_backend`, called where we open an .mf4 file, imports
asammdf and runs ``can.io.mf4`` again in its own namespace, so the same MF4Writer and MF4Reader classes
(the ones ``can.Logger``, ``can.LogReader`` and ``can.MF4Writer`` name) work from then on.  A process that
imported asammdf or python-can before ours keeps python-can's own behaviour.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
from types import ModuleType
from typing import Any

__all__ = ["MF4_INSTALL", "MF4_MODULE", "install", "load_mf4_backend"]

#: python-can's module that imports asammdf at load time
MF4_MODULE = "can.io.mf4"
#: what brings asammdf, which reading and writing .mf4 need: the ``mf4`` extra of pyproject.toml
MF4_INSTALL = "pip install 'vccs-hil[mf4]'"


class _HideAsammdf(importlib.abc.Loader):
    """Runs python-can's MF4 module while ``import asammdf`` fails as if it were not installed."""

    def __init__(self, loader: Any) -> None:
        self._loader = loader

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return self._loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        if "asammdf" in sys.modules:  # imported already (or by load_mf4_backend): nothing to save
            self._loader.exec_module(module)
            return
        sys.modules["asammdf"] = None  # type: ignore[assignment]  # the import system's "not importable"
        try:
            self._loader.exec_module(module)
        finally:
            if sys.modules.get("asammdf", ...) is None:
                del sys.modules["asammdf"]


class _DeferMF4(importlib.abc.MetaPathFinder):
    def find_spec(self, name: str, path: Any, target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        if name != MF4_MODULE:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path, target)
        if spec is not None and spec.loader is not None:
            spec.loader = _HideAsammdf(spec.loader)
        return spec


def install() -> None:
    """Defer asammdf for this process (idempotent; no effect if python-can's MF4 module is loaded already)."""
    if MF4_MODULE not in sys.modules and not any(isinstance(f, _DeferMF4) for f in sys.meta_path):
        sys.meta_path.insert(0, _DeferMF4())


def load_mf4_backend() -> None:
    """Make python-can's MF4Writer and MF4Reader usable here; an ImportError names the extra if asammdf is missing."""
    try:
        import asammdf  # noqa: F401
    except ImportError as exc:
        raise ImportError(f".mf4 needs the asammdf package, not installed here: {MF4_INSTALL} ({exc})") from None
    mf4 = importlib.import_module(MF4_MODULE)
    if getattr(mf4, "asammdf", ...) is not None:  # loaded with asammdf (or a python-can that imports it lazily)
        return
    classes = {name: getattr(mf4, name) for name in ("MF4Writer", "MF4Reader") if hasattr(mf4, name)}
    importlib.reload(mf4)  # the same module object: the classes' methods now see asammdf and its names
    for name, cls in classes.items():  # keep the classes can.Logger, can.LogReader and can.MF4Writer hold
        setattr(mf4, name, cls)
