"""What the commands share: input errors, argument validators and output folders.

Input errors and run failures are kept apart. A bad argument is reported by `main` as one line
``epcjax <command>: error: <message>`` on stderr with exit status 2 and no traceback; a failure
while the command runs keeps its traceback. An input error is

* an argparse error (unknown option, a value outside ``choices``, a ``type=`` validator below
  that rejects the value with its allowed range),
* a `UsageError` raised by a command, or a ``SystemExit("message")`` (the older spelling),
* a ``ValueError`` or ``KeyError`` raised inside ``with user_input():``, the block in which a
  command builds its configuration, model, parameters or grid from the arguments (the package's
  constructors validate their values and name the bad one).

Outputs: `check_output_dir` rejects an ``--out`` that is a file or cannot be created or written
before anything runs; `staged_output` writes a command's files into a temporary folder beside
the target and moves them into place only when the command succeeds, so that a failed run leaves
nothing half-written behind.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


class UsageError(Exception):
    """Bad input detected after parsing; `main` reports it as one ``error:`` line, exit status 2."""


class CommandError(SystemExit):
    """The exit of a command on bad input: exit status 2, ``str()`` is the line printed on stderr.

    A ``SystemExit`` (like argparse's own exit on a usage error), so ``sys.exit`` semantics hold
    for scripts and ``pytest.raises(SystemExit, match=...)`` sees the message.
    """

    def __init__(self, line: str):
        super().__init__(line)
        self.code = 2


def message_of(err: BaseException) -> str:
    """The text of an exception on one line (a ``KeyError``'s message without its quotes)."""
    text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    return " ".join(text.split()) or type(err).__name__


@contextlib.contextmanager
def user_input(option: str | None = None) -> Iterator[None]:
    """Turn a ``ValueError``/``KeyError`` raised in the block into a `UsageError`.

    Wrap only the code that builds objects from the command-line arguments, never the run
    itself. ``option`` (e.g. ``"--grid"``) prefixes the message.
    """
    try:
        yield
    except (ValueError, KeyError) as err:
        prefix = f"argument {option}: " if option else ""
        raise UsageError(prefix + message_of(err)) from err


# --------------------------------------------------------------------------- argparse validators


def _number(text: str, kind=float):
    try:
        v = kind(text)
    except (TypeError, ValueError):
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
    if kind is float and not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v


def float_in(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False):
    """An argparse ``type=``: a finite float in the range [lo, hi] (open ends where asked)."""
    lb, rb = "(" if lo_open else "[", ")" if hi_open else "]"
    if lo is not None and hi is not None:
        allowed = f"lie in {lb}{lo:g}, {hi:g}{rb}"
    elif lo is not None:
        allowed = f"be {'>' if lo_open else '>='} {lo:g}"
    else:
        allowed = f"be {'<' if hi_open else '<='} {hi:g}"

    def parse(text: str) -> float:
        v = _number(text)
        ok = True
        if lo is not None:
            ok &= v > lo if lo_open else v >= lo
        if hi is not None:
            ok &= v < hi if hi_open else v <= hi
        if not ok:
            raise argparse.ArgumentTypeError(f"must {allowed}, got {text}")
        return v

    parse.__name__ = "float"
    return parse


def int_at_least(lo: int):
    """An argparse ``type=``: an integer >= lo."""

    def parse(text: str) -> int:
        v = _number(text, int)
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {text}")
        return v

    parse.__name__ = "int"
    return parse


positive_float = float_in(0.0, lo_open=True)
nonnegative_float = float_in(0.0)
unit_fraction = float_in(0.0, 1.0)
tolerance = float_in(0.0, 1.0, lo_open=True, hi_open=True)


def smoothing_spec(text: str) -> str:
    """An argparse ``type=``: 'default', 'hard' or a positive factor on the default widths (kept as text)."""
    if text in ("default", "hard"):
        return text
    try:
        v = float(text)
    except ValueError:
        v = None
    if v is None or not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"must be 'default', 'hard' or a factor > 0 on the default widths, got {text!r}")
    return text


def solver_name(text: str) -> str:
    """An argparse ``type=``: one of the solvers of `epcjax.solvers.SolverConfig`."""
    from ..solvers import SolverConfig

    try:
        SolverConfig(solver=text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(message_of(err)) from None
    return text


def existing_dir(text: str) -> str:
    """An argparse ``type=``: a folder that exists (e.g. a checkpoint written by ``epcjax train``)."""
    p = Path(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"no such directory: {text!r}")
    if not p.is_dir():
        raise argparse.ArgumentTypeError(f"not a directory: {text!r}")
    return text


def existing_file(text: str) -> str:
    """An argparse ``type=``: a file that exists."""
    p = Path(text)
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text!r}")
    return text


# --------------------------------------------------------------------------- output folders


def check_output_dir(path: str | os.PathLike, option: str = "--out") -> Path:
    """Raise `UsageError` unless ``path`` is a writable folder or can be created as one.

    Creates nothing: the first existing ancestor of a missing folder must be a writable folder.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"argument {option}: {str(p)!r} exists and is not a directory")
    probe = p
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise UsageError(f"argument {option}: cannot create {str(p)!r}: {str(probe)!r} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        what = "write to" if probe == p else f"create {str(p)!r} in"
        raise UsageError(f"argument {option}: cannot {what} {str(probe)!r} (permission denied)")
    return p


def _merge_into(src: Path, dst: Path) -> None:
    """Move the entries of ``src`` into the existing folder ``dst``, replacing files of the same name."""
    for entry in src.iterdir():
        target = dst / entry.name
        if entry.is_dir() and target.is_dir():
            _merge_into(entry, target)
        else:
            if target.is_dir():
                shutil.rmtree(target)
            os.replace(entry, target)


@contextlib.contextmanager
def staged_output(path: str | os.PathLike, option: str = "--out") -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success its contents land in ``path``.

    ``path`` is checked first (`check_output_dir`). A new ``path`` is the staging folder renamed
    (atomic); into an existing one the staged files are moved one by one, replacing files of the
    same name and keeping the others. On any exception the staging folder and the parent folders
    created for it are removed and the exception propagates.
    """
    target = check_output_dir(path, option)
    created = []
    parent = target.absolute().parent
    probe = parent
    while not probe.exists():
        created.append(probe)
        probe = probe.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{target.name or 'out'}.", suffix=".partial", dir=parent))
    except OSError as err:
        for d in created:
            with contextlib.suppress(OSError):
                d.rmdir()
        raise UsageError(f"argument {option}: cannot create {str(target)!r}: {err.strerror or err}") from err
    try:
        yield stage
        if target.is_dir():
            _merge_into(stage, target)
            stage.rmdir()
        else:
            os.replace(stage, target)
            os.chmod(target, 0o777 & ~_umask())
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        for d in created:  # innermost first
            with contextlib.suppress(OSError):
                d.rmdir()
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
