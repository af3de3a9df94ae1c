"""What every ``dvs`` command shares: the --json contract, output-path checks and the progress handler."""

from __future__ import annotations

import json
import logging
import os
import sys

from durablevs.core.errors import DVSError


def check_out_dir(path: str, flag: str = "--out") -> None:
    """Raise DVSError (one line) when the folder that would hold ``path`` does not exist."""
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise DVSError(f"{flag} {path}: folder {d} does not exist")


def prepare_out_dir(path: str | None, flag: str = "--out") -> str | None:
    """An output folder: created when missing (its parent must exist); DVSError (one line) when ``path`` is a
    file or its parent is missing. None stays None."""
    if path is None:
        return None
    if os.path.exists(path) and not os.path.isdir(path):
        raise DVSError(f"{flag} {path} exists and is not a folder")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise DVSError(f"{flag} {path}: folder {parent} does not exist")
    os.makedirs(path, exist_ok=True)
    return path


def emit_json(obj) -> None:
    """Print one JSON object on stdout (the --json contract): numpy scalars and arrays become plain JSON."""
    from durablevs.io.jsonable import json_default  # numpy is loaded by then: a command has run

    sys.stdout.write(json.dumps(obj, default=json_default) + "\n")
    sys.stdout.flush()


class _StderrHandler(logging.StreamHandler):
    """A stream handler that writes to whatever ``sys.stderr`` is now (tests and callers may replace it)."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def setup_progress(level: int = logging.INFO) -> None:
    """Progress lines of the library (the ``durablevs`` logger) go to stderr as plain lines ("%(message)s")."""
    logger = logging.getLogger("durablevs")
    if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
        h = _StderrHandler()
        h.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(h)
    logger.setLevel(level)
    logger.propagate = False


def quiet_progress(quiet: bool) -> None:
    """``--quiet``: only warnings from the ``durablevs`` logger (the progress lines are INFO)."""
    logging.getLogger("durablevs").setLevel(logging.WARNING if quiet else logging.INFO)
