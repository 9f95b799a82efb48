"""Atomic file writing: write to a temporary file beside the target, then rename.

A reader (or a crash) never sees a half-written artifact, and an existing file
is replaced only once its successor is complete.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Iterator


#: temporaries are named ``.<target name>.<random><TEMP_MARK><suffix>`` beside the target
TEMP_MARK = ".tmp"


def remove_stale_temporaries(folder) -> int:
    """Delete temporaries that a killed run left in ``folder`` (not recursive); returns how many.

    Safe to call before a stage rewrites its folder: a temporary is never a result,
    only a result that was not renamed into place yet.
    """
    folder = Path(folder)
    removed = 0
    if folder.is_dir():
        for p in folder.glob(f".*{TEMP_MARK}*"):
            try:
                p.unlink()
                removed += 1
            except FileNotFoundError:   # a concurrent cleanup got it first
                pass
    return removed


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto target on success.

    The temporary keeps the target's suffix (so libraries that pick a format by
    extension, like soundfile or matplotlib, write the right one).
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    suffix = target.suffix if suffix is None else suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=f"{TEMP_MARK}{suffix}", dir=target.parent)
    os.close(fd)
    # mkstemp makes the file 0600; give it the permissions a plain open() would (0666 less umask)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, target)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes_atomic(target: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)
    return Path(target)


def write_text_atomic(target: str | os.PathLike, text: str) -> Path:
    return write_bytes_atomic(target, text.encode("utf-8"))


def write_json_atomic(target: str | os.PathLike, obj) -> Path:
    return write_text_atomic(target, json.dumps(obj, indent=2, ensure_ascii=False, allow_nan=False) + "\n")


def json_safe(obj):
    """A copy of ``obj`` that JSON can hold: non-finite floats (NaN, inf) become None, numpy scalars plain."""
    import math

    import numpy as np
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj
