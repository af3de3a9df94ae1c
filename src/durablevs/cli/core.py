"""dvs synth | learn | predict | eval."""

from __future__ import annotations

import logging
import sys
from typing import Any

from durablevs.cli.common import check_out_dir
from durablevs.core.errors import DVSError

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("synth", help="synthetic cell data from the zoo generator (sim/zoo.py; no rendering)")
    p.add_argument(
        "--robot",
        default="ur5",
        help="ur5, xarm6, iiwa7 (alias 7dof), random3..random7, planar, scara (RRPR), gantry (PPP + 1-3 R)",
    )
    p.add_argument("--cameras", type=int, default=None, help="1-4 (default 2; --rig fixed only)")
    p.add_argument("--rig", default="fixed", choices=["fixed", "hand", "mixed"],
                   help="fixed: cameras in the world, markers on the flange (sim/zoo.py); hand: one wrist camera "
                   "and a marker board on the table; mixed: the wrist camera, flange markers and one fixed camera "
                   "(sim/zoo_hand.py)")
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--seed", type=int, default=0, help="the cell (cameras, intrinsics) and, by default, the samples")
    p.add_argument("--sample-seed", type=int, default=None, help="another sample set from the same cell")
    p.add_argument("--noise", type=float, default=0.4, help="pixel noise sigma")
    p.add_argument("--markers", type=int, default=None,
                   help="1-6 square markers (4 corners each; default 3); --rig hand/mixed: 2-8 board markers "
                   "(default 4-8 at random)")
    p.add_argument("--layout", default="fanned", choices=["fanned", "cube"], help="the marker mount")
    p.add_argument("--out", required=True)
    p.add_argument("--test-out", help="also write held-out samples of the same cell here")
    p.add_argument("--test-samples", type=int, default=100)
    p.add_argument("--true-model-out", help="also write the true model (a durablevs model file)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("learn", help="learn a model from joints + pixels")
    p.add_argument("train")
    p.add_argument("--out", required=True)
    p.add_argument("--method", default="dvs", help="dvs | nofull | onlyfull | lbfgs (and nn1..nn4 where installed)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--robust", default="huber", choices=["l2", "huber", "cauchy"])
    p.add_argument("--robust-scale", type=float, default=3.0, help="pixels")
    p.add_argument(
        "--marker-prior",
        type=float,
        default=400.0,
        help="weight of the prior that each 4 features are a square marker's corners (0: off)",
    )
    p.add_argument(
        "--intrinsics-prior",
        type=float,
        nargs=2,
        default=[0.03, 0.02],
        metavar=("FOCAL", "CENTRE"),
        help="relative sigmas of the prior on the nominal focal lengths / principal point (0 0: off)",
    )
    p.add_argument("--camera-info", metavar="YAML[,YAML]",
                   help="one ROS camera_info per camera (comma-separated, the dataset's camera order), e.g. from a "
                   "checkerboard calibration: its intrinsics and distortion become the prior centre (replacing the "
                   "dataset's nominal ones) with the sigmas of --camera-info-sigma; learning from joints")
    p.add_argument("--camera-info-sigma", type=float, nargs=2, default=None, metavar=("FOCAL", "CENTRE"),
                   help="with --camera-info: relative sigmas of the focal lengths / principal point (relative to "
                   "the image size) around the camera_info's (default 0.003 0.003); replaces --intrinsics-prior")
    p.add_argument("--joints-out", help="write the joints used/inferred for the training samples")
    p.add_argument("--outliers-out", metavar="F.npz",
                   help="write the (T, c, m) mask of observations judged wrong detections (key 'outliers')")
    p.add_argument("--keep-outliers", action="store_true",
                   help="fit every observation: no per-observation / per-marker outlier tests and exclusion")
    p.add_argument(
        "--joint-types",
        metavar="TYPES",
        help="one letter per joint, R revolute / P prismatic (metres), e.g. RRPR; overrides the dataset's "
        "joint_types (default: the dataset's key, else detected from the data)",
    )
    p.add_argument(
        "--noise-px",
        type=float,
        default=None,
        metavar="PX",
        help="per-coordinate pixel noise of the marker detector that the goodness-of-fit verdict judges the fit "
        "against (default 1.0: ArUco corners are good to 0.1-1 px); the fit explains the data when its robust "
        "residual scale is <= 2x this and <= 10%% of the observations are off by > 5x this",
    )
    p.add_argument(
        "--distortion",
        choices=["auto", "none", "radial", "plumb_bob", "rational"],
        default="auto",
        help="each camera's lens model: auto (default) chooses per camera by BIC between none, radial (k1, k2), "
        "plumb_bob (k1, k2, p1, p2, k3) and rational (8 coefficients); the dataset's 'distortion' is the prior "
        "centre; the choice is in the model's meta.distortion",
    )
    p.add_argument(
        "--allow-poor-fit",
        action="store_true",
        help="write the model even when it does not explain the data (the exit status is still 3)",
    )
    p.add_argument(
        "--action-noise",
        type=float,
        default=None,
        metavar="RAD",
        help="learning from actions: the controller's execution error per joint and action (default 0.002)",
    )
    p.add_argument(
        "--structure",
        choices=["auto", "snap", "free"],
        default="auto",
        help="snap: hold the DH twists at multiples of 90 deg and small link lengths at 0 where a "
        "likelihood-ratio test accepts it; free: never; auto (default): snap when learning from "
        "actions, free with joints",
    )
    p.add_argument("--json", action="store_true")
    p.add_argument("--report", action="store_true",
                   help="print the predicted accuracy (held-out error, weakly determined parameters) on stderr")
    p.set_defaults(func=cmd_learn)

    p = sub.add_parser("predict", help="predicted pixels at the joints of DATA")
    p.add_argument("model")
    p.add_argument("data")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("eval", help="pixel error of a model on a dataset")
    p.add_argument("model")
    p.add_argument("data")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_eval)


