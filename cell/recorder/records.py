"""Plain JSON values and the JSON records the recorder writes (grasps, plan timings, log fields)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, is_dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from cell.types import Grasp, PlanTimings

__all__ = ["format_field", "grasp_record", "jsonable", "plan_timings_record"]


def jsonable(value: Any) -> Any:
    """Plain JSON value: numpy scalars/arrays to Python, enums to their value, non-finite floats to None."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, Enum):
        return jsonable(value.value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return [jsonable(v) for v in value.tolist()]
    if isinstance(value, Path):
        return str(value)
    if is_dataclass(value) and not isinstance(value, type):
        return jsonable(asdict(value))
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in value]
    return str(value)


def grasp_record(g: Grasp | None) -> dict[str, Any] | None:
    if g is None:
        return None
    return {
        "contact": jsonable(g.contact),
        "width": float(g.width),
        "approach": jsonable(g.approach),
        "baseline": jsonable(g.baseline),
        "score": jsonable(g.score),
        "tile_index": int(g.tile_index),
        "opening": None if g.opening is None else float(g.opening),
    }


def plan_timings_record(pt: PlanTimings) -> dict[str, Any]:
    return jsonable(
        {
            "cloud_s": pt.cloud_s,
            "pga_s": pt.pga_s,
            "contacts_s": pt.contacts_s,
            "grasps_s": pt.grasps_s,
            "total_s": pt.total_s,
        }
    )


def format_field(key: str, value: Any) -> str:
    """``key=value`` for a /log line: the value as JSON, a string bare unless it needs quotes."""
    v = jsonable(value)
    text = v if isinstance(v, str) else json.dumps(v)
    if isinstance(v, str) and (not v or any(c.isspace() for c in v) or "=" in v or '"' in v):
        text = json.dumps(v)
    return f"{key}={text}"
