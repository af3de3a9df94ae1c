"""The servoing evaluation behind ``dvs servo-eval``: closed-loop servoing to K random reachable targets.

Index letters: K targets, n joints, m features, c cameras.

Environments: ``synth-ur5``, ``synth-xarm6``, ``synth-iiwa7`` (synthetic cell, model learned from 50 samples
with 0.4 px noise, observations noise-free at test time unless ``test_noise``) and the PyBullet cells ``ur5``,
``xarm6``, ``panda`` (50 samples collected with rendered images and ArUco detection, learned). Every method
servos from home to each target: ``dvs`` (the paper's inference law), ``dvs-gradient`` (damped least squares on
the learned image Jacobian) and ``ibvs`` (calibrated eye-to-hand IBVS as ViSP runs it, with realistic
calibration error). Progress lines go to the ``logging`` logger of this module.
"""

from __future__ import annotations

import json
import logging
import os
import time

import numpy as np

from durablevs.control import CalibratedIBVS, DVSGradient, DVSInference, ServoConfig, servo
from durablevs.core.errors import DVSError
from durablevs.experiments.choices import METHODS, PYBULLET_ENVS, SYNTH_ENVS
from durablevs.experiments.common import pyplot
from durablevs.inference.joints import infer_joints
from durablevs.io.atomic import write_json_atomic
from durablevs.io.dataset import Dataset
from durablevs.io.jsonable import json_default
from durablevs.io.model_file import load_model, save_model
from durablevs.learning.learn import learn
from durablevs.sim.pybullet.cell import PyBulletCell
from durablevs.sim.pybullet.collection import collect_dataset
from durablevs.sim.servo_cell import SyntheticRobotCell, pybullet_calibration, synthetic_calibration
from durablevs.sim.synthetic import make_synthetic_cell

log = logging.getLogger(__name__)



def _stats(x) -> dict:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"median": float("nan"), "p95": float("nan"), "mean": float("nan"), "max": float("nan")}
    return {
        "median": float(np.median(x)),
        "p95": float(np.percentile(x, 95)),
        "mean": float(x.mean()),
        "max": float(x.max()),
    }


def parse_methods(spec: str) -> list:
    """A comma-separated subset of ``METHODS`` -> the list; DVSError (one line) otherwise."""
    ms = [m.strip() for m in spec.split(",") if m.strip()]
    bad = [m for m in ms if m not in METHODS]
    if bad or not ms:
        raise DVSError(f"--methods must be a comma-separated subset of {','.join(METHODS)}, found {spec!r}")
    return ms


def _learn(ds):
    t = time.perf_counter()
    res = learn(ds)
    log.info(
        f"learned from {ds.T} samples in {time.perf_counter() - t:.1f} s "
        f"(train median {res.train_error.get('median', float('nan')):.3f} px)"
    )
    return res.model


