"""The topic evaluations' sections of the results page: each evaluation with a JSON of its own in docs/ (a long
run of its own command) is rendered by its own ``section()`` when the file is present."""

from __future__ import annotations

import json
import os

from durablevs.experiments import (
    active_bound,
    active_eval,
    distortion_eval,
    franka_sim_demo,
    franky_wrist,
    handeye_eval,
    outlier_eval,
    outlier_online,
    scale_bench,
    task_eval,
)

# Topic evaluations with a JSON of their own in docs/ (each a long run of its own command), rendered into the
# page by their own section() when the file is present: (file, a title replacing the section's heading, renderer)
TOPIC_FILES = (
    ("distortion.json", None, distortion_eval.section),
    ("distortion_run1.json", "### Lens distortion, run 1 (superseded by the run above; kept as the evidence for the "
     "lens restart in distortion_design.md): the learner before its lens restart", distortion_eval.section),
    ("distortion_pybullet.json", None, distortion_eval.pybullet_section),
    ("distortion_pybullet_k1k2.json", "### PyBullet cells with a distorted camera: the earlier run with k1 = -0.3 "
     "and k2 = 0.1 at 640x480 (k1 alone nearly folds back at those corners with f = 579 px)",
     distortion_eval.pybullet_section),
    ("outliers.json", None, outlier_eval.section),
    ("outliers_online.json", None, outlier_online.section),
    ("handeye.json", None, handeye_eval.section),
    ("franka_sim.json", "## The real Franka protocol against franky-sim", franka_sim_demo.section),
    ("franky_wrist.json", None, franky_wrist.section),
    ("active.json", None, active_eval.section),
    ("active_bound.json", None, active_bound.section),
    ("scale.json", None, scale_bench.section),
    ("tasks.json", None, task_eval.section),
)


def read_json(path: str) -> dict | None:
    """A topic JSON, or None when absent or unreadable."""
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError):
        return None


def topic_sections(out: str, files=TOPIC_FILES) -> str:
    """The topic evaluations found in ``out`` (``files``, default ``TOPIC_FILES``), each rendered by its own
    ``section()``; a section's top-level heading is demoted to the page's level."""
    L = []
    for name, title, render in files:
        d = read_json(os.path.join(out, name))
        if d is None:
            continue
        text = render(d).strip()
        if text.startswith("# "):
            text = "#" + text
        if title and text.startswith("#"):  # the given title replaces the section's own heading
            text = text.split("\n", 1)[1].lstrip() if "\n" in text else ""
        L += ["", *([title, ""] if title else []), text, "", f"(from `docs/{name}`)"]
    return "\n".join(L) + "\n" if L else ""
