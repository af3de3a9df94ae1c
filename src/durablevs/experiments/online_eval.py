"""Online-recalibration experiments on synthetic cells (``dvs online-eval``): change a cell, stream new samples
one at a time into an :class:`~durablevs.online.OnlineLearner`, and record the held-out error after each.

Index letters: T samples, n joints, m features, c cameras. Scenarios (``SCENARIOS``): camera-moved, camera-added,
new-marker, links-changed (the four with re-learning curves), unchanged (false alarms over many samples) and
servo-bump (a camera bumped while servoing, with and without the learner in the loop).

``online_eval(config)`` runs the trials of the chosen scenarios and returns their summaries and trials;
``write_outputs`` writes the table (.json, .csv) and the figure (.png). Progress lines go to this module's
logger (INFO).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time

import numpy as np

from durablevs.control import DVSInference, ServoConfig, servo
from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv
from durablevs.core.metrics import error_stats
from durablevs.experiments.choices import SCENARIOS
from durablevs.experiments.common import turned_pose
from durablevs.io.model_file import load_model, save_model
from durablevs.learning.learn import learn
from durablevs.online import OnlineController, OnlineLearner
from durablevs.sim.servo_cell import SyntheticRobotCell
from durablevs.sim.synthetic import make_synthetic_cell, marker_layout

log = logging.getLogger(__name__)

EXPECTED = {"camera-moved": "camera", "camera-added": "camera", "new-marker": "features", "links-changed": "kinematics"}


@dataclasses.dataclass
class EvalConfig:
    """The settings of an evaluation (the ``dvs online-eval`` flags). ``samples``: new samples per trial (None:
    30; unchanged: 1000); ``cells``: distinct cells, i.e. learned models (None: min(trials, 5)); ``cache``: folder
    for the learned models; ``out``: folder for the table and the figure."""

    trials: int = 5
    cells: int | None = None
    samples: int | None = None
    train: int = 50
    test_samples: int = 100
    robot: str = "ur5"
    cameras: int = 2
    noise: float = 0.4
    move_deg: float = 3.0
    move_cm: float = 5.0
    link_sigma_cm: float = 1.0
    alpha: float = 1e-3
    seed: int = 0
    cache: str | None = None
    out: str | None = None


def scenarios(spec: str) -> list:
    """'camera-moved,new-marker' or 'all' (the first four) -> the scenario names; DVSError for an unknown one."""
    scen = [s.strip() for s in spec.split(",")]
    if scen == ["all"]:
        scen = list(SCENARIOS[:4])
    for s in scen:
        if s not in SCENARIOS:
            raise DVSError(f"unknown scenario {s!r}; expected one of {', '.join(SCENARIOS)} or all")
    return scen


def change_cell(cell, scenario: str, rng, move_deg=3.0, move_cm=5.0, link_sigma_cm=1.0):
    """The changed cell and a description of the truth: (cell', truth dict)."""
    if scenario == "unchanged":
        return cell, {"module": None}
    if scenario == "camera-moved":
        k = int(rng.integers(cell.c))
        Tc = cell.T_cam_world.copy()  # turned about its own centre
        Tc[k] = np_inv(turned_pose(np_inv(Tc[k]), rng, move_deg, move_cm / 100.0))
        return dataclasses.replace(cell, T_cam_world=Tc), {"module": "camera", "cameras": [k]}
    if scenario == "camera-added":
        other = make_synthetic_cell(cell.robot.name, 3, int(rng.integers(1 << 30)))
        j = 1  # the middle camera of a three-camera cell: between the two existing ones
        cat = lambda a, b: np.concatenate([a, b[j:j + 1]])  # noqa: E731
        new = dataclasses.replace(cell, K=cat(cell.K, other.K), K_nominal=cat(cell.K_nominal, other.K_nominal),
                                  T_cam_world=cat(cell.T_cam_world, other.T_cam_world),
                                  image_size=cat(cell.image_size, other.image_size))
        return new, {"module": "camera", "cameras": [cell.c]}
    if scenario == "new-marker":
        corners, normals = marker_layout(6, radius=0.05, height=0.10)
        g = int(rng.choice([3, 5]))  # positions between the existing markers, seen by at least one camera
        new = dataclasses.replace(cell, p_ee=np.concatenate([cell.p_ee, corners[4 * g:4 * g + 4]]),
                                  normals_ee=np.concatenate([cell.normals_ee, normals[g:g + 1]]))
        return new, {"module": "features", "features": list(range(cell.m, cell.m + 4))}
    if scenario == "links-changed":
        dh = cell.robot.dh.copy()
        lengths = np.abs(dh[:, 1:3]) > 1e-9
        dh[:, 1:3] += np.where(lengths, rng.normal(0, link_sigma_cm / 100.0, dh[:, 1:3].shape), 0.0)
        return dataclasses.replace(cell, robot=dataclasses.replace(cell.robot, dh=dh)), {"module": "kinematics"}
    raise DVSError(f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)} or all")


