"""The ``dvs`` command. Each sub-command lives in a module of ``durablevs.cli`` that provides
``register(subparsers)``.

Parsing imports only the standard library: ``dvs --help``, ``dvs CMD --help`` and argument errors answer at
once. ``dvs CMD ...`` imports only the module that registers CMD (``COMMANDS``); the top-level help imports
every command module, which therefore import nothing heavy at module level. numpy, torch, cv2 are imported
inside the handlers, and torch's thread count is set just before a handler that uses torch runs.

Every handler raises DVSError for bad input; ``main`` turns it into one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from durablevs.cli.common import setup_progress
from durablevs.core.errors import DVSError

COMMAND_MODULES = [  # in the order of the top-level help
    "durablevs.cli.core",  # synth, learn, predict, eval
    "durablevs.cli.collect",  # collect (PyBullet cells)
    "durablevs.cli.servo",  # infer, servo-eval
    "durablevs.cli.online",  # update, online-eval, hand-online-eval
    "durablevs.cli.experiments",  # bench, reproduce, zoo-eval
    "durablevs.cli.demo",  # demo
    "durablevs.cli.markers",  # markers
    "durablevs.cli.export",  # export, handeye-eval
    "durablevs.cli.robot",  # servo (collect --robot and demo --robot hook into collect and demo)
    "durablevs.cli.active",  # suggest, active-eval
    "durablevs.cli.distortion",  # dist-eval
    "durablevs.cli.tasks",  # task-eval
    "durablevs.cli.robust",  # outlier-eval
    "durablevs.cli.hand_servo",  # hand-servo-eval
    "durablevs.cli.hand_eval",  # hand-eval
]
COMMANDS = {  # command -> the module that registers it (a command missing here still works: all are loaded)
    "synth": "durablevs.cli.core",
    "learn": "durablevs.cli.core",
    "predict": "durablevs.cli.core",
    "eval": "durablevs.cli.core",
    "collect": "durablevs.cli.collect",
    "wrist-eval": "durablevs.cli.collect",
    "infer": "durablevs.cli.servo",
    "servo-eval": "durablevs.cli.servo",
    "update": "durablevs.cli.online",
    "online-eval": "durablevs.cli.online",
    "hand-online-eval": "durablevs.cli.online",
    "bench": "durablevs.cli.experiments",
    "reproduce": "durablevs.cli.experiments",
    "zoo-eval": "durablevs.cli.experiments",
    "demo": "durablevs.cli.demo",
    "dist-eval": "durablevs.cli.distortion",
    "markers": "durablevs.cli.markers",
    "export": "durablevs.cli.export",
    "handeye-eval": "durablevs.cli.export",
    "servo": "durablevs.cli.robot",
    "suggest": "durablevs.cli.active",
    "active-eval": "durablevs.cli.active",
    "task-eval": "durablevs.cli.tasks",
    "outlier-eval": "durablevs.cli.robust",
    "hand-servo-eval": "durablevs.cli.hand_servo",
    "hand-eval": "durablevs.cli.hand_eval",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise DVSError(f"{self.prog}: {message}")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The ``dvs`` parser. With ``argv`` naming a known command first, only that command's module is loaded."""
    p = _Parser(prog="dvs", description="durablevs: calibration-free visual servoing (DURableVS)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    first = argv[0] if argv else None
    names = [COMMANDS[first]] if first in COMMANDS else COMMAND_MODULES
    for name in names:
        importlib.import_module(name).register(sub)
    return p


def limit_threads() -> None:
    """One torch thread (or ``DVS_THREADS``): the model's problems are small, and one thread avoids
    oversubscription and spin-waits on a shared CPU."""
    import torch

    torch.set_num_threads(int(os.environ.get("DVS_THREADS", "1")))


def limit_blas_threads() -> None:
    """One BLAS/OpenMP thread (or ``DVS_THREADS``) for numpy's OpenBLAS, set before numpy is imported: its
    matrices here are small (p ~ 100), and a second thread on a shared CPU made one 90 x 90 ``eigh`` 20-100x
    slower (spin-waits; measured on the 2-core development VM under load). An explicit OPENBLAS_NUM_THREADS /
    OMP_NUM_THREADS in the environment wins."""
    n = os.environ.get("DVS_THREADS", "1")
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, n)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    limit_blas_threads()
    setup_progress()
    try:
        parser = build_parser(argv)
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 0
        if getattr(args, "uses_torch", True):
            limit_threads()
        rc = args.func(args)
        return int(rc or 0)
    except DVSError as e:
        print(f"dvs: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dvs: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
