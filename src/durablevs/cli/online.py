"""dvs update | online-eval | hand-online-eval: online recalibration of a learned model (see durablevs.online) and
its evaluation on synthetic cells (see durablevs.experiments.online_eval) and on eye-in-hand / mixed cells
(durablevs.experiments.hand_online_eval)."""

from __future__ import annotations

import logging
import os

from durablevs.cli.common import check_out_dir, emit_json, setup_progress
from durablevs.core.errors import DVSError
from durablevs.experiments.choices import SCENARIOS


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

    p = sub.add_parser("hand-online-eval", help="online: a moved wrist camera, world marker or fixed camera "
                                                "(eye-in-hand and mixed zoo cells)")
    p.add_argument("--robots", nargs="+", default=["ur5", "iiwa7", "random6"])
    p.add_argument("--cells", type=int, default=3, help="cells per robot")
    p.add_argument("--scenarios", nargs="+", default=None, help="default: all (see hand_online_eval.SCENARIOS)")
    p.add_argument("--samples", type=int, default=10, help="samples streamed after the change")
    p.add_argument("--unchanged-samples", type=int, default=200)
    p.add_argument("--noise", type=float, default=0.4)
    p.add_argument("--move-deg", type=float, default=3.0)
    p.add_argument("--move-mm", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", default="true", help="true (the cell's true model) | learned (learn on --train)")
    p.add_argument("--train", type=int, default=50, help="--start learned: training samples")
    p.add_argument("--out", help="JSON file of the result (e.g. docs/eye_in_hand_online.json)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_hand_online_eval)


# ---------------------------------------------------------------------------------------------------
# dvs update


def cmd_update(a) -> int:
    from durablevs.core.metrics import error_stats
    from durablevs.io.dataset import load_dataset
    from durablevs.io.model_file import load_model, save_model
    from durablevs.online import OnlineLearner

    setup_progress()
    check_out_dir(a.out)
    model = load_model(a.model)
    ds = load_dataset(a.new)
    if ds.joints is None:
        raise DVSError(f"{a.new}: missing key 'joints' (T, {getattr(model, 'n', 'n')})")
    if not hasattr(model, "params"):
        raise DVSError(f"{a.model}: online updates need a structured durablevs model, "
                       f"not kind {model.meta.get('kind')!r}")
    if ds.joints.shape[1] != model.n:
        raise DVSError(f"{a.new}: key 'joints' must have shape (T, {model.n}) for this model, found {ds.joints.shape}")
    if ds.c < model.c or ds.m < model.m:
        raise DVSError(f"{a.new}: key 'pixels' must have at least the model's {model.c} cameras and {model.m} features "
                       f"(T, >= {model.c}, >= {model.m}, 2), found {ds.pixels.shape}")
    check_mounts(model, ds, a.new)
    learner = OnlineLearner(model, alpha=a.alpha, sigma_px=a.sigma, nominal_intrinsics=ds.intrinsics,
                            image_size=ds.image_size)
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
            what = (e.kind + (f" camera {e.cameras}" if e.cameras else "")
                    + (f" features {e.features[0]}..{e.features[-1]}" if e.features else ""))
            when = "" if e.kind in ("camera-added", "features-added") else f" (first alarm at sample {e.detected_at})"
            unsure = "" if e.confident else (
                f"; NOT confident: predicted pixel std {e.pixel_std_px:.2g} px, more views needed"
                if e.pixel_std_px == e.pixel_std_px else "; not confident")
            print(f"sample {e.t}: {what}{when}, re-learned from {e.samples_used} samples: "
                  f"RMS residual {e.residual_before_px:.3f} -> {e.residual_after_px:.3f} px{unsure}")
        if changes:
            print(f"mean residual over {ds.T} samples: {before['mean']:.3f} px before (model's cameras and features), "
                  f"{after['mean']:.3f} px after (all {new.c} cameras, {new.m} features), {since['mean']:.3f} px after "
                  f"over the samples from {since['from_sample']} on; wrote {a.out}")
    return 0


def check_mounts(model, ds, path: str) -> None:
    """NEW's mounts (when the file gives them) must be the model's for the model's cameras and features; cameras
    and features the model does not have yet join fixed in the world / on the end effector (DVSError otherwise)."""
    from durablevs.core.mounts import camera_letters, feature_letters

    cm, fm = camera_letters(model.camera_mount, model.c), feature_letters(model.feature_mount, model.m)
    if ds.camera_mount is not None and (ds.camera_mounts[:model.c] != cm or set(ds.camera_mounts[model.c:]) - {"W"}):
        raise DVSError(f"{path}: key 'camera_mount' must start with the model's {cm!r} (added cameras: 'W'), "
                       f"found {ds.camera_mounts!r}")
    if ds.feature_mount is not None and (ds.feature_mounts[:model.m] != fm
                                         or set(ds.feature_mounts[model.m:]) - {"E"}):
        raise DVSError(f"{path}: key 'feature_mount' must start with the model's {fm!r} (added features: 'E'), "
                       f"found {ds.feature_mounts!r}")


# ---------------------------------------------------------------------------------------------------
# dvs online-eval


def cmd_online_eval(a) -> int:
    import torch

    from durablevs.experiments.online_eval import EvalConfig, online_eval, scenarios, table, write_outputs

    setup_progress()
    torch.set_num_threads(int(os.environ.get("DVS_THREADS", "1")))
    scen = scenarios(a.scenario)
    cfg = EvalConfig(trials=a.trials, cells=a.cells, samples=a.samples, train=a.train, test_samples=a.test_samples,
                     robot=a.robot, cameras=a.cameras, noise=a.noise, move_deg=a.move_deg, move_cm=a.move_cm,
                     link_sigma_cm=a.link_sigma_cm, alpha=a.alpha, seed=a.seed, cache=a.cache, out=a.out)
    # per-trial progress only: the learners' own per-sample lines stay quiet (as before the move to logging)
    quiet = logging.getLogger("durablevs.online")
    level = quiet.level
    quiet.setLevel(logging.WARNING)
    try:
        res = online_eval(scen, cfg)
    finally:
        quiet.setLevel(level)
    if not a.json:
        for s, summ in zip(scen, res["summaries"]):
            trials = res["trials"][s]
            if s == "servo-bump":
                print(f"servo-bump: a camera bumped by {a.move_deg:g} deg / {a.move_cm:g} cm after the first command; "
                      f"final true pixel error to the target in the cameras that stayed put, over {len(trials)} runs:")
                for mode in ("no_bump", "fixed", "online"):
                    r = summ[mode]
                    print(f"  {mode:8s} median {r['median_px']:.3f} px, p90 {r['p90_px']:.3f} px, "
                          f"{100 * r['frac_below_0.5px']:.0f}% below 0.5 px, joint error median "
                          f"{r['joint_error_median_rad']:.4f} rad")
            elif s == "unchanged":
                print(f"scenario unchanged: {summ['samples']} samples in {len(trials)} trials: {summ['alarms']} alarms "
                      f"(residual test), {summ['changes']} changes declared")
            else:
                print(table(summ))
    if a.out:
        write_outputs(res, a.out)
    if a.json:
        emit_json({"summaries": res["summaries"]})
    return 0


# ---------------------------------------------------------------------------------------------------
# dvs hand-online-eval


def cmd_hand_online_eval(a) -> int:
    import torch

    from durablevs.experiments.hand_online_eval import SCENARIOS as HAND_SCENARIOS
    from durablevs.experiments.hand_online_eval import HandOnlineConfig, hand_online_eval, section, write_json

    setup_progress()
    torch.set_num_threads(int(os.environ.get("DVS_THREADS", "1")))
    cfg = HandOnlineConfig(robots=tuple(a.robots), cells=a.cells,
                           scenarios=tuple(a.scenarios) if a.scenarios else HAND_SCENARIOS, samples=a.samples,
                           unchanged_samples=a.unchanged_samples, noise=a.noise, move_deg=a.move_deg,
                           move_mm=a.move_mm, seed=a.seed, start=a.start, train=a.train)
    if a.out:
        check_out_dir(a.out)
    quiet = logging.getLogger("durablevs.online")
    level = quiet.level
    quiet.setLevel(logging.WARNING)
    try:
        res = hand_online_eval(cfg)
    finally:
        quiet.setLevel(level)
    if a.out:
        res["out"] = a.out
        write_json(res, a.out)
    if a.json:
        emit_json({"summary": res["summary"], "out": a.out})
    else:
        print(section(res))
    return 0