def _errors(model, test, base_c, base_m):
    """Held-out mean pixel errors of a model: over everything it predicts, and over the new part only."""
    pred = model.predict_np(test.joints)
    c, m = pred.shape[1], pred.shape[2]
    px = test.pixels[:, :c, :m]
    allerr = error_stats(pred, px)["mean"]
    if c > base_c:
        new = error_stats(pred[:, base_c:], px[:, base_c:])["mean"]
    elif m > base_m:
        new = error_stats(pred[:, :, base_m:], px[:, :, base_m:])["mean"]
    else:
        new = float("nan")
    return allerr, new


def _learned(cell, seed, a, cache):
    """The model learned from ``a.train`` samples of the cell, cached in the folder ``cache`` (None: no cache)."""
    path = None
    if cache:
        path = os.path.join(cache, f"{cell.robot.name}-c{cell.c}-cell{seed}-T{a.train}-noise{a.noise}.json")
        if os.path.exists(path):
            return load_model(path)
    res = learn(cell.dataset(a.train, seed, a.noise))
    if path:
        save_model(res.model, path)
    return res.model


def _correct(ev, truth) -> bool:
    if ev is None or truth["module"] is None:
        return False
    if ev.module != truth["module"]:
        return False
    if "cameras" in truth and sorted(ev.cameras) != truth["cameras"]:
        return False
    return not ("features" in truth and sorted(ev.features) != truth["features"])


def run_trial(scenario, model, cell, train, trial_seed, a) -> dict:
    """One trial: change the cell, stream new samples one at a time, held-out error after each."""
    rng = np.random.default_rng(trial_seed)
    changed, truth = change_cell(cell, scenario, rng, a.move_deg, a.move_cm, a.link_sigma_cm)
    S = a.samples if a.samples is not None else (1000 if scenario == "unchanged" else 30)
    stream = changed.dataset(S, trial_seed + 7, a.noise)
    test = changed.dataset(a.test_samples, trial_seed + 13, a.noise)
    true = changed.true_model()
    floor = error_stats(true.predict_np(test.joints), test.pixels)["mean"]
    _, floor_new = _errors(true, test, cell.c, cell.m)
    learner = OnlineLearner(model, alpha=a.alpha, nominal_intrinsics=stream.intrinsics, image_size=stream.image_size,
                            history=train)
    track = scenario != "unchanged"
    errs, errs_new, secs = [], [], []
    e0 = _errors(learner.model, test, cell.c, cell.m) if track else (float("nan"),) * 2
    errs.append(e0[0])
    errs_new.append(e0[1])
    first = None
    for t in range(S):
        t0 = time.perf_counter()
        ev = learner.observe(stream.joints[t], stream.pixels[t])
        secs.append(time.perf_counter() - t0)
        if ev is not None and first is None:
            first = ev
        if track:
            e = _errors(learner.model, test, cell.c, cell.m)
            errs.append(e[0])
            errs_new.append(e[1])
    return {"scenario": scenario, "seed": trial_seed, "truth": truth, "samples": S, "floor": floor,
            "floor_new": floor_new,
            "errors": errs, "errors_new": errs_new,
            "first_event": None if first is None else first.to_dict(),
            "events": [e.to_dict() for e in learner.events], "alarms": list(learner.alarms),
            "detection_delay": None if first is None else first.detected_at + 1,
            "event_delay": None if first is None else first.t + 1,
            "correct": _correct(first, truth), "seconds_per_sample": float(np.mean(secs)) if secs else 0.0,
            "max_seconds_per_sample": float(np.max(secs)) if secs else 0.0}