def servo_eval(
    env: str,
    targets: int = 50,
    *,
    seed: int = 0,
    samples: int = 50,
    train_noise: float = 0.4,
    test_noise: float = 0.0,
    methods=METHODS,
    config=None,
    calib_error=(0.01, 0.005, 0.5),
    model_path: str | None = None,
    out_dir: str | None = None,
    converged_px: float = 0.5,
    wrap_cell=None,
) -> dict:
    """Run the servoing evaluation; returns the JSON-ready result dict (see ``format_table``).

    Per method: ``final_error_px`` (observed pixels vs the target, per target, then median / p95 / mean / max
    over targets), ``final_true_error_px`` (true projections vs the true target pixels; equal to the former on
    noise-free synthetic cells), ``settled_*`` (the same with each run's median over its last 5 observations:
    robust to the jitter of detections near the target), ``converged`` (fraction whose final error is <=
    ``converged_px``), ``reached_tolerance`` (fraction that met the loop's tolerance), ``steps_to_converge``
    (first step with an error <= converged_px, over converged runs) and ``curve_median`` (median error per step
    over targets; a run that stopped keeps its final error). Also ``inference`` (joints inferred from the target
    pixels, re-projected with the true geometry: cold = multi-start preferring home, warm = from home) and, for
    PyBullet cells, ``detector_noise_px``. ``wrap_cell``: optional ``cell -> cell`` applied to the cell of every
    run (e.g. ``sim.dropout.DarkCamera``, a camera that goes dark).
    """
    cfg = config or ServoConfig()
    t_all = time.perf_counter()
    if env in SYNTH_ENVS:
        setup = _synthetic_setup(
            SYNTH_ENVS[env], targets, seed, samples, train_noise, test_noise, calib_error, model_path, wrap_cell
        )
    elif env in PYBULLET_ENVS:
        setup = _pybullet_setup(env, targets, seed, samples, calib_error, model_path, wrap_cell)
    else:
        raise DVSError(f"unknown env {env!r}")
    model = setup["model"]
    if out_dir is not None and model_path is None:
        save_model(model, os.path.join(out_dir, "model.json"))
    try:
        result = _run_methods(setup, methods, cfg, converged_px)
    finally:
        if setup.get("close"):
            setup["close"]()
    result.update(
        {
            "env": env,
            "targets": int(targets),
            "seed": int(seed),
            "train_samples": int(samples),
            "config": {
                "tol_px": cfg.tol_px,
                "max_steps": cfg.max_steps,
                "max_joint_step": cfg.max_joint_step,
                "patience": cfg.patience,
                "converged_px": converged_px,
            },
            "calibration_error": {"focal": calib_error[0], "trans_m": calib_error[1], "rot_deg": calib_error[2]},
            "model": {"train_error": model.meta.get("train_error"), "noise_sigma_px": model.meta.get("noise_sigma_px")},
            **setup.get("report", {}),
            "seconds": time.perf_counter() - t_all,
        }
    )
    if out_dir is not None:
        png = os.path.join(out_dir, "servo_error.png")
        plot_curves(result, png)
        result["png"] = png
        write_json_atomic(os.path.join(out_dir, "results.json"), json.loads(json.dumps(result, default=json_default)))
    return result


def _inference_check(model, uv_targets, reproject, home, limits, true_targets=None) -> dict:
    """Joints inferred from the targets (cold multi-start and warm from home), re-projected with the true
    geometry (``reproject(q) -> (c, m, 2)``) and compared with the true target pixels."""
    true_targets = uv_targets if true_targets is None else true_targets
    out = {}
    for name, guess in (("cold", None), ("warm", np.broadcast_to(home, (uv_targets.shape[0], len(home))))):
        t = time.perf_counter()
        sol = infer_joints(
            model,
            uv_targets,
            guess,
            limits=limits,
            fallback_px=None if guess is None else 2.0,
            prefer=home if guess is None else None,
        )
        q, res = sol.q, sol.rms_px
        secs = time.perf_counter() - t
        err = []
        for k in range(q.shape[0]):
            pred = reproject(q[k])
            d = np.linalg.norm(pred - true_targets[k], axis=-1)
            err.append(d[np.isfinite(d)])
        e = np.concatenate(err) if err else np.zeros(0)
        per_target = [float(np.median(x)) if x.size else float("nan") for x in err]
        out[name] = {
            "reprojection_px": _stats(e),
            "per_target_median_px": _stats(per_target),
            "model_residual_px": _stats(res),
            "seconds": secs,
        }
    return out


def _controller(method: str, model, limits, cal):
    """A fresh controller for one run: our two laws on the learned model, or IBVS on the calibration."""
    if method == "dvs":
        return DVSInference(model, limits=limits)
    if method == "dvs-gradient":
        return DVSGradient(model, limits=limits)
    return CalibratedIBVS(cal)


