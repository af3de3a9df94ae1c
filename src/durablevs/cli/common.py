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


def emit_json(obj) -> None:
    """Print one JSON object on stdout (the --json contract): numpy scalars and arrays become plain JSON."""
    sys.stdout.write(json.dumps(obj, default=_plain) + "\n")
    sys.stdout.flush()


def _plain(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def setup_progress(level: int = logging.INFO) -> None:
    """Progress lines of the library (the ``durablevs`` logger) go to stderr as plain lines."""
    logger = logging.getLogger("durablevs")
    if not any(getattr(h, "_dvs_cli", False) for h in logger.handlers):
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(message)s"))
        h._dvs_cli = True  # type: ignore[attr-defined]
        logger.addHandler(h)
    logger.setLevel(level)
    logger.propagate = False
