"""The ``coff`` command: parse arguments and call the library; no logic lives here.

Each stage's package owns its sub-commands in ``coff/<stage>/commands.py`` and exposes
``add_commands(subparsers)``; they are listed explicitly below (no registry).
"""
from __future__ import annotations

import argparse
import importlib
import sys

# (module, what it adds) in the order the data travels; a stage whose module is absent is skipped.
_COMMAND_MODULES = (
    "coff.sim.commands",      # simulate
    "coff.data.commands",     # show
    "coff.train.commands",    # train
    "coff.fusion.commands",   # detect
    "coff.eval.commands",     # eval, calibrate, demo
    "coff.v2v.commands",      # keys, node
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="coff", description="Cooperative 3D object detection (CoFF).")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name != name:
                raise
            continue
        module.add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as err:
        print(f"coff {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