def _synthetic_setup(robot, K, seed, samples, train_noise, test_noise, calib_error, model_path,
                     wrap_cell=None) -> dict:
    cell = make_synthetic_cell(robot, 2, seed)
    if model_path:
        model = load_model(model_path)
    else:
        ds = cell.dataset(samples, seed + 1, train_noise)
        log.info(f"synthetic {robot}: {samples} samples, {train_noise} px noise")
        model = _learn(ds)
    rng = np.random.default_rng(seed + 2)
    q_t = cell.sample_joints(K, rng, min_features=8)
    true_uv = cell.render(q_t)
    uv = true_uv if test_noise == 0 else cell.render(q_t, np.random.default_rng(seed + 3), test_noise)
    true_model = cell.true_model()
    limits = cell.robot.limits
    home = cell.robot.home
    inf = _inference_check(model, true_uv, lambda q: true_model.predict_np(q[None])[0], home, limits)
    cal = synthetic_calibration(cell, *calib_error, seed=seed)

    def run(k, method, cfg):
        rc = SyntheticRobotCell(cell, home, noise=test_noise, seed=seed * 1000 + k)
        run_cell = rc if wrap_cell is None else wrap_cell(rc)
        return servo(
            run_cell, uv[k], _controller(method, model, limits, cal), cfg, truth=rc.true_pixels, truth_target=true_uv[k]
        )

    report = {"inference": inf, "robot": robot, "test_noise_px": test_noise}
    return {"model": model, "run": run, "K": K, "report": report}


def _pybullet_setup(env, K, seed, samples, calib_error, model_path, wrap_cell=None) -> dict:
    cell = PyBulletCell(env, seed=seed)
    try:
        t = time.perf_counter()
        arrays = collect_dataset(cell, samples, seed=seed)
        log.info(f"pybullet {env}: collected {samples} samples in {time.perf_counter() - t:.0f} s")
        obs = np.isfinite(arrays["pixels"]).all(-1) & np.isfinite(arrays["true_pixels"]).all(-1)
        det = np.linalg.norm(arrays["pixels"] - arrays["true_pixels"], axis=-1)[obs]
        if model_path:
            model = load_model(model_path)
        else:
            ds = Dataset(
                arrays["joints"], arrays["pixels"], arrays["image_size"], arrays["intrinsics"], arrays["actions"]
            )
            model = _learn(ds)
        home = cell.home.copy()
        limits = cell.joint_limits.copy()
        rng = np.random.default_rng(seed + 2)
        q_t, uv, true_uv = [], [], []
        tries = 0
        while len(q_t) < K:
            tries += 1
            if tries > 50 * K + 100:
                raise DVSError(f"could not find {K} targets with >= 8 detected features in {env}")
            q = np.clip(home + rng.uniform(-1, 1, cell.n_joints) * cell.spread * 0.8, limits[:, 0], limits[:, 1])
            cell.command_joints(q)
            if cell.marker_corners_world()[:, 2].min() < 0.02:
                continue
            px = cell.observe()
            if np.isfinite(px).all(-1).sum() < 8:
                continue
            q_t.append(q)
            uv.append(px)
            true_uv.append(cell.true_pixels())
        q_t, uv, true_uv = np.array(q_t), np.array(uv), np.array(true_uv)
        log.info(f"pybullet {env}: {K} targets ({tries} drawn)")

        def reproject(q):
            return cell.true_pixels(q, mask=False)

        inf = _inference_check(model, uv, reproject, home, limits, true_uv)
        cal = pybullet_calibration(cell, *calib_error, seed=seed)
    except BaseException:
        cell.close()
        raise

    def run(k, method, cfg):
        cell.command_joints(home)
        run_cell = cell if wrap_cell is None else wrap_cell(cell)
        return servo(
            run_cell, uv[k], _controller(method, model, limits, cal), cfg, truth=cell.true_pixels,
            truth_target=true_uv[k]
        )

    def close():
        cell.close()
        if hasattr(cal.kinematics, "close"):
            cal.kinematics.close()

    report = {"inference": inf, "detector_noise_px": _stats(det), "robot": env}
    return {"model": model, "run": run, "K": K, "close": close, "report": report}


