"""dvs dist-eval: the lens-distortion evaluation (issue 16) on the zoo's distorted and undistorted cells."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "dist-eval",
        help="lens distortion: learned vs pinhole-only on distorted zoo cells, no false selection on undistorted",
        description="Per robot family: distorted zoo cells (k1 in [-0.4, 0.2], k2 in [-0.2, 0.2], |p| <= 0.002, "
        "1280x720 / 1200x800, f 800-1300 px, 0.4 px) learned with the BIC lens choice and pinhole-only; "
        "undistorted cells: is distortion selected? Progress on stderr; --out writes the JSON and its .md.",
    )
    from_args = _args(p)
    p.set_defaults(func=from_args)


def _args(p):
    p.add_argument("--families", nargs="+", default=["ur5", "iiwa7", "random6"])
    p.add_argument("--cells", type=int, default=20)
    p.add_argument("--undistorted-cells", type=int, default=20)
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--no-pinhole", action="store_true", help="skip the pinhole-only fits of the distorted cells")
    p.add_argument("--json", action="store_true")
    p.add_argument("--out", default=None, help="write the JSON here (and the markdown next to it, .md)")
    p.add_argument("--render-pybullet", metavar="JSON", default=None,
                   help="instead of the evaluation: render a sim_eval --distortion JSON as markdown (JSON's .md)")
    p.add_argument("--zoo-check", nargs=2, metavar=("NEW", "OLD"), default=None,
                   help="instead of the evaluation: compare a zoo-eval JSON of this code (NEW) with the committed "
                   "one (OLD, docs/zoo.json); --out gets the comparison and its .md")
    return cmd_dist_eval


def cmd_dist_eval(a) -> int:
    import torch

    from durablevs.core.errors import DVSError
    from durablevs.experiments.distortion_eval import run_from_args

    if a.samples < 1:
        raise DVSError(f"--samples must be >= 1, found {a.samples}")
    for flag, v in (("--cells", a.cells), ("--undistorted-cells", a.undistorted_cells)):
        if v < 0:
            raise DVSError(f"{flag} must be >= 0, found {v}")
    torch.set_num_threads(1)
    return run_from_args(a)