class BumpedCell:
    """A servo cell (``servo.SyntheticRobotCell``) whose cell is replaced by ``changed`` after ``at`` commands."""

    def __init__(self, rc, changed, at: int):
        self.rc, self.changed, self.at = rc, changed, int(at)
        self.n_joints, self.joint_limits = rc.n_joints, rc.joint_limits
        self.commands = 0

    def read_joints(self):
        return self.rc.read_joints()

    def command_joints(self, q):
        self.rc.command_joints(q)
        self.commands += 1
        if self.commands == self.at:
            self.rc.replace_cell(self.changed)

    def observe(self):
        return self.rc.observe()

    def true_pixels(self):
        return self.rc.true_pixels()


def servo_bump_trial(model, cell, trial_seed, a, bump_at: int = 1) -> dict:
    """Servo to a target (the features' pixels at random joints, in every camera) while one camera is bumped
    after ``bump_at`` commands; with the learned model alone (``fixed``), with an OnlineLearner in the loop
    (``online``), and without a bump (``no_bump``). The result is measured where the target still means the
    same pose: the final true pixel error in the cameras that stayed put, and the joint error to the target."""
    rng = np.random.default_rng(trial_seed)
    changed, truth = change_cell(cell, "camera-moved", rng, a.move_deg, a.move_cm)
    k = truth["cameras"][0]
    while True:  # a target both the bumped camera and the others see
        q_t = cell.sample_joints(1, rng, min_features=8)[0]
        target = cell.render(q_t[None])[0]
        seen = np.isfinite(target).all(-1).sum(-1)
        if seen[k] >= 4 and seen.sum() - seen[k] >= 4:
            break
    judge = target.copy()
    judge[k] = np.nan
    cfg = ServoConfig(tol_px=0.05, max_steps=40)
    lim = cell.robot.limits
    out = {"seed": trial_seed, "camera": k}
    for mode in ("no_bump", "fixed", "online"):
        rc = SyntheticRobotCell(cell, noise=a.noise, seed=trial_seed)
        bc = BumpedCell(rc, cell if mode == "no_bump" else changed, bump_at)
        if mode == "online":
            learner = OnlineLearner(model)
            ctrl = OnlineController(learner, lambda m: DVSInference(m, limits=lim))
        else:
            ctrl = DVSInference(model, limits=lim)
        r = servo(bc, target, ctrl, cfg, truth=bc.true_pixels, truth_target=judge)
        out[mode] = {"final_true_error_px": r.final_true_error, "steps": r.steps, "reason": r.reason,
                     "joint_error_rad": float(np.abs(r.joints[-1] - q_t).max()),
                     "events": [e.kind for e in getattr(ctrl, "events", [])]}
    return out


def summarise(trials: list) -> dict:
    """Trials of one scenario (``run_trial``) -> the median re-learning curve, detection and attribution rates."""
    sc = trials[0]["scenario"]
    out = {"scenario": sc, "trials": len(trials)}
    if sc == "unchanged":
        out["samples"] = int(sum(t["samples"] for t in trials))
        out["alarms"] = int(sum(len(t["alarms"]) for t in trials))
        out["changes"] = int(sum(len(t["events"]) for t in trials))
        out["seconds_per_sample_mean"] = float(np.mean([t["seconds_per_sample"] for t in trials]))
        return out
    E = np.array([t["errors"] for t in trials], float)
    En = np.array([t["errors_new"] for t in trials], float)
    F = np.array([t["floor"] for t in trials])[:, None]
    Fn = np.array([t["floor_new"] for t in trials])[:, None]
    R, Rn = E / F, En / Fn
    def med(x):  # a trial whose model does not predict the part yet counts as an infinite error
        v = float(np.median(np.nan_to_num(x, nan=np.inf)))
        return v if np.isfinite(v) else None

    has_new = bool(np.isfinite(Fn).all())
    out["curve"] = [{"new_samples": k,
                     "error_px_median": med(E[:, k]),
                     "ratio_median": med(R[:, k]),
                     "ratio_mean": float(np.mean(R[:, k])) if np.isfinite(R[:, k]).all() else None,
                     "frac_within_1.5": float(np.mean(np.nan_to_num(R[:, k], nan=np.inf) <= 1.5)),
                     "new_part_ratio_median": med(Rn[:, k]) if has_new else None,
                     "new_part_frac_within_1.5": float(np.mean(np.nan_to_num(Rn[:, k], nan=np.inf) <= 1.5))
                     if has_new else None}
                    for k in range(E.shape[1])]
    out["floor_px_median"] = float(np.median(F))
    d = [t["detection_delay"] for t in trials]
    ev = [t["event_delay"] for t in trials]
    out["detected"] = float(np.mean([x is not None for x in d]))
    out["detected_within_3"] = float(np.mean([x is not None and x <= 3 for x in d]))
    out["detection_delay_median"] = (float(np.median([x for x in d if x is not None]))
                                     if any(x is not None for x in d) else None)
    out["event_delay_median"] = (float(np.median([x for x in ev if x is not None]))
                                 if any(x is not None for x in ev) else None)
    out["event_within_3"] = float(np.mean([x is not None and x <= 3 for x in ev]))
    out["attribution_correct"] = float(np.mean([t["correct"] for t in trials]))
    out["extra_events"] = int(sum(max(len(t["events"]) - 1, 0) for t in trials))
    out["seconds_per_sample_mean"] = float(np.mean([t["seconds_per_sample"] for t in trials]))
    out["seconds_per_sample_max"] = float(np.max([t["max_seconds_per_sample"] for t in trials]))
    wrong = [(t["seed"], t["first_event"]["kind"] if t["first_event"] else None,
              t["first_event"]["cameras"] if t["first_event"] else None) for t in trials if not t["correct"]]
    out["wrong_trials"] = wrong
    return out


