"""The ``epcjax`` command line: one subcommand per module of this package.

Every module here (but ``__main__``) provides ``register(subparsers)``, which adds its parser
with a one-sentence help and sets ``func``; the modules are found at start-up, so adding a
command is adding a module. Heavy imports belong inside the command's ``func``.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys


def _command_modules() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="epcjax",
        description="Differentiable simulator of electro-pneumatic clutch actuators (Szimandl 2015 models M0, M1, M2).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _command_modules():
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
