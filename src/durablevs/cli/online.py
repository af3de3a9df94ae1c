"""dvs update | online-eval: online recalibration of a learned model (see durablevs.online.learner)."""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.cli.common import check_out_dir

SCENARIOS = ("camera-moved", "camera-added", "new-marker", "links-changed", "unchanged", "servo-bump")
EXPECTED = {"camera-moved": "camera", "camera-added": "camera", "new-marker": "features", "links-changed": "kinematics"}


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def register(sub) -> None:
    p = sub.add_parser("update", help="online: detect a change in NEW samples, say which module, re-learn it")
    p.add_argument("model")
    p.add_argument("new")
    p.add_argument("--out", required=True)
    p.add_argument("--alpha", type=float, default=1e-3, help="false-alarm rate per sample of the residual test")
    p.add_argument("--sigma", type=float, default=None, help="pixel noise sigma (default: the model's learned one)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_update)

    p = sub.add_parser("online-eval", help="re-learning curves after a change of a synthetic cell")
    p.add_argument("--scenario", required=True, help=f"{' | '.join(SCENARIOS)} | all (the first four)")
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--cells", type=int, default=None, help="distinct cells (learned models), default min(trials, 5)")
    p.add_argument("--samples", type=int, default=None, help="new samples per trial (default 30; unchanged: 1000)")
    p.add_argument("--train", type=int, default=50, help="samples the model is learned from")
    p.add_argument("--test-samples", type=int, default=100, help="held-out samples in the changed cell")
    p.add_argument("--robot", default="ur5")
    p.add_argument("--cameras", type=int, default=2)
    p.add_argument("--noise", type=float, default=0.4)
    p.add_argument("--move-deg", type=float, default=3.0, help="camera-moved: rotation, degrees")
    p.add_argument("--move-cm", type=float, default=5.0, help="camera-moved: translation, cm")
    p.add_argument("--link-sigma-cm", type=float, default=1.0, help="links-changed: sigma of each link-length change")
    p.add_argument("--alpha", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache", help="folder for the learned models (reused across runs)")
    p.add_argument("--out", help="folder for the table (.csv / .json) and the figure (.png)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_online_eval)


# ---------------------------------------------------------------------------------------------------
# dvs update


def cmd_update(a) -> int:
    from durablevs.cli.common import emit_json
    from durablevs.io.dataset import load_dataset
    from durablevs.learning.learn import error_stats
    from durablevs.online.learner import OnlineLearner
    from durablevs.io.model_file import load_model, save_model

    check_out_dir(a.out)
    model = load_model(a.model)
    ds = load_dataset(a.new)
    if ds.joints is None:
        raise DVSError(f"{a.new}: missing key 'joints' (T, {getattr(model, 'n', 'n')})")
    if not hasattr(model, "params"):
        raise DVSError(f"{a.model}: online updates need a structured durablevs model, not kind {model.meta.get('kind')!r}")
    if ds.joints.shape[1] != model.n:
        raise DVSError(f"{a.new}: key 'joints' must have shape (T, {model.n}) for this model, found {ds.joints.shape}")
    if ds.c < model.c or ds.m < model.m:
        raise DVSError(f"{a.new}: key 'pixels' must have at least the model's {model.c} cameras and {model.m} features "
                       f"(T, >= {model.c}, >= {model.m}, 2), found {ds.pixels.shape}")
    learner = OnlineLearner(model, alpha=a.alpha, sigma_px=a.sigma, nominal_intrinsics=ds.intrinsics,
                            image_size=ds.image_size, log=_progress)
    for t in range(ds.T):
        learner.observe(ds.joints[t], ds.pixels[t])
    learner.finalize()
    new = learner.model
    q = ds.joints
    before = error_stats(model.predict_np(q), ds.pixels[:, :model.c, :model.m])
    after_common = error_stats(new.predict_np(q)[:, :model.c, :model.m], ds.pixels[:, :model.c, :model.m])
    after = error_stats(new.predict_np(q), ds.pixels[:, :new.c, :new.m])
    changes = [e for e in learner.events]
    since = None
    if changes:  # the samples from the first alarm of the first change on (the earlier ones saw the old cell)
        t0 = max(0, min(e.detected_at for e in changes))
        since = error_stats(new.predict_np(q[t0:]), ds.pixels[t0:, :new.c, :new.m])
        since["from_sample"] = int(t0)
    out = {"out": a.out, "changed": bool(changes), "samples": int(ds.T), "residual_after_since_change": since,
           "events": [e.to_dict() for e in changes],
           "modules": sorted({e.module for e in changes if e.module}),
           "residual_before": before, "residual_after": after, "residual_after_common": after_common,
           "alarms": len(learner.alarms), "c": new.c, "m": new.m, "sigma_px": learner.sigma}
    save_model(new, a.out)
    if a.json:
        emit_json(out)
    else:
        if not changes:
            print(f"no change detected in {ds.T} samples ({len(learner.alarms)} alarms dismissed); "
                  f"residual {before['mean']:.3f} px; wrote {a.out} (unchanged)")
        for e in changes:
            what = e.kind + (f" camera {e.cameras}" if e.cameras else "") + (f" features {e.features[0]}..{e.features[-1]}"
                                                                          if e.features else "")
            when = "" if e.kind in ("camera-added", "features-added") else f" (first alarm at sample {e.detected_at})"
            print(f"sample {e.t}: {what}{when}, re-learned from {e.samples_used} samples: "
                  f"RMS residual {e.residual_before_px:.3f} -> {e.residual_after_px:.3f} px")
        if changes:
            print(f"mean residual over {ds.T} samples: {before['mean']:.3f} px before (model's cameras and features), "
                  f"{after['mean']:.3f} px after (all {new.c} cameras, {new.m} features), {since['mean']:.3f} px after "
                  f"over the samples from {since['from_sample']} on; wrote {a.out}")
    return 0


# ---------------------------------------------------------------------------------------------------
# scenarios on synthetic cells


def change_cell(cell, scenario: str, rng, move_deg=3.0, move_cm=5.0, link_sigma_cm=1.0):
    """The changed cell and a description of the truth: (cell', truth dict)."""
    from durablevs.core.geometry import matrix_from_rotvec, np_inv, np_T
    from durablevs.sim.synthetic import make_cell, marker_layout

    if scenario == "unchanged":
        return cell, {"module": None}
    if scenario == "camera-moved":
        k = int(rng.integers(cell.c))
        ax = rng.normal(size=3)
        ax /= np.linalg.norm(ax)
        dt = rng.normal(size=3)
        dt *= move_cm / 100.0 / np.linalg.norm(dt)
        T_world_cam = np_inv(cell.T_cam_world[k])
        R = matrix_from_rotvec(ax * np.radians(move_deg)) @ T_world_cam[:3, :3]  # turned about its own centre
        Tc = cell.T_cam_world.copy()
        Tc[k] = np_inv(np_T(R, T_world_cam[:3, 3] + dt))
        return dataclasses.replace(cell, T_cam_world=Tc), {"module": "camera", "cameras": [k]}
    if scenario == "camera-added":
        other = make_cell(cell.robot.name, 3, int(rng.integers(1 << 30)))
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
    from durablevs.learning.learn import error_stats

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
    from durablevs.learning.learn import learn
    from durablevs.io.model_file import load_model, save_model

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


def run_trial(scenario, model, cell, train, trial_seed, a, log=None) -> dict:
    """One trial: change the cell, stream new samples one at a time, held-out error after each."""
    from durablevs.learning.learn import error_stats
    from durablevs.online.learner import OnlineLearner

    rng = np.random.default_rng(trial_seed)
    changed, truth = change_cell(cell, scenario, rng, a.move_deg, a.move_cm, a.link_sigma_cm)
    S = a.samples if a.samples is not None else (1000 if scenario == "unchanged" else 30)
    stream = changed.dataset(S, trial_seed + 7, a.noise)
    test = changed.dataset(a.test_samples, trial_seed + 13, a.noise)
    true = changed.true_model()
    floor = error_stats(true.predict_np(test.joints), test.pixels)["mean"]
    _, floor_new = _errors(true, test, cell.c, cell.m)
    learner = OnlineLearner(model, alpha=a.alpha, nominal_intrinsics=stream.intrinsics, image_size=stream.image_size,
                            history=train, log=log)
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
    return {"scenario": scenario, "seed": trial_seed, "truth": truth, "samples": S, "floor": floor, "floor_new": floor_new,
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
            self.rc.cell, self.rc._model = self.changed, self.changed.true_model()

    def observe(self):
        return self.rc.observe()

    def true_pixels(self):
        return self.rc.true_pixels()


def servo_bump_trial(model, cell, trial_seed, a, bump_at: int = 1) -> dict:
    """Servo to a target (the features' pixels at random joints, in every camera) while one camera is bumped
    after ``bump_at`` commands; with the learned model alone (``fixed``), with an OnlineLearner in the loop
    (``online``), and without a bump (``no_bump``). The result is measured where the target still means the
    same pose: the final true pixel error in the cameras that stayed put, and the joint error to the target."""
    from durablevs.control import servo as sv
    from durablevs.online.learner import OnlineController, OnlineLearner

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
    cfg = sv.ServoConfig(tol_px=0.05, max_steps=40)
    lim = cell.robot.limits
    out = {"seed": trial_seed, "camera": k}
    for mode in ("no_bump", "fixed", "online"):
        rc = sv.SyntheticRobotCell(cell, noise=a.noise, seed=trial_seed)
        bc = BumpedCell(rc, cell if mode == "no_bump" else changed, bump_at)
        if mode == "online":
            learner = OnlineLearner(model)
            ctrl = OnlineController(learner, lambda m: sv.DVSInference(m, limits=lim))
        else:
            ctrl = sv.DVSInference(model, limits=lim)
        r = sv.servo(bc, target, ctrl, cfg, truth=bc.true_pixels, truth_target=judge)
        out[mode] = {"final_true_error_px": r.final_true_error, "steps": r.steps, "reason": r.reason,
                     "joint_error_rad": float(np.abs(r.joints[-1] - q_t).max()),
                     "events": [e.kind for e in getattr(ctrl, "events", [])]}
    return out


def summarise(trials: list) -> dict:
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
    out["detection_delay_median"] = float(np.median([x for x in d if x is not None])) if any(x is not None for x in d) else None
    out["event_delay_median"] = float(np.median([x for x in ev if x is not None])) if any(x is not None for x in ev) else None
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
    out = {"scenario": "servo-bump", "trials": len(trials)}
    for mode in ("no_bump", "fixed", "online"):
        e = np.array([t[mode]["final_true_error_px"] for t in trials], float)
        j = np.array([t[mode]["joint_error_rad"] for t in trials], float)
        out[mode] = {"median_px": float(np.median(e)), "p90_px": float(np.percentile(e, 90)),
                     "joint_error_median_rad": float(np.median(j)),
                     "frac_below_0.5px": float(np.mean(e < 0.5)),
                     "relearned": float(np.mean(["camera-moved" in t[mode]["events"] for t in trials]))}
    return out


def _table(summary) -> str:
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
    lines.append(f"detected {100 * summary['detected']:.0f}% (within 3 samples {100 * summary['detected_within_3']:.0f}%), "
                 f"median delay {summary['detection_delay_median']} samples to the first alarm, "
                 f"{summary['event_delay_median']} to the re-learned model; attribution correct "
                 f"{100 * summary['attribution_correct']:.0f}%; {summary['extra_events']} further events")
    return "\n".join(lines)


def plot(summaries: list, path: str) -> None:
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


def cmd_online_eval(a) -> int:
    import torch

    from durablevs.cli.common import emit_json
    from durablevs.sim.synthetic import make_cell

    torch.set_num_threads(int(os.environ.get("DVS_THREADS", "1")))
    scen = [s.strip() for s in a.scenario.split(",")]
    if scen == ["all"]:
        scen = list(SCENARIOS[:4])
    for s in scen:
        if s not in SCENARIOS:
            raise DVSError(f"unknown scenario {s!r}; expected one of {', '.join(SCENARIOS)} or all")
    if a.trials < 1:
        raise DVSError(f"--trials must be >= 1, found {a.trials}")
    if a.samples is not None and a.samples < 1:
        raise DVSError(f"--samples must be >= 1, found {a.samples}")
    if a.train < 10:
        raise DVSError(f"--train must be >= 10, found {a.train}")
    for flag in ("out", "cache"):
        d = getattr(a, flag)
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
                cells[ci] = make_cell(a.robot, a.cameras, ci)
                trains[ci] = cells[ci].dataset(a.train, ci, a.noise)
                t0 = time.perf_counter()
                models[ci] = _learned(cells[ci], ci, a, a.cache)
                _progress(f"cell {ci}: model learned from {a.train} samples ({time.perf_counter() - t0:.1f} s)")
            ts = 1000 * (a.seed + 1) + 17 * i + 3
            if s == "servo-bump":
                tr = servo_bump_trial(models[ci], cells[ci], ts, a)
                _progress(f"servo-bump trial {i}: final true error " + ", ".join(
                    f"{mode} {tr[mode]['final_true_error_px']:.3f} px" for mode in ("no_bump", "fixed", "online")))
                trials.append(tr)
                continue
            tr = run_trial(s, models[ci], cells[ci], trains[ci], ts, a)
            fe = tr["first_event"]
            _progress(f"{s} trial {i}: first event {fe['kind'] if fe else None} {fe['cameras'] if fe else ''} at "
                      f"{tr['event_delay']} (alarm {tr['detection_delay']}), correct {tr['correct']}, "
                      f"{len(tr['alarms'])} alarms, {len(tr['events'])} events")
            trials.append(tr)
        summ = summarise_servo(trials) if s == "servo-bump" else summarise(trials)
        summaries.append(summ)
        all_trials[s] = trials
        if not a.json:
            if s == "servo-bump":
                print("servo-bump: a camera bumped by {:g} deg / {:g} cm after the first command; final true pixel "
                      "error to the target in the cameras that stayed put, over {} runs:".format(a.move_deg, a.move_cm,
                                                                                                len(trials)))
                for mode in ("no_bump", "fixed", "online"):
                    r = summ[mode]
                    print(f"  {mode:8s} median {r['median_px']:.3f} px, p90 {r['p90_px']:.3f} px, "
                          f"{100 * r['frac_below_0.5px']:.0f}% below 0.5 px, joint error median "
                          f"{r['joint_error_median_rad']:.4f} rad")
            elif s == "unchanged":
                print(f"scenario unchanged: {summ['samples']} samples in {len(trials)} trials: {summ['alarms']} alarms "
                      f"(residual test), {summ['changes']} changes declared")
            else:
                print(_table(summ))
    curves = [x for x in summaries if x["scenario"] not in ("unchanged", "servo-bump")]
    if a.out:
        import json

        with open(os.path.join(a.out, "online_eval.json"), "w") as f:
            json.dump({"summaries": summaries, "trials": all_trials}, f, default=float)
        for x in curves:
            with open(os.path.join(a.out, f"online_{x['scenario']}.csv"), "w") as f:
                f.write("new_samples,error_px_median,ratio_median,ratio_mean,frac_within_1.5,new_part_ratio_median\n")
                for r in x["curve"]:
                    f.write(",".join("" if r[k] is None else str(r[k]) for k in
                                     ("new_samples", "error_px_median", "ratio_median", "ratio_mean", "frac_within_1.5",
                                      "new_part_ratio_median")) + "\n")
        if curves:
            plot(curves, os.path.join(a.out, "online_eval.png"))
    if a.json:
        emit_json({"summaries": summaries})
    return 0