def cmd_synth(a) -> int:
    from durablevs.cli.common import emit_json
    from durablevs.io.model_file import save_model
    from durablevs.sim.zoo import make_zoo_cell

    for flag, v in (("--samples", a.samples), ("--markers", a.markers), ("--test-samples", a.test_samples)):
        if v is not None and v < 1:
            raise DVSError(f"{flag} must be >= 1, found {v}")
    if a.noise < 0:
        raise DVSError(f"--noise must be >= 0, found {a.noise}")
    for flag, path in (("--out", a.out), ("--test-out", a.test_out), ("--true-model-out", a.true_model_out)):
        if path:
            check_out_dir(path, flag)
    cell: Any
    if a.rig == "fixed":
        cell = make_zoo_cell(a.robot, 2 if a.cameras is None else a.cameras, a.seed,
                             markers=3 if a.markers is None else a.markers, layout=a.layout)
        true_model = zoo_true_model(cell) if a.true_model_out else None  # before writing anything: it may refuse
    else:
        from durablevs.sim.zoo_hand import make_hand_cell

        if a.cameras is not None:
            raise DVSError(f"--cameras applies to --rig fixed only (--rig {a.rig} has its own cameras)")
        cell = make_hand_cell(a.robot, a.seed, a.rig, markers=a.markers, layout=a.layout)
        true_model = hand_true_model(cell) if a.true_model_out else None
    s = a.seed if a.sample_seed is None else a.sample_seed
    ds = cell.dataset(a.samples, s, a.noise)
    ds.save(a.out)
    info = {
        "out": a.out,
        "robot": cell.name,
        "n": cell.n,
        "m": cell.m,
        "c": cell.c,
        "rig": a.rig,
        "joint_types": cell.joint_types,
        "samples": a.samples,
        "observed_fraction": float(ds.observed.mean()),
    }
    if a.test_out:
        te = cell.dataset(a.test_samples, 1_000_003 + s, a.noise)
        te.save(a.test_out)
        info["test_out"] = a.test_out
    if true_model is not None:
        save_model(true_model, a.true_model_out)
        info["true_model_out"] = a.true_model_out
    if a.json:
        emit_json(info)
    else:
        print(
            f"wrote {a.out}: {cell.name}, n={cell.n} joints ({cell.joint_types}), m={cell.m} features, "
            f"c={cell.c} cameras, {a.samples} samples, {100 * info['observed_fraction']:.0f}% of features observed"
        )
    return 0


def zoo_true_model(cell):
    """The zoo cell's true parameters as a durablevs model (the same standard DH rows and joint types, flange =
    end effector)."""
    from durablevs.core.model import DVSModel

    return DVSModel.from_arrays(cell.T_world_base, cell.arm.dh, cell.p_flange, cell.K_true, cell.T_cam_world,
                                joint_types=cell.joint_types, dist=cell.distortion if cell.distortion.any() else None,
                                gauge="true", image_size=cell.image_size, meta={"source": f"zoo {cell.name}"})