def summarise_servo(trials: list) -> dict:
    """Servo-bump trials (``servo_bump_trial``) -> final-error statistics per mode."""
    out = {"scenario": "servo-bump", "trials": len(trials)}
    for mode in ("no_bump", "fixed", "online"):
        e = np.array([t[mode]["final_true_error_px"] for t in trials], float)
        j = np.array([t[mode]["joint_error_rad"] for t in trials], float)
        out[mode] = {"median_px": float(np.median(e)), "p90_px": float(np.percentile(e, 90)),
                     "joint_error_median_rad": float(np.median(j)),
                     "frac_below_0.5px": float(np.mean(e < 0.5)),
                     "relearned": float(np.mean(["camera-moved" in t[mode]["events"] for t in trials]))}
    return out


def table(summary) -> str:
    """The re-learning curve of a summary (``summarise``) as a plain-text table."""
    new = summary["curve"][0]["new_part_frac_within_1.5"] is not None
    lines = [f"scenario {summary['scenario']}: {summary['trials']} trials, noise floor "
             f"{summary['floor_px_median']:.3f} px (median)",
             "new samples | error px (median) | error / floor (median) | trials <= 1.5 floor"
             + (" | new part / floor (median) | trials <= 1.5 (new part)" if new else "")]
    fmt = lambda x, f: "-" if x is None else format(x, f)  # noqa: E731
    for r in summary["curve"]:
        line = (f"{r['new_samples']:11d} | {fmt(r['error_px_median'], '17.3f')} | {fmt(r['ratio_median'], '22.2f')} | "
                f"{100 * r['frac_within_1.5']:18.0f}%")
        if new:
            line += f" | {fmt(r['new_part_ratio_median'], '26.2f')} | {100 * r['new_part_frac_within_1.5']:23.0f}%"
        lines.append(line)
    lines.append(f"detected {100 * summary['detected']:.0f}% "
                 f"(within 3 samples {100 * summary['detected_within_3']:.0f}%), "
                 f"median delay {summary['detection_delay_median']} samples to the first alarm, "
                 f"{summary['event_delay_median']} to the re-learned model; attribution correct "
                 f"{100 * summary['attribution_correct']:.0f}%; {summary['extra_events']} further events")
    return "\n".join(lines)


