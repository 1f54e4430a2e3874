"""The ``epcjax`` command line: one subcommand per module of this package, plus plug-ins.

Every module here (but those starting with ``_``) provides ``register(subparsers)``, which adds
its parser with a one-sentence help and sets ``func``; the modules are found at start-up, so
adding a command is adding a module. Other packages add commands through the entry-point group
``epcjax.commands``: each entry names a ``register`` function (``module:register``) or a module
that has one (the training commands of this repository are registered so, from
``training.commands``; this package never imports ``training`` or ``envs`` itself). Heavy
imports belong inside the command's ``func``.

Errors (`epcjax.cli._common`): bad input ends in one line ``epcjax <command>: error: ...`` on
stderr and exit status 2 (a `SystemExit`); a failure during the run keeps its traceback. Every
command takes ``--debug`` (or set ``EPCJAX_DEBUG=1``) to print the traceback of input errors as
well, and ``--no-compile-cache`` (or ``EPCJAX_COMPILE_CACHE=0``) to run without JAX's
persistent compilation cache (`epcjax.compile_cache`, which ``import epcjax`` turns on).
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
import traceback
from importlib.metadata import entry_points

from ._common import (CommandError, UsageError, check_output_dir, existing_dir, existing_file, float_in, int_at_least,
                      message_of, nonnegative_float, positive_float, staged_output, unit_fraction, user_input)  # fmt: skip

from ..compile_cache import compile_cache_dir, configure_compile_cache

ENTRY_POINT_GROUP = "epcjax.commands"

__all__ = ["main", "build_parser", "ENTRY_POINT_GROUP", "compile_cache_dir", "UsageError", "CommandError", "user_input", "check_output_dir",
           "staged_output", "existing_dir", "existing_file", "float_in", "int_at_least", "positive_float",
           "nonnegative_float", "unit_fraction", "message_of"]  # fmt: skip


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (no usage block), exit status 2."""

    def error(self, message):
        line = f"{self.prog}: error: {' '.join(str(message).split())}"
        print(line, file=sys.stderr)
        raise CommandError(line)


def _command_modules() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))


def _plugin_registers() -> list:
    """``register`` functions of the ``epcjax.commands`` entry points (a module or a module:function)."""
    found = []
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        obj = ep.load()
        found.append(getattr(obj, "register", obj))
    return found


def _add_common_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of input errors too (or set EPCJAX_DEBUG=1)")  # fmt: skip
    p.add_argument("--no-compile-cache", action="store_true",
                   help="do not use JAX's persistent compilation cache (or set EPCJAX_COMPILE_CACHE=0; "
                        "the cache lives in $EPCJAX_CACHE_DIR, default ~/.cache/epcjax/jax)")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="epcjax",
        description="Differentiable simulator of electro-pneumatic clutch actuators (Szimandl 2015 models M0, M1, M2).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _command_modules():
        importlib.import_module(f"{__name__}.{name}").register(sub)
    for register in _plugin_registers():
        register(sub)
    for p in set(sub.choices.values()):
        _add_common_options(p)
        p.set_defaults(_prog=p.prog)
    return parser


def _debug(args) -> bool:
    return bool(getattr(args, "debug", False)) or os.environ.get("EPCJAX_DEBUG", "").strip() not in ("", "0")


def _fail(args, err: BaseException, message: str):
    if _debug(args):
        traceback.print_exception(err.__cause__ or err)
    line = f"{getattr(args, '_prog', 'epcjax')}: error: {message}"
    print(line, file=sys.stderr)
    raise CommandError(line) from None


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns its exit status, raises `SystemExit` (status 2) on bad input."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    configure_compile_cache(flag_off=args.no_compile_cache)
    try:
        return int(args.func(args) or 0)
    except CommandError:
        raise
    except UsageError as err:
        _fail(args, err, message_of(err))
    except SystemExit as err:  # a command's ``raise SystemExit("message")``
        if isinstance(err.code, str):
            _fail(args, err, message_of(err))
        raise


if __name__ == "__main__":
    sys.exit(main())
