"""The ``coff`` command: parse arguments and call the library; no logic lives here.

Each stage's package owns its sub-commands in ``coff/<stage>/commands.py`` and exposes
``add_commands(subparsers)``; they are listed explicitly below (no registry).
"""
from __future__ import annotations

import argparse
import importlib
import sys
import warnings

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
    """Run one sub-command; anything a user can cause ends in one line on stderr, never a traceback.

    Bad input (``ValueError``, coff's ``DataError``) and the file system (``OSError``: a missing,
    read-only or full disk, a path that is a file) exit 2; Ctrl-C exits 130 after the command has
    saved what it can (``coff train`` saves a checkpoint).  Anything else is a bug and keeps its
    traceback.
    """
    args = build_parser().parse_args(argv)
    before = warnings.formatwarning
    warnings.formatwarning = lambda message, *_: f"coff {args.command}: warning: {one_line(str(message))}\n"
    inference = getattr(args, "backend", None) is not None  # coff train's --precision is its own
    if inference:
        from coff.model.runtime import keep_freed_memory

        keep_freed_memory()
    backend = _set_backend(getattr(args, "backend", None), getattr(args, "precision", None) if inference else None)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt as err:
        print(f"coff {args.command}: {one_line(str(err)) or 'interrupted'}", file=sys.stderr)
        return 130
    except ValueError as err:
        print(f"coff {args.command}: error: {one_line(str(err))}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"coff {args.command}: error: {os_error_line(err)}", file=sys.stderr)
        return 2
    finally:
        warnings.formatwarning = before
        _set_backend(*backend)


def _set_backend(backend: str | None, precision: str | None) -> tuple[str | None, str | None]:
    """A command's ``--backend`` / ``--precision`` become what load_detector uses; returns the ones before."""
    from coff.model.runtime import set_default_backend, set_default_precision

    return (None if backend is None else set_default_backend(backend),
            None if precision is None else set_default_precision(precision))


def one_line(message: str) -> str:
    """Multi-line messages (YAML marks, tensor shapes) folded into one line."""
    return " ".join(message.split())


def os_error_line(err: OSError) -> str:
    """``<file>: <reason>`` for an OSError (the reason alone when it names no file)."""
    reason = err.strerror or one_line(str(err))
    return f"{err.filename}: {reason}" if err.filename else reason


if __name__ == "__main__":
    sys.exit(main())
