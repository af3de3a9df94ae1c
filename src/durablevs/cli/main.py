"""The ``dvs`` command. Each sub-command lives in ``durablevs/commands/<name>.py`` and provides
``register(subparsers)``; heavy imports happen inside the handlers so ``dvs --help`` is instant.

Every handler raises DVSError for bad input; ``main`` turns it into one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from durablevs.core.errors import DVSError

COMMAND_MODULES = [
    "durablevs.cli.core",  # synth, learn, predict, eval
    "durablevs.cli.collect",  # collect (PyBullet cells)
    "durablevs.cli.servo",  # infer, servo-eval
    "durablevs.cli.online",  # update, online-eval
    "durablevs.cli.experiments",  # bench, reproduce
    "durablevs.cli.demo",  # demo
]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise DVSError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="dvs", description="durablevs: calibration-free visual servoing (DURableVS)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:  # command module not written yet
                continue
            raise
        mod.register(sub)
    return p


def main(argv=None) -> int:
    import os

    # the model's problems are small: one thread avoids oversubscription and spin-waits on a shared CPU
    import torch

    torch.set_num_threads(int(os.environ.get("DVS_THREADS", "1")))
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 0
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