def plot(summaries: list, path: str) -> None:
    """The re-learning curves (held-out error / noise floor against new samples), one panel per kind of change."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    panels = {"a": [s for s in summaries if s["scenario"] in ("camera-moved", "camera-added")],
              "b": [s for s in summaries if s["scenario"] == "new-marker"],
              "c": [s for s in summaries if s["scenario"] == "links-changed"]}
    panels = {k: v for k, v in panels.items() if v}
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.6), squeeze=False)
    for ax, (key, ss) in zip(axes[0], panels.items()):
        for s in ss:
            k = [r["new_samples"] for r in s["curve"]]
            nan = lambda v: np.nan if v is None else v  # noqa: E731
            if s["scenario"] in ("camera-added", "new-marker"):
                line, = ax.plot(k, [nan(r["new_part_ratio_median"]) for r in s["curve"]], marker="o", ms=3,
                                label=s["scenario"] + " (new part)")
                ax.plot(k, [nan(r["ratio_median"]) for r in s["curve"]], ls="--", color=line.get_color(), lw=1,
                        label=s["scenario"] + " (all)")
            else:
                ax.plot(k, [nan(r["ratio_median"]) for r in s["curve"]], marker="o", ms=3, label=s["scenario"])
        ax.axhline(1.0, color="k", lw=0.8, ls=":")
        ax.axhline(1.5, color="r", lw=0.8, ls="--", label="1.5 x noise floor")
        top = max((np.nanmax(ln.get_ydata()) for ln in ax.get_lines() if np.isfinite(ln.get_ydata()).any()), default=2)
        if top > 3:  # large initial errors: log scale, labelled as plain numbers
            ax.set_yscale("log")
            ax.yaxis.set_major_locator(matplotlib.ticker.FixedLocator([1, 1.5, 2, 3, 5, 10, 20, 50, 100]))
            ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
            ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("new samples")
        ax.set_ylabel("held-out error / noise floor (median)")
        ax.set_title(f"({key})")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def online_eval(scen: list, a: EvalConfig) -> dict:
    """Run ``a.trials`` trials of every scenario in ``scen`` -> {"summaries": [...], "trials": {scenario: [...]}}.

    Trial i of a scenario uses cell ``a.seed + i % cells`` (its model learned once, from ``a.train`` samples)
    and the trial seed ``1000 (a.seed + 1) + 17 i + 3``."""
    if a.trials < 1:
        raise DVSError(f"--trials must be >= 1, found {a.trials}")
    if a.samples is not None and a.samples < 1:
        raise DVSError(f"--samples must be >= 1, found {a.samples}")
    if a.train < 10:
        raise DVSError(f"--train must be >= 10, found {a.train}")
    for d in (a.out, a.cache):
        if d:
            os.makedirs(d, exist_ok=True)
    ncells = a.cells or min(a.trials, 5)
    models, cells, trains = {}, {}, {}
    summaries, all_trials = [], {}
    for s in scen:
        trials = []
        for i in range(a.trials):
            ci = a.seed + (i % ncells)
            if ci not in models:
                cells[ci] = make_synthetic_cell(a.robot, a.cameras, ci)
                trains[ci] = cells[ci].dataset(a.train, ci, a.noise)
                t0 = time.perf_counter()
                models[ci] = _learned(cells[ci], ci, a, a.cache)
                log.info(f"cell {ci}: model learned from {a.train} samples ({time.perf_counter() - t0:.1f} s)")
            ts = 1000 * (a.seed + 1) + 17 * i + 3
            if s == "servo-bump":
                tr = servo_bump_trial(models[ci], cells[ci], ts, a)
                log.info(f"servo-bump trial {i}: final true error " + ", ".join(
                    f"{mode} {tr[mode]['final_true_error_px']:.3f} px" for mode in ("no_bump", "fixed", "online")))
                trials.append(tr)
                continue
            tr = run_trial(s, models[ci], cells[ci], trains[ci], ts, a)
            fe = tr["first_event"]
            log.info(f"{s} trial {i}: first event {fe['kind'] if fe else None} {fe['cameras'] if fe else ''} at "
                     f"{tr['event_delay']} (alarm {tr['detection_delay']}), correct {tr['correct']}, "
                     f"{len(tr['alarms'])} alarms, {len(tr['events'])} events")
            trials.append(tr)
        summaries.append(summarise_servo(trials) if s == "servo-bump" else summarise(trials))
        all_trials[s] = trials
    return {"summaries": summaries, "trials": all_trials}


def write_outputs(result: dict, out: str) -> None:
    """``online_eval.json`` (summaries and trials), ``online_<scenario>.csv`` per re-learning curve and
    ``online_eval.png`` (the curves) in the folder ``out``."""
    summaries = result["summaries"]
    curves = [x for x in summaries if x["scenario"] not in ("unchanged", "servo-bump")]
    with open(os.path.join(out, "online_eval.json"), "w") as f:
        json.dump({"summaries": summaries, "trials": result["trials"]}, f, default=float)
    for x in curves:
        with open(os.path.join(out, f"online_{x['scenario']}.csv"), "w") as f:
            f.write("new_samples,error_px_median,ratio_median,ratio_mean,frac_within_1.5,new_part_ratio_median\n")
            for r in x["curve"]:
                f.write(",".join("" if r[k] is None else str(r[k]) for k in
                                 ("new_samples", "error_px_median", "ratio_median", "ratio_mean", "frac_within_1.5",
                                  "new_part_ratio_median")) + "\n")
    if curves:
        plot(curves, os.path.join(out, "online_eval.png"))
