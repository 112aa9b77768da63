"""Files written whole or not at all, and values made JSON-ready: the one copy of each that
the result, the command line, the comparisons and the studies share."""

from __future__ import annotations

import enum
import json
import math
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["atomic_path", "jsonable", "number", "write_text_atomic", "write_json_atomic"]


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


@contextmanager
def atomic_path(path: str | os.PathLike, mode: int | None = None, suffix: str = ".tmp") -> Iterator[Path]:
    """A new empty file next to ``path`` to write, renamed over ``path`` when the block ends
    (removed if it raises): a reader sees the old file or the whole new one, never half of it.

    The file gets the permissions ``open`` gives a new file (0644 less the umask, which the
    kernel applies: nothing here changes the process umask, which threads share), or exactly
    ``mode``. Its name is hidden and ends with ``suffix`` (a writer that reads the format from
    the name needs path's own)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}{suffix}"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
            break
        except FileExistsError:  # a name another writer just took
            continue
    try:
        if mode is not None:
            os.chmod(tmp, mode)
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | os.PathLike, text: str, mode: int | None = None) -> None:
    """Write ``text`` whole or not at all (:func:`atomic_path`; ``mode``: its permissions)."""
    with atomic_path(path, mode) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json_atomic(path: str | os.PathLike, data: Any, mode: int | None = None) -> None:
    """:func:`write_text_atomic` of ``data`` as indented JSON (NaN refused: pass
    :func:`jsonable` data where a value may be missing)."""
    write_text_atomic(path, json.dumps(data, indent=1, allow_nan=False), mode)