def _run_methods(setup, methods, cfg, converged_px) -> dict:
    K = setup["K"]
    out = {}
    for method in methods:
        t = time.perf_counter()
        runs = []
        for k in range(K):
            try:
                r = setup["run"](k, method, cfg)
            except DVSError as e:  # e.g. a target the method cannot start on; counted as not converged
                log.info(f"{method} target {k}: {e}")
                r = None
            runs.append(r)
        secs = time.perf_counter() - t
        ok = [r for r in runs if r is not None]
        final = [r.final_error if r is not None else float("nan") for r in runs]
        final_true = [r.final_true_error if r is not None else float("nan") for r in runs]
        settled = [float(np.median(r.errors[-5:])) if r is not None else float("nan") for r in runs]
        settled_true = [
            float(np.median(r.true_errors[-5:])) if r is not None and r.true_errors is not None else float("nan")
            for r in runs
        ]
        conv = [r is not None and r.final_error <= converged_px for r in runs]
        steps = [int(np.argmax(r.errors <= converged_px)) for r in ok if r.final_error <= converged_px]
        L = cfg.max_steps + 1
        curves = np.full((K, L), np.nan)
        tcurves = np.full((K, L), np.nan)
        for k, r in enumerate(runs):
            if r is None:
                continue
            e = r.errors
            curves[k, : len(e)] = e
            curves[k, len(e) :] = e[-1]
            if r.true_errors is not None:
                tcurves[k, : len(e)] = r.true_errors
                tcurves[k, len(e) :] = r.true_errors[-1]
        out[method] = {
            "final_error_px": _stats(final),
            "final_true_error_px": _stats(final_true),
            "settled_error_px": _stats(settled),
            "settled_true_error_px": _stats(settled_true),
            "converged": float(np.mean(conv)),
            "converged_count": int(np.sum(conv)),
            "reached_tolerance": float(np.mean([r is not None and r.converged for r in runs])),
            "steps_total": _stats([r.steps for r in ok]),
            "steps_to_converge": _stats(steps),
            "max_joint_step_taken": float(max((r.max_step for r in ok), default=0.0)),
            "reasons": {x: sum(1 for r in ok if r.reason == x) for x in ("tolerance", "max_steps", "stalled", "lost")},
            "seconds": secs,
            "curve_median": np.nanmedian(curves, 0).tolist(),
            "curve_p25": np.nanpercentile(curves, 25, 0).tolist(),
            "curve_p75": np.nanpercentile(curves, 75, 0).tolist(),
            "true_curve_median": np.nanmedian(tcurves, 0).tolist() if np.isfinite(tcurves).any() else None,
            "per_target": {"final_error_px": final, "final_true_error_px": final_true},
        }
        fe = out[method]["final_error_px"]
        log.info(
            f"{method}: final error median {fe['median']:.3f} px, p95 {fe['p95']:.3f} px, converged "
            f"{out[method]['converged_count']}/{K}, {secs:.1f} s"
        )
    return {"methods": out, "paired": paired_comparison(out)}


def paired_comparison(methods: dict, baseline: str = "ibvs", seed: int = 0, resamples: int = 2000) -> dict:
    """Each method against ``baseline`` on the same targets: per target d = error(method) - error(baseline)
    (true error when known, else observed), its median with a 95% bootstrap interval (over targets), and the
    fraction of targets where the method is at or below the baseline. {method: {...}}; empty without the
    baseline."""
    if baseline not in methods:
        return {}
    rng = np.random.default_rng(seed)
    out = {}
    for key in ("final_true_error_px", "final_error_px"):
        b = np.asarray(methods[baseline]["per_target"][key], dtype=float)
        if np.isfinite(b).any():
            break
    for name, m in methods.items():
        if name == baseline:
            continue
        d = np.asarray(m["per_target"][key], dtype=float) - b
        d = d[np.isfinite(d)]
        if not d.size:
            continue
        boot = np.median(d[rng.integers(0, d.size, (resamples, d.size))], 1)
        out[name] = {
            "baseline": baseline,
            "error": key,
            "targets": int(d.size),
            "median_difference_px": float(np.median(d)),
            "median_difference_ci95_px": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))],
            "at_or_below_baseline": float(np.mean(d <= 0)),
        }
    return out