def hand_true_model(cell):
    """A zoo_hand cell's true parameters as a durablevs model (the mount convention; flange = end effector)."""
    from durablevs.core.model import DVSModel

    A = cell.true_arrays()
    return DVSModel.from_arrays(A["T_world_base"], A["dh"], A["p_ee"], A["K"], A["T_cam_world"],
                                joint_types=A["joint_types"], camera_mount=A["camera_mount"],
                                feature_mount=A["feature_mount"], gauge="true", image_size=cell.image_size,
                                meta={"source": f"zoo_hand {cell.rig} {cell.name}"})


def camera_info_prior(a, ds):
    """``dvs learn --camera-info``: None without it, else ((focal, centre) sigmas, the dataset with the files'
    intrinsics and distortion as its nominal ones: the prior centre, the files)."""
    from durablevs.io.camera_info import CAMERA_INFO_SIGMA, read_camera_info, with_camera_info

    if a.camera_info is None:
        if a.camera_info_sigma is not None:
            raise DVSError("--camera-info-sigma needs --camera-info")
        return None
    sigma = CAMERA_INFO_SIGMA if a.camera_info_sigma is None else tuple(a.camera_info_sigma)
    if not all(s > 0 for s in sigma):
        raise DVSError(f"--camera-info-sigma must be two relative sigmas > 0 (e.g. 0.003 0.003), found "
                       f"{' '.join(f'{s:g}' for s in sigma)}")
    if ds.joints is None:
        raise DVSError(f"--camera-info applies to learning from joints; {a.train} has no 'joints'")
    paths = a.camera_info.split(",")
    if not all(p.strip() for p in paths):
        raise DVSError(f"--camera-info: an empty file name in {a.camera_info!r}; expected YAML[,YAML], one per camera")
    return sigma, with_camera_info(ds, [read_camera_info(p) for p in paths], paths), paths


def cmd_learn(a) -> int:
    import numpy as np

    from durablevs.cli.common import emit_json
    from durablevs.io.dataset import load_dataset, save_npz
    from durablevs.io.model_file import save_model
    from durablevs.learning.accuracy import prediction_of, stored_prediction
    from durablevs.learning.learn import learn

    check_out_dir(a.out)
    if a.joints_out:
        check_out_dir(a.joints_out, "--joints-out")
    if a.outliers_out:
        check_out_dir(a.outliers_out, "--outliers-out")
    if a.noise_px is not None and not a.noise_px > 0:
        raise DVSError(f"--noise-px must be > 0 pixels, found {a.noise_px}")
    ds = load_dataset(a.train)
    k_sigma = camera_info_prior(a, ds)
    if k_sigma is not None:
        ds = k_sigma[1]
    if a.joint_types is not None:
        from durablevs.core.joint_types import parse_joint_types

        ds.joint_types = parse_joint_types(a.joint_types, ds.n, "--joint-types")
    rc = 0
    method = a.method.lower()
    if method.startswith("nn"):
        from durablevs.baselines.nn import learn_nn

        if k_sigma is not None:
            raise DVSError(f"--camera-info applies to the structured learner; --method {a.method} has no intrinsics")

        model, info = learn_nn(ds, method, seed=a.seed)
        save_model(model, a.out)
        out = {"out": a.out, "method": method, **info}
    else:
        kw = {} if a.structure == "auto" else {"snap_structure": a.structure == "snap"}
        if ds.joints is not None and a.action_noise is not None:
            raise DVSError(f"--action-noise applies to learning from actions; {a.train} has 'joints'")
        # the priors, for learning from joints and from actions alike (camera_info: joints only, checked above)
        kw["marker_prior"] = a.marker_prior or None
        kw["intrinsics_prior"] = (k_sigma[0] if k_sigma is not None else tuple(a.intrinsics_prior)
                                  if a.intrinsics_prior[0] > 0 else None)
        if ds.joints is not None:
            kw["distortion"] = a.distortion
        else:
            if a.distortion not in ("auto", "none"):
                raise DVSError(f"--distortion {a.distortion}: learning from actions ({a.train} has no 'joints') "
                               "fits the pinhole model only; give auto or none")
            if a.action_noise is not None:
                kw["action_noise"] = a.action_noise  # checked by learn_from_actions
        if a.noise_px is not None:
            kw["noise_px"] = a.noise_px
        if a.keep_outliers:
            kw["outliers"] = False
        res = learn(ds, method=method, seed=a.seed, robust=a.robust, robust_scale=a.robust_scale, **kw)
        if k_sigma is not None:
            res.model.meta["intrinsics_prior"] = {"source": "camera_info", "files": k_sigma[2],
                                                  "sigma_focal": k_sigma[0][0], "sigma_centre": k_sigma[0][1]}
        explains = res.fit is None or res.fit.explains
        written = explains or a.allow_poor_fit
        if written:
            save_model(res.model, a.out)
        if not explains:
            rc = 3
            assert res.fit is not None
            print(f"the learned model does not explain the data: {res.fit.reason}; "
                  + (f"model written to {a.out} anyway (--allow-poor-fit)" if written
                     else "no model written (--allow-poor-fit writes it)"), file=sys.stderr)
        joints = getattr(res, "joints", None)
        if a.joints_out and written:
            save_npz(a.joints_out, joints=ds.joints if joints is None else joints)
        mask = getattr(res, "outliers", None)
        if mask is None:
            mask = np.zeros(ds.observed.shape, bool)
        if a.outliers_out:
            save_npz(a.outliers_out, outliers=mask)
        out = {
            "out": a.out,
            "method": method,
            "seconds": res.seconds,
            "train_error": res.train_error,
            "noise_sigma_px": res.model.meta.get("noise_sigma_px"),
            "stages": res.stages,
            "n": res.model.n,
            "m": res.model.m,
            "c": res.model.c,
            "joint_types": res.model.kinematics.types,
            "joint_types_source": res.model.meta.get("joint_types_source"),
            "distortion": (res.model.meta.get("distortion") or {}).get("models"),
            "intrinsics_prior": res.model.meta.get("intrinsics_prior"),
            "explains": explains,
            "model_written": written,
            "fit": None if res.fit is None else res.fit.to_dict(),
            "start": res.model.meta.get("start"),
            "predicted": stored_prediction(res.model),
            "outliers": {"excluded": int(mask.sum()), "per_camera": [int(x) for x in mask.sum((0, 2))],
                         **{k: v for k, v in res.model.meta.get("outliers", {}).items() if k != "per_camera"}},
        }
        if a.report and out["predicted"] is not None:
            print(prediction_of(res.model).report(), file=sys.stderr)
    if a.json:
        emit_json(out)
    elif out.get("model_written", True):
        te = out.get("train_error", {})
        print(
            f"wrote {a.out}: final residual (train) mean {te.get('mean', float('nan')):.3f} px, "
            f"median {te.get('median', float('nan')):.3f} px, p95 {te.get('p95', float('nan')):.3f} px"
            + (f"; joint types {out['joint_types']} ({out['joint_types_source']})" if "joint_types" in out else "")
            + (f"; {out['outliers']['excluded']} observations excluded as wrong detections (per camera "
               f"{out['outliers']['per_camera']})" if out.get("outliers", {}).get("excluded") else "")
        )
    return rc


