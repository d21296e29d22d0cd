"""JSON as every program here writes it: strict (RFC 8259), so `jq`, browsers and other languages read it.

Python's ``json`` writes a non-finite float as ``NaN`` / ``Infinity``, which no
strict parser accepts; a figure that does not exist (the steady band of a run
shorter than its transient, a latency of a run without commands) is ``null``
instead.  Inside the programs such figures stay ``nan`` (the arithmetic needs
them); this is the edge where they leave.
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

__all__ = ["dumps", "strict"]


def strict(obj: Any) -> Any:
    """``obj`` with every non-finite float (in mappings, lists and tuples, at any depth) replaced by None,
    tuples as lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of ``obj`` with non-finite floats as null; anything else non-JSON still raises."""
    return json.dumps(strict(obj), allow_nan=False, **kwargs)
