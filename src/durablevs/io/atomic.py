"""Atomic file writes: every writer in durablevs goes through :func:`atomic_write`."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from typing import IO, Any

from durablevs.core.errors import DVSError


def atomic_write(path: str, write: Callable[[IO], Any], mode: str = "wb", suffix: str = "") -> None:
    """Call ``write(file)`` on a temporary file in the destination folder, then rename it onto ``path``:
    readers never see a half-written file, and a failure leaves no output at all."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise DVSError(f"output folder {d} does not exist")
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=suffix)
    try:
        with os.fdopen(fd, mode) as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json_atomic(path: str, obj: dict) -> None:
    """``json.dump(obj, indent=1)`` to ``path`` through :func:`atomic_write`."""
    atomic_write(path, lambda f: json.dump(obj, f, indent=1), "w", ".json")
