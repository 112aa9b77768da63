"""Files written whole or not at all, and values made JSON-ready: the one copy of each that
the result, the command line, the comparisons and the studies share."""

from __future__ import annotations

import enum
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["jsonable", "number", "new_file_mode", "write_text_atomic", "write_json_atomic"]


def number(v) -> float | None:
    """``v`` as a JSON number: a float, or None for NaN and infinities (JSON has no such numbers)."""
    v = float(v)
    return v if math.isfinite(v) else None


def jsonable(v: Any) -> Any:
    """``v`` with numpy scalars and arrays, tuples and enums turned into JSON values; NaN and
    infinities become None (JSON has no such numbers)."""
    if isinstance(v, enum.Enum):
        return v.value
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return number(v)
    return v


def new_file_mode() -> int:
    """Permissions of a new file as ``open`` would give it: 0644 less the umask (0644 under
    umask 022)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o644 & ~mask


def write_text_atomic(path: str | os.PathLike, text: str, mode: int | None = None) -> None:
    """Write ``text`` so that a reader sees the old file or the whole new one, never half of it
    (a temporary file in the same folder, renamed over ``path``); ``mode``: its permissions
    (default :func:`new_file_mode`; mkstemp alone would create 0600)."""
    mode = new_file_mode() if mode is None else mode
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json_atomic(path: str | os.PathLike, data: Any, mode: int | None = None) -> None:
    """:func:`write_text_atomic` of ``data`` as indented JSON (NaN refused: pass
    :func:`jsonable` data where a value may be missing)."""
    write_text_atomic(path, json.dumps(data, indent=1, allow_nan=False), mode)