def _check_model_data(model, ds, path):
    if ds.joints is None:
        raise DVSError(f"{path}: missing key 'joints' (T, {model.n})")
    if ds.joints.shape[1] != model.n:
        raise DVSError(f"{path}: key 'joints' must have shape (T, {model.n}) for this model, found {ds.joints.shape}")
    if ds.pixels is not None and ds.pixels.shape[1:3] != (model.c, model.m):
        raise DVSError(
            f"{path}: key 'pixels' must have shape (T, {model.c}, {model.m}, 2) for this model, found {ds.pixels.shape}"
        )


def cmd_predict(a) -> int:
    from durablevs.io.dataset import load_dataset, save_npz
    from durablevs.io.model_file import load_model

    check_out_dir(a.out)
    model = load_model(a.model)
    ds = load_dataset(a.data, require_pixels=False)
    _check_model_data(model, ds, a.data)
    pred = model.predict_np(ds.joints)
    save_npz(a.out, pixels=pred, joints=ds.joints)
    print(f"wrote {a.out}: pixels {pred.shape}")
    return 0


def cmd_eval(a) -> int:
    from durablevs.cli.common import emit_json
    from durablevs.core.metrics import error_stats
    from durablevs.io.dataset import load_dataset
    from durablevs.io.model_file import load_model

    model = load_model(a.model)
    ds = load_dataset(a.data)
    _check_model_data(model, ds, a.data)
    st = error_stats(model.predict_np(ds.joints), ds.pixels)
    if a.json:
        emit_json(st)
    else:
        print(
            f"pixel error over {st['count']} observed features: mean {st['mean']:.3f}, median {st['median']:.3f}, "
            f"p95 {st['p95']:.3f} px"
            + (f" ({st['behind_camera']} predicted behind a camera)" if st["behind_camera"] else "")
        )
    return 0
