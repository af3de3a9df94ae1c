"""Active collection's learning rounds (``learning.suggest.round_learn``, issue 19 item 2): a round after the
first learns warm from the previous round's model and afresh and keeps the better fit on the same data."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from durablevs.core.errors import DVSError
from durablevs.core.metrics import FitVerdict
from durablevs.experiments.zoo_eval import zoo_cell
from durablevs.learning.learn import learn
from durablevs.learning.suggest import (
    Region,
    collect_active,
    extended,
    robust_cost,
    round_learn,
    spread_design,
    suggest,
)


@pytest.fixture(scope="module")
def wrong_basin():
    """The active evaluation's iiwa7 cell 2 (``experiments.active_eval.run_cell``) at its second round: 6
    spread configurations, then the suggested 7th. The fresh learner lands on these 7 samples in a basin 127x
    the floor held out (docs/active.json before warm rounds); the 6-sample model starts stage c in the right
    one. (first round's LearnResult, the 7-sample dataset, the cell)."""
    torch.set_num_threads(1)
    cell = zoo_cell("iiwa7", 2, 2)
    region = Region(cell.arm.home, cell.arm.spread, cell.arm.limits)
    rng = np.random.default_rng(5002)
    q0 = spread_design(region, 6, lambda q: bool(cell._cameras_seeing(q[None], 4)[0] >= 2), seed=7002)
    seq = cell.dataset(2, 1002, 0.4)
    ds6 = replace(seq, joints=q0, pixels=cell.render(q0, 0.4, rng), actions=np.diff(q0, axis=0), extra={})
    first = learn(ds6, seed=2)
    sug = suggest(first.model, 1, 300, 2 + 6, limits=region.limits, region=region, horizon=4)
    return first, extended(ds6, sug.joints, cell.render(sug.joints, 0.4, rng)), cell


def _heldout(model, cell) -> float:
    te = cell.dataset(60, 2002, 0.4)
    return float(np.nanmean(np.linalg.norm(model.predict_np(te.joints) - te.extra["true_pixels"], axis=-1)))


def test_warm_round_is_taken_where_the_fresh_learner_lands_in_a_wrong_basin(wrong_basin):
    first, ds7, cell = wrong_basin
    res, info = round_learn(ds7, first, seed=2, how="both")
    assert info["learner"] == "warm" and info["warm_cost"] < info["fresh_cost"]
    assert res.model.meta["refit"]["warm"] and res.fit is not None and res.fit.explains
    assert "predicted" in res.model.meta and "joint_support" in res.model.meta  # as learn records them
    fresh, finfo = round_learn(ds7, first, seed=2, how="fresh")
    assert finfo["learner"] == "fresh" and finfo["warm_cost"] is None
    assert robust_cost(fresh.model, ds7) == pytest.approx(info["fresh_cost"])
    assert _heldout(res.model, cell) < 0.5 * _heldout(fresh.model, cell)  # the cost chose the better model


def test_fresh_round_is_taken_when_the_warm_start_is_another_cells_model(wrong_basin):
    first, _, _ = wrong_basin
    other = zoo_cell("iiwa7", 2, 3).dataset(10, 1003, 0.4)  # another rig: the 6-sample model explains nothing
    res, info = round_learn(other, first, seed=3, how="both")
    assert info["learner"] == "fresh" and info["warm_cost"] is not None
    assert info["fresh_cost"] < info["warm_cost"] and res.fit is not None and res.fit.explains


def test_fresh_round_when_the_previous_fit_is_poor_and_in_the_first_round(wrong_basin):
    first, ds7, _ = wrong_basin
    poor = replace(first, fit=FitVerdict(False, "shuffled", 9.0, 0.5, 1, 0.4, 2.0, 0.05, []))
    res, info = round_learn(ds7, poor, seed=2, how="both")
    assert info["learner"] == "fresh" and info["warm_cost"] is None and "previous fit poor" in info["reason"]
    _, info0 = round_learn(ds7, None, seed=2, how="warm")
    assert info0["learner"] == "fresh" and info0["reason"] == ""


def test_collect_active_records_the_learner_of_each_round(wrong_basin):
    _, ds7, cell = wrong_basin
    init = replace(ds7, joints=ds7.joints[:6], pixels=ds7.pixels[:6], actions=np.diff(ds7.joints[:6], axis=0))
    region = Region(cell.arm.home, cell.arm.spread, cell.arm.limits)

    def observe(q):  # the fixture's 7th sample, noise included
        assert np.allclose(q, ds7.joints[6:7])
        return ds7.pixels[6:7]

    rounds: list = []

    def on_round(r, model):  # stop after the second round, as the evaluation stops at its target
        rounds.append(r)
        if r["samples"] == 7:
            raise StopIteration

    with pytest.raises(StopIteration):
        collect_active(observe, init, k=1, tol=-1.0, max_samples=30, pool=300, seed=2, region=region,
                       on_round=on_round)
    assert [r["learner"] for r in rounds] == ["fresh", "warm"]  # the wrong basin above, warm-started out
    assert rounds[1]["warm_cost"] < rounds[1]["fresh_cost"] and rounds[1]["explains"]
    with pytest.raises(DVSError, match="fits must be one of"):
        collect_active(observe, init, fits="cold")


def test_the_evaluation_counts_the_warm_rounds_kept():
    from durablevs.experiments.active_eval import section, summarize

    pt = {"ratio": 1.0, "predicted_ratio": 1.0}
    rows = [{"robot": "ur5", "seed": s, "predicted": [], "random": [{**pt, "samples": 9}], "needed_random": 9,
             "needed_active": 8, "active": [{**pt, "samples": 6, "learner": "fresh"},
                                            {**pt, "samples": 7, "learner": "warm"},
                                            {**pt, "samples": 8, "learner": "fresh" if s else "warm"}]}
            for s in range(2)]
    s = summarize(rows)
    assert (s["rounds_after_first"], s["rounds_warm"]) == (4, 3)
    cfg = {"command": "c", "cameras": 2, "noise_px": 0.4, "test_samples": 1, "initial": 6, "round_fits": "both"}
    md = section({"config": cfg, "summary": {"robots": [s]}})
    assert "ur5 3 of 4" in md and "learns warm from the previous round's model and afresh" in md
