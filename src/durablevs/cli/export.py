"""``dvs export``: a learned model as a metric calibration a ROS user can load.

    dvs export MODEL.json --marker-size METRES --out DIR [--base-height M] [--flange-from URDF] [--json]

Writes, all or nothing, ``camera_<k>.yaml`` (ROS camera_info), ``extrinsics.yaml`` (each camera's optical frame
in the robot base frame), ``robot.urdf`` (the learned chain, a flange frame and one frame per marker corner),
``markers.yaml`` (the corners in the flange frame) and ``handeye_camera_<k>.yaml`` (easy_handeye style).
``--marker-size`` is the measured edge of the printed markers' black square (not needed for a model with a
prismatic joint, which is metric). See ``durablevs.io.export`` for the frames and docs/export.md.
"""

from __future__ import annotations

from durablevs.core.errors import DVSError


def register(sub) -> None:
    p = sub.add_parser("export", help="metric calibration for ROS: camera_info, extrinsics, URDF, markers",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("model", help="model file (.json) from dvs learn")
    p.add_argument("--marker-size", type=float, default=None, metavar="METRES",
                   help="edge of the printed markers' black square, metres (e.g. 0.04)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; replaced if an earlier export)")
    p.add_argument("--base-height", type=float, default=0.0, metavar="M",
                   help="height of the learned base origin above your base frame along joint 1's axis, metres")
    p.add_argument("--flange-from", default=None, metavar="URDF",
                   help="datasheet URDF whose tip link is the flange (its offset and roll; its joint limits)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_export)
    register_handeye(sub)


def cmd_export(a) -> int:
    import os

    from durablevs.cli.common import emit_json
    from durablevs.io.export import export_model
    from durablevs.io.model_file import load_model

    model = load_model(a.model)
    if not hasattr(model, "params"):
        raise DVSError(f"{a.model}: export needs a structured durablevs model, found a neural baseline")
    cal = export_model(model, a.out, a.marker_size, a.base_height, a.flange_from)
    files = sorted(f for f in os.listdir(a.out) if not f.startswith("."))
    if a.json:
        emit_json({"out": os.path.abspath(a.out), "files": files, "metres_per_model_unit": cal.scale,
                   "marker_edge_model": cal.edge_model, "cameras": cal.c, "joints": cal.n, "notes": cal.notes})
    else:
        print(f"wrote {len(files)} files to {a.out} (1 model unit = {cal.scale:.6g} m): {', '.join(files)}")
        for note in cal.notes:
            print(f"  note: {note}")
    return 0


def register_handeye(sub) -> None:
    p = sub.add_parser("handeye-eval", help="our metric export against OpenCV hand-eye calibration on zoo cells",
                       description="Our export against cv2.calibrateRobotWorldHandEye (datasheet kinematics, "
                       "per-sample PnP) on zoo cells: gauge-free errors in mm and degrees "
                       "(durablevs.experiments.handeye_eval).")
    p.add_argument("--rig", choices=["base", "hand", "mixed"], default="base",
                   help="base: fixed cameras on flange markers (default); hand / mixed: a wrist camera on a world "
                   "board (and a fixed camera) against cv2.calibrateHandEye (durablevs.experiments.handeye_hand_eval)")
    p.add_argument("--families", nargs="+", default=["ur5", "iiwa7", "random6"])
    p.add_argument("--cells", type=int, default=20)
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--out", default=None, help="results JSON (e.g. docs/handeye.json), written atomically")
    p.add_argument("--md", default=None, help="markdown report (e.g. docs/export.md)")
    p.add_argument("--render", default=None, metavar="JSON",
                   help="only render --md from an earlier results file (e.g. docs/handeye.json); nothing is run")
    p.add_argument("--diagnose", type=int, default=0, metavar="N",
                   help="add the oracle-refinement / CRB diagnosis of the first N cells per family to the results "
                   "file --out (which must exist; nothing else is rerun) and re-render --md")
    p.add_argument("--factors", nargs="*", default=None,
                   help="with --diagnose: the factor settings for the oracle refinement (default all: base "
                   "samples_200 noise_0.1 known_K no_K_prior all_three)")
    p.add_argument("--crb-factors", nargs="*", default=["base", "known_K"],
                   help="with --diagnose: the factor settings for the CRB prediction")
    p.add_argument("--diagnose-learned", action="store_true",
                   help="with --diagnose: also learn on each factor setting (ours beside the oracle)")
    p.add_argument("--add-camera-info", action="store_true",
                   help="add ours with a camera_info prior (a checkerboard calibration: the true intrinsics off by "
                   "0.3 %% focal, 0.5 px principal point) to every cell of the results file --out (which must exist; "
                   "saved after each cell, a rerun goes on) and re-render --md")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_handeye_eval)


def handeye_hand(a) -> int:
    """``dvs handeye-eval --rig hand|mixed``: the eye-in-hand comparison."""
    from durablevs.cli.common import emit_json
    from durablevs.experiments.handeye_hand_eval import handeye_hand_eval, save, section

    if a.render or a.diagnose:
        raise DVSError("--render / --diagnose apply to --rig base only")
    r = handeye_hand_eval(tuple(a.families), a.cells, a.samples, a.rig)
    if a.out:
        save(r, a.out)
    if a.md:
        from durablevs.io.atomic import atomic_write

        atomic_write(a.md, lambda f: f.write(section(r)), "w", ".md")
    if a.json:
        emit_json({"summary": r["summary"]})
    else:
        print(section(r))
    return 0


def _handeye_results(path: str, flag: str, keys: tuple[str, ...]) -> dict:
    """An earlier handeye-eval results file, with ``keys`` present (and the families in its config); else one
    line naming the option."""
    import json

    try:
        with open(path) as f:
            r = json.load(f)
        for k in keys:
            r[k]
        if "config" in keys:
            r["config"]["families"]
    except (OSError, ValueError, KeyError, TypeError):
        raise DVSError(f"{flag} {path}: not a handeye-eval results file") from None
    return r


def cmd_handeye_eval(a) -> int:
    from durablevs.cli.common import check_out_dir, emit_json
    from durablevs.experiments.handeye_eval import handeye_eval, save, write_markdown

    if a.cells < 1 or a.samples < 5:
        raise DVSError(f"--cells must be >= 1 and --samples >= 5, found {a.cells} and {a.samples}")
    for path, flag in ((a.out, "--out"), (a.md, "--md")):
        if path:
            check_out_dir(path, flag)
    if a.rig != "base":
        return handeye_hand(a)
    if a.render:
        if not a.md:
            raise DVSError("--render needs --md FILE to write")
        r = _handeye_results(a.render, "--render", ("summary", "checks"))
        write_markdown(r, a.md)
        print(f"wrote {a.md} from {a.render}")
        return 0
    if a.add_camera_info:
        import sys

        from durablevs.experiments.handeye_eval import add_camera_info_variant

        if not a.out:
            raise DVSError("--add-camera-info needs --out FILE, an earlier handeye-eval results file")
        r = _handeye_results(a.out, "--out", ("rows", "config"))
        add_camera_info_variant(r, a.out, "dvs " + " ".join(sys.argv[1:]))
        save(r, a.out)
        if a.md:
            write_markdown(r, a.md)
        return 0
    if a.diagnose:
        from durablevs.experiments.handeye_eval import FACTORS, diagnose

        factors = list(FACTORS) if a.factors is None else a.factors
        for f in factors + a.crb_factors:
            if f not in FACTORS:
                raise DVSError(f"--factors/--crb-factors: unknown setting {f!r}; expected one of {', '.join(FACTORS)}")
        if not a.out:
            raise DVSError("--diagnose needs --out FILE, an earlier handeye-eval results file")
        r = _handeye_results(a.out, "--out", ("rows", "config"))
        diagnose(r, a.diagnose, factors, a.crb_factors, learned=a.diagnose_learned)
        import sys

        r["config"]["commands_added"] = r["config"].get("commands_added", []) + ["dvs " + " ".join(sys.argv[1:])]
        save(r, a.out)
        if a.md:
            write_markdown(r, a.md)
        if a.json:
            emit_json(r["diagnosis_summary"])
        return 0
    import sys

    r = handeye_eval(tuple(a.families), a.cells, a.samples, command="dvs " + " ".join(sys.argv[1:]))
    if a.out:
        save(r, a.out)
    if a.md:
        write_markdown(r, a.md)
    if a.json:
        emit_json({"summary": r["summary"], "checks": r["checks"]})
    else:
        for c in r["checks"]:
            print(f"{c.get('variant', 'ours'):16s} {c['family']:8s} {c['quantity']:22s} median {c['median']:.3f} "
                  f"(goal {c['goal']:g}); <= OpenCV on {c['better_nominal']}/{c['cells']} (nominal K), "
                  f"{c['better_true']}/{c['cells']} (true K): {'passed' if c['passed'] else 'MISSED'}")
    return 0
