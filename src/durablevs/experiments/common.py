"""Helpers shared by the experiment runners: timing one query at a time, machine info, progress lines, figures."""

from __future__ import annotations

import json
import logging
import os
import platform
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from durablevs.core.errors import DVSError
from durablevs.core.geometry import matrix_from_rotvec, np_T
from durablevs.io.atomic import atomic_write, write_json_atomic
from durablevs.io.jsonable import to_jsonable


def turned_pose(T: np.ndarray, rng: np.random.Generator, deg: float, shift_m: float) -> np.ndarray:
    """A pose T_a_b (4, 4) turned by ``deg`` about a random axis through its own origin and shifted by ``shift_m``
    metres in a random direction of frame a (a bumped camera or mount; draws the axis, then the direction)."""
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    dt = rng.normal(size=3)
    dt *= shift_m / np.linalg.norm(dt)
    return np_T(matrix_from_rotvec(ax * np.radians(deg)) @ T[:3, :3], T[:3, 3] + dt)


def fill_block(md_path: str, begin: str, end: str, text: str) -> None:
    """Replace what lies between the markers ``begin`` and ``end`` in ``md_path`` by ``text`` (atomically).
    Raises DVSError when the file lacks either marker."""
    with open(md_path) as f:
        old = f.read()
    if begin not in old or end not in old:
        raise DVSError(f"{md_path} has no '{begin}' ... '{end}' block to fill")
    head, rest = old.split(begin, 1)
    _, tail = rest.split(end, 1)
    out = head + begin + "\n" + text + end + tail
    atomic_write(md_path, lambda f: f.write(out), mode="w")


def write_json_and_md(path: str | None, result: dict, section: Callable[[dict], str]) -> None:
    """Write ``result`` to ``path`` (JSON, atomically) and its ``section`` markdown next to it (.md); nothing
    when ``path`` is None."""
    if not path:
        return
    r = to_jsonable(result)
    write_json_atomic(path, r)
    md = path[:-5] + ".md" if path.endswith(".json") else path + ".md"
    text = section(r)
    atomic_write(md, lambda f: f.write(text.encode()))


def print_result(result: dict, as_json: bool, section: Callable[[dict], str]) -> None:
    """The end of an eval command: ``result`` without its per-cell ``rows`` as one JSON line (``as_json``) or
    its ``section`` markdown, on stdout."""
    r = to_jsonable(result)
    print(json.dumps({k: v for k, v in r.items() if k != "rows"}) if as_json else section(r))


def progress_to_stderr(logger: logging.Logger) -> None:
    """An evaluation script's own progress lines (``logger``, INFO) to stderr as plain lines; the library's
    loggers stay quiet (as ``python -m durablevs.experiments.X`` printed only its own lines)."""
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(logging.Formatter("%(message)s"))
    logger.addHandler(h)
    logger.setLevel(logging.INFO)
    logger.propagate = False


def time_call(fn: Callable[[int], object], repeats: int, warmup: int = 3) -> dict:
    """Call ``fn(i)`` for i in 0..repeats-1, each timed alone, after ``warmup`` untimed calls.

    Returns {"median_s", "p95_s", "min_s", "repeats"}: the median is robust to the other users of a shared CPU."""
    repeats = max(1, int(repeats))
    for i in range(warmup):
        fn(i % repeats)
    ts = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn(i)
        ts[i] = time.perf_counter() - t0
    return {
        "median_s": float(np.median(ts)),
        "p95_s": float(np.percentile(ts, 95)),
        "min_s": float(ts.min()),
        "repeats": repeats,
    }


def speed_probe(repeats: int = 20000) -> float:
    """Machine speed probe: microseconds per small numpy product ((12, 3) @ (3, 3)), best of 5 chunks; the
    per-call overhead that dominates the single-query rows. On this shared VM it switches between about 0.8 and
    2 us (2.4 at worst), at times within seconds; the bench records it before and after so that runs can be
    compared."""
    a, b = np.ones((12, 3)), np.ones((3, 3))
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeats // 5):
            a @ b
        best = min(best, (time.perf_counter() - t0) / (repeats // 5))
    return best * 1e6


def probe_text(setup: dict) -> str:
    p = setup.get("numpy_small_matmul_us")
    if not p:
        return ""
    return (
        f" Machine speed during the run: a (12, 3) @ (3, 3) numpy product took {p['before']:.2f} us before and "
        f"{p['after']:.2f} us after (`speed_probe`; on this shared VM it switches between about 0.8 and 2 us, at "
        "times within seconds, and the single-query rows move with it)."
    )


def machine_info() -> dict:
    info = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
    }
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return info


def pyplot():
    """matplotlib's pyplot on the headless Agg backend (matplotlib is an extra: ``pip install durablevs[viz]``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
