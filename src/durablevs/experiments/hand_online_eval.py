"""Online change detection for eye-in-hand and mixed rigs (``dvs hand-online-eval``, issue 20 item 4).

Index letters: T samples, n joints, m features, c cameras. Cells come from ``durablevs.sim.zoo_hand`` (numpy DH +
``cv2.projectPoints``, independent of the model). Scenarios (``SCENARIOS``), each a change of the cell's truth:

* ``hand-camera-moved`` (rig ``hand``) and ``hand-camera-moved-mixed`` (rig ``mixed``): the hand camera's mount
  on the flange turned ``move_deg`` about the camera's centre and shifted ``move_mm`` (T_ee_cam changed);
  expected: module ``camera``, kind ``hand-camera-moved`` / ``hand-camera-changed``, camera 0.
* ``world-marker-moved`` (rig ``hand``) and ``world-marker-moved-mixed`` (rig ``mixed``, where the fixed camera
  may see the board too): one board marker turned ``move_deg`` about its centre and shifted ``move_mm``;
  expected: module ``features``, kind ``world-marker-moved``, its 4 corners.
* ``fixed-camera-bumped`` (rig ``mixed``): the fixed camera (camera 1) turned ``move_deg`` about its centre and
  shifted ``move_mm``; expected: module ``camera``, kind ``camera-moved`` / ``camera-changed``, camera 1.
* ``unchanged`` (both rigs): ``unchanged_samples`` samples of the same cell; alarms and changes counted.

Each trial starts an :class:`~durablevs.online.OnlineLearner` from the cell's TRUE model (``true_arrays()``, put
into the learned gauge; the learned noise level is the data's), with ``history`` samples of the unchanged cell in
its buffer (as ``online_eval``), streams ``samples`` samples of the changed cell one at a time and records the
held-out error after each. The floor is ``online_eval``'s: the mean pixel error of the changed cell's true model
(here its noise-free ``project``) on the same held-out noisy samples; "repaired" = held-out error <= 1.5 x floor.
A change is "detected" at its first alarm and "attributed" at its first event (1-based sample counts).

``hand_online_eval(config)`` -> result dict; ``section(result)`` -> markdown (``docs/eye_in_hand_online.md``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys
import time

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv, np_T
from durablevs.core.model import DVSModel
from durablevs.experiments.common import turned_pose
from durablevs.io.atomic import atomic_write, write_json_atomic
from durablevs.learning.learn import learn
from durablevs.online import OnlineLearner
from durablevs.online.learner import mounted_base_gauge
from durablevs.sim.zoo_hand import make_hand_cell

log = logging.getLogger(__name__)

SCENARIOS = ("hand-camera-moved", "hand-camera-moved-mixed", "world-marker-moved", "fixed-camera-bumped",
             "unchanged", "world-marker-moved-mixed")
RIG = {"hand-camera-moved": "hand", "hand-camera-moved-mixed": "mixed", "world-marker-moved": "hand",
       "fixed-camera-bumped": "mixed", "world-marker-moved-mixed": "mixed"}
KINDS = {"hand-camera-moved": ("hand-camera-moved", "hand-camera-changed"),
         "hand-camera-moved-mixed": ("hand-camera-moved", "hand-camera-changed"),
         "world-marker-moved": ("world-marker-moved",), "world-marker-moved-mixed": ("world-marker-moved",),
         "fixed-camera-bumped": ("camera-moved", "camera-changed")}
CHECKPOINTS = (1, 2, 3, 5, 10)


@dataclasses.dataclass
class HandOnlineConfig:
    """The settings of ``dvs hand-online-eval``: ``robots`` (zoo families), ``cells`` per robot, ``samples``
    streamed after the change, ``history`` samples of the unchanged cell in the buffer, ``test_samples`` held out,
    ``noise`` px, the change's size (``move_deg``, ``move_mm``), ``unchanged_samples`` per unchanged trial;
    ``start``: "true" (the cell's true model) or "learned" (``learn`` on ``train`` samples of the unchanged cell,
    which are then the buffer's history)."""

    robots: tuple = ("ur5", "iiwa7", "random6")
    cells: int = 3
    scenarios: tuple = SCENARIOS
    samples: int = 10
    history: int = 30
    test_samples: int = 100
    noise: float = 0.4
    move_deg: float = 3.0
    move_mm: float = 5.0
    unchanged_samples: int = 200
    alpha: float = 1e-3
    seed: int = 0
    start: str = "true"
    train: int = 50


def change_hand_cell(cell, scenario: str, rng, move_deg: float = 3.0, move_mm: float = 5.0):
    """The changed cell (a copy) and the truth: (cell', {"module", "cameras" | "features", "kinds"})."""
    if scenario == "unchanged":
        return cell, {"module": None}
    if scenario in ("hand-camera-moved", "hand-camera-moved-mixed"):
        new = dataclasses.replace(cell, T_ee_cam=turned_pose(cell.T_ee_cam, rng, move_deg, move_mm / 1000.0))
        return new, {"module": "camera", "cameras": [0], "kinds": list(KINDS[scenario])}
    if scenario == "fixed-camera-bumped":
        if cell.c < 2:
            raise DVSError("fixed-camera-bumped needs a mixed cell (a fixed camera 1)")
        Tc = cell.T_cam_world.copy()
        Tc[1] = np_inv(turned_pose(np_inv(Tc[1]), rng, move_deg, move_mm / 1000.0))
        return dataclasses.replace(cell, T_cam_world=Tc), {"module": "camera", "cameras": [1],
                                                           "kinds": list(KINDS[scenario])}
    if scenario in ("world-marker-moved", "world-marker-moved-mixed"):
        g = int(rng.integers(cell.p_world.shape[0] // 4))
        p = cell.p_world.copy()
        corners = p[4 * g:4 * g + 4]
        ctr = corners.mean(0)
        T = turned_pose(np_T(np.eye(3), ctr), rng, move_deg, move_mm / 1000.0)
        p[4 * g:4 * g + 4] = (corners - ctr) @ T[:3, :3].T + T[:3, 3]
        nrm = cell.normals_world.copy()
        nrm[g] = T[:3, :3] @ nrm[g]
        j0 = cell.k + 4 * g  # the marker's first feature index (flange markers come first)
        return (dataclasses.replace(cell, p_world=p, normals_world=nrm),
                {"module": "features", "features": list(range(j0, j0 + 4)), "kinds": list(KINDS[scenario])})
    raise DVSError(f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")


def true_model(cell, noise: float) -> DVSModel:
    """The cell's true model (``true_arrays()``) in the learned gauge, with the data's noise level in its meta."""
    a = cell.true_arrays()
    m0 = DVSModel.from_arrays(a["T_world_base"], a["dh"], a["p_ee"], a["K"], a["T_cam_world"],
                              a["joint_types"] if "P" in a["joint_types"] else None,
                              camera_mount=a["camera_mount"], feature_mount=a["feature_mount"])
    P = mounted_base_gauge(m0.params())
    return DVSModel.from_params(P, gauge=m0.gauge, image_size=cell.image_size.copy(),
                                meta={"noise_sigma_px": float(noise)})


def _mean_error(model: DVSModel, q: np.ndarray, px: np.ndarray) -> float:
    pred = model.predict_np(q)
    d = np.linalg.norm(pred - px, axis=-1)
    ok = np.isfinite(d)
    return float(d[ok].mean()) if ok.any() else float("nan")


def _correct(ev: dict | None, truth: dict) -> bool:
    if ev is None or truth["module"] is None or ev["module"] != truth["module"] or ev["kind"] not in truth["kinds"]:
        return False
    if "cameras" in truth and sorted(ev["cameras"]) != truth["cameras"]:
        return False
    return not ("features" in truth and sorted(ev["features"]) != truth["features"])


def run_trial(robot: str, ci: int, scenario: str, rig: str, a: HandOnlineConfig, cache: dict | None = None) -> dict:
    """One trial: cell ``ci`` of ``robot`` (rig ``rig``), changed as ``scenario``, streamed one sample at a time.
    ``cache``: learned models (and their training sets) by (robot, cell, rig), shared by the scenarios."""
    cell = make_hand_cell(robot, ci, rig=rig)
    ts = 1000 * (a.seed + 1) + 17 * ci + 3 + 101 * SCENARIOS.index(scenario)
    rng = np.random.default_rng(ts)
    changed, truth = change_hand_cell(cell, scenario, rng, a.move_deg, a.move_mm)
    if a.start == "learned":
        key = (robot, ci, rig)
        if cache is None or key not in cache:
            train = cell.dataset(a.train, 500_000 + 17 * ci, a.noise)
            t1 = time.perf_counter()
            got = (learn(train).model, train)
            log.info(f"{robot} cell {ci} ({rig}): learned from {a.train} samples ({time.perf_counter() - t1:.0f} s)")
            if cache is None:
                cache = {}
            cache[key] = got
        model, history = cache[key]
    else:
        model = true_model(cell, a.noise)
        history = cell.dataset(a.history, ts + 5, a.noise)
    S = a.unchanged_samples if scenario == "unchanged" else a.samples
    stream = changed.dataset(S, ts + 7, a.noise)
    out = {"robot": robot, "cell": ci, "rig": rig, "scenario": scenario, "truth": truth, "samples": S,
           "camera_mount": cell.camera_mount, "m": cell.m}
    learner = OnlineLearner(model, alpha=a.alpha, history=history)
    t0 = time.perf_counter()
    errs = []
    track = scenario != "unchanged"
    if track:
        test = changed.dataset(a.test_samples, ts + 13, a.noise)
        floor = float(np.nanmean(np.linalg.norm(changed.project(test.joints) - test.pixels, axis=-1)))
        out["floor"] = floor
        errs.append(_mean_error(learner.model, test.joints, test.pixels) / floor)
        if "features" in truth:  # the samples that show the moved marker (to any camera)
            out["marker_seen"] = np.isfinite(stream.pixels[:, :, truth["features"], 0]).any((1, 2)).tolist()
        if scenario == "fixed-camera-bumped":  # does the fixed camera see world (board) markers in the stream?
            out["fixed_sees_board"] = float(np.isfinite(stream.pixels[:, 1, cell.k:, 0]).any(-1).mean())
    first = None
    for t in range(S):
        ev = learner.observe(stream.joints[t], stream.pixels[t])
        if ev is not None and first is None:
            first = ev
        if track:
            errs.append(_mean_error(learner.model, test.joints, test.pixels) / floor)
    out["seconds"] = time.perf_counter() - t0
    out["alarms"] = list(learner.alarms)
    out["events"] = [e.to_dict() for e in learner.events]
    if not track:
        return out
    fe = None if first is None else first.to_dict()
    out["ratios"] = errs
    out["first_event"] = fe
    out["detection_delay"] = None if not learner.alarms else int(learner.alarms[0]) + 1
    out["event_delay"] = None if fe is None else int(fe["t"]) + 1
    out["correct"] = _correct(fe, truth)
    out["repaired_within_3"] = bool(out["correct"] and len(errs) > 3 and errs[3] <= 1.5)
    return out


def summarise(trials: list) -> dict:
    """Trials of one (robot, scenario) -> counts and medians."""
    t0 = trials[0]
    out = {"robot": t0["robot"], "scenario": t0["scenario"], "rig": t0["rig"], "trials": len(trials)}
    if t0["scenario"] == "unchanged":
        out["samples"] = int(sum(t["samples"] for t in trials))
        out["alarms"] = int(sum(len(t["alarms"]) for t in trials))
        out["changes"] = int(sum(len(t["events"]) for t in trials))
        return out
    d = [t["detection_delay"] for t in trials]
    e = [t["event_delay"] for t in trials]
    out["detected_in_1"] = int(sum(x == 1 for x in d))
    out["detected"] = int(sum(x is not None for x in d))
    out["attributed"] = int(sum(t["correct"] for t in trials))
    out["attributed_within_3"] = int(sum(t["correct"] and t["event_delay"] <= 3 for t in trials))
    out["event_delay_median"] = float(np.median([x for x in e if x is not None])) if any(x is not None for x in e) \
        else None
    out["repaired_within_3"] = int(sum(t["repaired_within_3"] for t in trials))
    out["repaired_within_5"] = int(sum(t["correct"] and len(t["ratios"]) > 5 and t["ratios"][5] <= 1.5
                                       for t in trials))
    R = np.array([t["ratios"] for t in trials], float)
    out["ratio_median"] = {str(k): float(np.median(R[:, k])) for k in CHECKPOINTS if k < R.shape[1]}
    out["ratio_max"] = {str(k): float(np.max(R[:, k])) for k in CHECKPOINTS if k < R.shape[1]}
    out["ratio_before"] = float(np.median(R[:, 0]))
    out["floor_px_median"] = float(np.median([t["floor"] for t in trials]))
    out["extra_events"] = int(sum(max(len(t["events"]) - 1, 0) for t in trials))
    if "marker_seen" in t0:  # the moved marker's sightings up to and including its event
        sg = [int(np.sum(t["marker_seen"][:t["event_delay"]])) for t in trials if t["event_delay"] is not None]
        out["sightings_at_event_median"] = float(np.median(sg)) if sg else None
        out["sightings_at_event_max"] = int(max(sg)) if sg else None
    if "fixed_sees_board" in t0:
        out["fixed_sees_board"] = int(sum(t["fixed_sees_board"] > 0 for t in trials))
    out["wrong"] = [(t["cell"], t["first_event"]["kind"] if t["first_event"] else None) for t in trials
                    if not t["correct"]]
    return out


def hand_online_eval(a: HandOnlineConfig) -> dict:
    """Every (robot, scenario) for ``a.cells`` cells -> {"config", "summary": [...], "trials": [...], "seconds"}."""
    if a.start not in ("true", "learned"):
        raise DVSError(f"--start must be true or learned, found {a.start!r}")
    if a.cells < 1 or a.samples < 3:
        raise DVSError(f"--cells must be >= 1 and --samples >= 3, found {a.cells} and {a.samples}")
    for s in a.scenarios:
        if s not in SCENARIOS:
            raise DVSError(f"unknown scenario {s!r}; expected one of {', '.join(SCENARIOS)}")
    t0 = time.perf_counter()
    trials, summary = [], []
    cache: dict = {}
    for robot in a.robots:
        for s in a.scenarios:
            rigs = ("hand", "mixed") if s == "unchanged" else (RIG[s],)
            for rig in rigs:
                tr = []
                for ci in range(a.cells):
                    r = run_trial(robot, ci, s, rig, a, cache)
                    fe = r.get("first_event")
                    log.info(f"{robot} cell {ci} {s} ({rig}): alarm at {r.get('detection_delay')}, event "
                             f"{fe['kind'] if fe else None} {fe['cameras'] if fe else ''} at {r.get('event_delay')}, "
                             f"correct {r.get('correct')}, ratio after 3 "
                             f"{r['ratios'][3] if 'ratios' in r else float('nan'):.2f}, {len(r['alarms'])} alarms "
                             f"({r['seconds']:.1f} s)")
                    tr.append(r)
                summary.append(summarise(tr))
                trials += tr
    return {"config": dataclasses.asdict(a), "summary": summary, "trials": trials,
            "seconds": time.perf_counter() - t0}


def write_json(res: dict, path: str) -> None:
    """The result as JSON, written atomically (plain floats)."""
    write_json_atomic(path, json.loads(json.dumps(res, default=float)))


def _f(x, fmt=".2f") -> str:
    return "-" if x is None else format(x, fmt)


def section(r: dict) -> str:
    """The markdown of a ``hand_online_eval`` result."""
    cfg = r["config"]
    learned = cfg.get("start") == "learned"
    L = ["## Online change detection with a wrist camera" + (" (learned models)" if learned else ""), "",
         f"`dvs hand-online-eval --robots {' '.join(cfg['robots'])} --cells {cfg['cells']} --samples "
         f"{cfg['samples']}{' --start learned' if learned else ''} "
         f"--out {r.get('out', 'docs/eye_in_hand_online.json')}` ({r['seconds'] / 60:.0f} min on a shared 2-core "
         "machine).", "",
         f"`sim.zoo_hand` cells ({cfg['cells']} per robot), {cfg['noise']} px noise. Each trial starts the online "
         + (f"learner from the model learned on {cfg['train']} samples of the unchanged cell (also its buffer)"
            if cfg.get("start") == "learned" else
            f"learner from the cell's true model (in the learned gauge) with {cfg['history']} samples of the "
            "unchanged cell in its buffer")
         + f", changes the cell by {cfg['move_deg']:g} deg / {cfg['move_mm']:g} mm, and streams "
         f"{cfg['samples']} samples of the changed cell one at a time. Floor = the changed cell's true model on "
         f"{cfg['test_samples']} held-out noisy samples (as `dvs online-eval`); ratio = the learner's model's "
         "held-out error / floor. Detected = first alarm at that sample; attributed = the first event names the "
         "right module, kind and camera / marker; repaired = attributed and ratio <= 1.5 after 3 samples.", "",
         "| robot | change | rig | detected in 1 sample | attributed (by 3) | event at (median) | repaired "
         "<= 1.5x by 3 | by 5 | ratio after 1 / 2 / 3 / 10 (median) | max after 3 | further events |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in r["summary"]:
        if s["scenario"] == "unchanged":
            continue
        rm = s["ratio_median"]
        L.append(f"| {s['robot']} | {s['scenario']} | {s['rig']} | {s['detected_in_1']}/{s['trials']} | "
                 f"{s['attributed']}/{s['trials']} ({s['attributed_within_3']}) | {_f(s['event_delay_median'], 'g')} | "
                 f"{s['repaired_within_3']}/{s['trials']} | {s.get('repaired_within_5', '-')}/{s['trials']} | "
                 f"{_f(rm.get('1'))} / {_f(rm.get('2'))} / "
                 f"{_f(rm.get('3'))} / {_f(rm.get('10'))} | {_f(s['ratio_max'].get('3'))} | {s['extra_events']} |")
    un = [s for s in r["summary"] if s["scenario"] == "unchanged"]
    if un:
        L += ["", "Unchanged cells (false alarms): "
              + "; ".join(f"{s['robot']} {s['rig']}: {s['alarms']} alarms, {s['changes']} changes in "
                          f"{s['samples']} samples" for s in un) + "."]
    sg = [s for s in r["summary"] if s.get("sightings_at_event_median") is not None]
    if sg:
        L += ["", "Moved world markers: the event came at the marker's "
              + ", ".join(f"{s['sightings_at_event_median']:g} (max {s['sightings_at_event_max']}, {s['robot']} "
                          f"{s['rig']})" for s in sg)
              + " sighting (median): a marker seen by one camera only is set aside as a possibly wrong detection "
                "at its first sighting (`online.screen`), and one anomalous marker is no evidence of a change until "
                "it is seen anomalous again."]
    fb = [s for s in r["summary"] if "fixed_sees_board" in s]
    if fb:
        L += ["", "Fixed-camera bumps: the fixed camera saw board markers in "
              + ", ".join(f"{s['fixed_sees_board']}/{s['trials']} ({s['robot']})" for s in fb)
              + " of the trials' streams."]
    miss = [f"{s['robot']} {s['scenario']}: cells {[w[0] for w in s['wrong']]}" for s in r["summary"]
            if s.get("wrong")]
    if miss:
        L += ["", "Misattributed or undetected: " + "; ".join(miss) + "."]
    return "\n".join(L) + "\n"


def _sightings(rows: list) -> str:
    """The median sightings at the event of the moved-marker rows, as "2nd-3rd" ('' when not recorded)."""
    v = [s["sightings_at_event_median"] for s in rows if s.get("sightings_at_event_median") is not None]
    if not v:
        return ""
    nth = lambda x: f"{x:g}" + ({1: "st", 2: "nd", 3: "rd"}.get(int(x), "th") if x == int(x) else "")  # noqa: E731
    return nth(min(v)) if min(v) == max(v) else f"{nth(min(v))}-{nth(max(v))}"


def readme_section(r: dict, learned: dict | None = None) -> str:
    """The README paragraph (``docs/readme_honline.md``): what the online learner tells you for a wrist camera,
    with the numbers of a ``hand_online_eval`` result (``learned``: a ``--start learned`` result, one sentence)."""
    cfg = r["config"]
    rows = [s for s in r["summary"] if s["scenario"] != "unchanged"]

    def tot(scen, key):
        ss = [s for s in rows if s["scenario"] == scen]
        return sum(s[key] for s in ss), sum(s["trials"] for s in ss)

    hc = [tot(s, "repaired_within_3") for s in ("hand-camera-moved", "hand-camera-moved-mixed")]
    hc5 = [tot(s, "repaired_within_5") for s in ("hand-camera-moved", "hand-camera-moved-mixed")]
    delay = {s["scenario"]: [] for s in rows}
    for s in rows:
        delay[s["scenario"]].append(s["event_delay_median"])

    def dl(scen):
        v = [x for x in delay.get(scen, []) if x is not None]
        return f"{min(v):g}-{max(v):g}" if v and min(v) != max(v) else (f"{v[0]:g}" if v else "-")

    wm, fb = tot("world-marker-moved", "attributed"), tot("fixed-camera-bumped", "detected_in_1")
    wm2 = tot("world-marker-moved-mixed", "attributed")
    wm_rows = [s for s in rows if s["scenario"] == "world-marker-moved"]
    fba = tot("fixed-camera-bumped", "attributed_within_3")
    un = [s for s in r["summary"] if s["scenario"] == "unchanged"]
    L = ["### Online: a wrist camera that moved, a marker that moved", "",
         "With a wrist camera (`camera_mount` `H`) and markers on the table (`feature_mount` `W`), `dvs update` "
         "and `OnlineLearner` weigh two more ways the cell can change: **the hand camera moved on its mount** "
         "(its flange-to-camera transform T_cam_ee is re-learned, with its intrinsics as a competing hypothesis; "
         "reported as `hand-camera-moved` / `hand-camera-changed`, module `camera`) and **a marker on the table "
         "moved** (its 4 corners are re-learned in the world frame; `world-marker-moved`, module `features`). "
         "A camera fixed in the world keeps its `camera-moved` meaning (its T_cam_world). Everything else is "
         "held as data while one module is re-learned, so the arm's kinematics and the other cameras keep their "
         "calibration.", "",
         "What it tells you: the event's `kind`, `module`, `cameras` / `features`, the sample of the first "
         "alarm, the RMS residual before and after, and `confident` (whether the re-learned module is "
         "determined by the samples seen). A wrist camera alone cannot tell, from one sample, a bumped mount "
         "from an arm that is somewhere else (both move every pixel the same way), so it needs a second sample; "
         "a fixed camera that sees the flange or the table, or a wrist camera that sees the table while a "
         "fixed camera is bumped, gives a reference that decides in one.", "",
         f"Measured (`dvs hand-online-eval --robots {' '.join(cfg['robots'])} --cells {cfg['cells']}`, "
         f"`sim.zoo_hand` cells, {cfg['noise']} px noise, {cfg['move_deg']:g} deg / {cfg['move_mm']:g} mm changes, "
         "learner started from the true model): "
         f"a wrist camera moved on its mount was detected, attributed and repaired to <= 1.5x the noise floor "
         f"within 3 samples in {hc[0][0]}/{hc[0][1]} wrist-only cells and {hc[1][0]}/{hc[1][1]} mixed cells "
         f"(within 5: {hc5[0][0]}/{hc5[0][1]} and {hc5[1][0]}/{hc5[1][1]}; the event came at sample "
         f"{dl('hand-camera-moved')} wrist-only, {dl('hand-camera-moved-mixed')} mixed, median per robot); "
         f"a moved table marker was attributed in {wm[0]}/{wm[1]} (at sample {dl('world-marker-moved')}"
         + (f", its {sight} sighting" if (sight := _sightings(wm_rows)) else "")
         + ": its first sighting is set aside as a possibly wrong detection)"
         + (f", in mixed rigs in {wm2[0]}/{wm2[1]} (at sample {dl('world-marker-moved-mixed')})" if wm2[1] else "")
         + "; a bumped fixed camera in a mixed rig was "
         f"detected at the first sample in {fb[0]}/{fb[1]} and attributed within 3 in {fba[0]}/{fba[1]}; "
         + "unchanged cells: " + ", ".join(f"{s['alarms']} alarms / {s['changes']} changes in {s['samples']} "
                                           f"samples ({s['robot']}, {s['rig']})" for s in un)
         + "."]
    if learned is not None:
        lc = learned["config"]
        lr = [s for s in learned["summary"] if s["scenario"] in ("hand-camera-moved", "hand-camera-moved-mixed")]
        ok3 = sum(s["repaired_within_3"] for s in lr)
        ok5 = sum(s["repaired_within_5"] for s in lr)
        n = sum(s["trials"] for s in lr)
        att = sum(s["attributed"] for s in learned["summary"] if s["scenario"] != "unchanged")
        na = sum(s["trials"] for s in learned["summary"] if s["scenario"] != "unchanged")
        ns = sum(s["samples"] for s in learned["summary"] if s["scenario"] == "unchanged")
        false = [e for t in learned["trials"] if t["scenario"] == "unchanged" for e in t["events"]]
        ch = f"{len(false)} change{'s' if len(false) != 1 else ''} declared in {ns} unchanged samples"
        if false:
            kinds = sorted({e["kind"] for e in false})
            b = [e["residual_before_px"] for e in false]
            a = [e["residual_after_px"] for e in false]
            ch += (f" ({', '.join(kinds)}: RMS residual {min(b):.2f}-{max(b):.2f} -> {min(a):.2f}-{max(a):.2f} px; "
                   "the learned model re-fitted where it predicted worse than the noise, the cell did not change)")
        L[-1] += (f" Started from models learned on {lc['train']} samples (`--start learned`, {lc['cells']} cells per "
                  f"robot): the wrist camera's move repaired within 3 samples in {ok3}/{n} (within 5: {ok5}/{n}), "
                  f"every change attributed in {att}/{na}, {ch}.")
    L[-1] += " Details: `docs/eye_in_hand_online.md`."
    return "\n".join(L) + "\n"


def resummarise(r: dict) -> dict:
    """The result with its summary recomputed from its trials (grouped by robot, scenario, rig, in order)."""
    groups: dict = {}
    for t in r["trials"]:
        groups.setdefault((t["robot"], t["scenario"], t["rig"]), []).append(t)
    return {**r, "summary": [summarise(v) for v in groups.values()]}


def render(path: str, learned_path: str | None = None) -> None:
    """``python -m durablevs.experiments.hand_online_eval docs/eye_in_hand_online.json
    [docs/eye_in_hand_online_learned.json]``: writes ``docs/eye_in_hand_online.md`` (``section`` of each) and
    ``docs/readme_honline.md`` (``readme_section``) next to the first."""
    with open(path) as f:
        r = resummarise(json.load(f))
    rl = None
    if learned_path:
        with open(learned_path) as f:
            rl = resummarise(json.load(f))
    d = os.path.dirname(os.path.abspath(path))
    md = section(r) + ("" if rl is None else "\n" + section(rl))
    atomic_write(os.path.join(d, "eye_in_hand_online.md"), lambda f: f.write(md), "w", ".md")
    atomic_write(os.path.join(d, "readme_honline.md"), lambda f: f.write(readme_section(r, rl)), "w", ".md")


if __name__ == "__main__":
    render(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else None)
