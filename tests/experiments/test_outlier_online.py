"""experiments.outlier_online: the pieces of the online wrong-detection evaluation (the full run is
``dvs outlier-eval --online``; its numbers are in docs/outliers_online.json)."""

import numpy as np

from durablevs.core.geometry import np_inv
from durablevs.experiments import outlier_online as oo
from durablevs.experiments.zoo_eval import zoo_cell
from durablevs.sim.corrupt import KINDS, corrupt


def test_bumped_turns_and_moves_one_camera_by_the_asked_amount():
    cell = zoo_cell("ur5", 2, 0)
    b = oo.bumped(cell, 1, np.random.default_rng(0), deg=3.0, mm=5.0)
    assert np.array_equal(b.T_cam_world[0], cell.T_cam_world[0])
    A, B = np_inv(cell.T_cam_world[1]), np_inv(b.T_cam_world[1])
    angle = np.degrees(np.arccos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1, 1)))
    assert abs(angle - 3.0) < 1e-6 and abs(np.linalg.norm(B[:3, 3] - A[:3, 3]) - 0.005) < 1e-9


def test_screen_scores_count_caught_and_false_exclusions():
    wrong = np.zeros((2, 1, 4), bool)
    wrong[0, 0, :2] = True
    present = np.ones((2, 1, 4), bool)
    present[1, 0, 3] = False
    masks = [np.array([[True, False, True, False]]), np.array([[False, False, False, True]])]
    s = oo.screen_scores(masks, wrong, present)
    assert (s["wrong"], s["caught"], s["excluded"], s["false_exclusions"]) == (2, 1, 2, 1)
    assert s["recall"] == 0.5 and s["precision"] == 0.5


def test_the_stream_goes_through_a_recording_screen_and_changes_nothing(cell, model):
    cr = corrupt(cell.dataset(12, 5, 0.4), 2)
    learner, screen = oo.stream_through(model, cr.dataset)
    assert learner.screen is screen and len(screen.masks) == cr.dataset.T
    assert [e for e in learner.events if e.kind != "unexplained"] == []  # nothing re-learned
    s = oo.screen_scores(screen.masks, cr.wrong, cr.dataset.observed)
    assert s["caught"] > 0 and s["caught"] == int(np.stack(screen.masks)[cr.wrong].sum())


def _row(family, seed, *, relearns=0, ratio=1.0, found=True, bump_ratio=1.2):
    sc = {"wrong": 10, "excluded": 8, "caught": 7, "false_exclusions": 1, "recall": 0.7, "precision": 7 / 8,
          "caught_by_kind": {k: [1, 2] for k in KINDS}}
    return {"family": family, "seed": seed, "error": "",
            "unchanged": {"alarms": 3, "false_relearns": relearns, "events": [], "ratio": ratio, "screen": sc,
                          "clean_control": {"alarms": 1, "false_relearns": relearns}},
            "bump": {"found": found, "found_after": 2 if found else None, "false_changes": 0, "ratio": bump_ratio,
                     "events": [{"kind": "unexplained"}], "screen": sc}}


def test_summary_and_section_state_the_targets():
    rows = [_row("ur5", 0), _row("ur5", 1, relearns=1, ratio=1.2, found=False, bump_ratio=3.0)]
    s = oo.summarize(rows)
    assert (s["false_relearns"], s["cells_unchanged_ok"], s["bump_found"], s["cells_repaired"]) == (1, 1, 1, 1)
    assert s["screen_caught"] == 14 and s["unexplained_bump"] == 2 and s["false_relearns_also_clean"] == 1
    r = {"summary": [s], "rows": rows, "seconds": 60.0,
         "checks": {"no_false_relearn": False, "bump_found_everywhere": False},
         "config": {"command": "dvs outlier-eval --online --cells 2", "jobs": 1, "cameras": 2, "train": 50,
                    "noise": 0.4, "stream": 40, "corruption": "defaults", "unchanged_ratio": 1.05, "bump_deg": 3.0,
                    "bump_mm": 5.0, "repaired_ratio": 1.5, "tasks": 2, "tasks_done": 2}}
    text = oo.section(r)
    assert "| ur5 | 2 | 6 | 1 |" in text and "| 1/2 | 2 / 2 | 0 | 0 |" in text and "no_false_relearn FAIL" in text


def test_the_cli_refuses_a_stream_too_short_to_bump_in_one_line(capsys):
    from durablevs.cli.main import main

    assert main(["outlier-eval", "--online", "--stream", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--stream must be >= 4" in err[0]