def plot_curves(result: dict, path: str) -> None:
    """Error vs step (the paper's Fig. 3d): median over targets per method, 25-75% band, log scale."""
    plt = pyplot()
    true_too = any(m.get("true_curve_median") for m in result["methods"].values()) and result.get("detector_noise_px")
    fig, axes = plt.subplots(1, 2 if true_too else 1, figsize=(10 if true_too else 5.5, 4), squeeze=False)
    ax = axes[0, 0]
    for name, m in result["methods"].items():
        med = np.array(m["curve_median"], dtype=float)
        x = np.arange(len(med))
        ax.plot(x, med, label=name, lw=1.8)
        ax.fill_between(x, np.array(m["curve_p25"], float), np.array(m["curve_p75"], float), alpha=0.2)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("mean pixel error to the target (px)")
    ax.set_title(f"{result['env']}: {result['targets']} targets (median, 25-75%)")
    ax.axhline(result["config"]["tol_px"], color="grey", ls=":", lw=1)
    ax.legend()
    if true_too:
        ax2 = axes[0, 1]
        for name, m in result["methods"].items():
            if m.get("true_curve_median"):
                ax2.plot(np.array(m["true_curve_median"], float), label=name, lw=1.8)
        ax2.axhline(result["detector_noise_px"]["median"], color="k", ls="--", lw=1, label="detector noise (median)")
        ax2.set_yscale("log")
        ax2.set_xlabel("step")
        ax2.set_ylabel("true pixel error (px)")
        ax2.set_title("true projections vs true target")
        ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_table(result: dict) -> str:
    """The human-readable answer of ``dvs servo-eval``: one line per method, then the paired comparisons."""
    lines = [
        f"servo-eval {result['env']}: {result['targets']} targets, seed {result['seed']}, stop at "
        f"{result['config']['tol_px']} px, converged = final <= {result['config']['converged_px']} px, "
        f"{result['seconds']:.0f} s"
    ]
    if result.get("detector_noise_px"):
        d = result["detector_noise_px"]
        lines.append(f"detector noise (detected vs true corners): median {d['median']:.3f} px, p95 {d['p95']:.3f} px")
    inf = result.get("inference", {})
    for k, v in inf.items():
        r = v["reprojection_px"]
        lines.append(
            f"inferred joints ({k}) re-projected with the true geometry: median {r['median']:.3f} px, "
            f"p95 {r['p95']:.3f} px"
        )
    lines.append(
        f"{'method':<14}{'final median':>13}{'final p95':>11}{'true median':>13}{'true p95':>10}"
        f"{'converged':>11}{'steps (med)':>13}"
    )
    for name, m in result["methods"].items():
        f, t, s = m["final_error_px"], m["final_true_error_px"], m["steps_to_converge"]
        lines.append(
            f"{name:<14}{f['median']:>13.3f}{f['p95']:>11.3f}{t['median']:>13.3f}{t['p95']:>10.3f}"
            f"{m['converged_count']:>6}/{result['targets']:<4}{s['median']:>13.1f}"
        )
    for name, pc in result.get("paired", {}).items():
        lo, hi = pc["median_difference_ci95_px"]
        lines.append(
            f"{name} - {pc['baseline']} ({'true' if 'true' in pc['error'] else 'observed'} final error, same "
            f"{pc['targets']} targets): median {pc['median_difference_px']:+.3f} px (95% CI {lo:+.3f} .. "
            f"{hi:+.3f}), at or below on {100 * pc['at_or_below_baseline']:.0f}%"
        )
    if result.get("png"):
        lines.append(f"plot: {result['png']}")
    return "\n".join(lines)
