"""What the command lines share: the parser (one-line errors, exit 2), the help formatter and value parsers.

Nothing here imports JAX, numba or CasADi.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import tempfile
from pathlib import Path

from gpi_jax.problem.inputs import integer

__all__ = ["Formatter", "Parser", "count", "join_negative_lists", "number", "numbers", "path", "program",
           "writable_file_problem"]


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line and exit code 2, with no usage dump.

    Its warnings (Python ``warnings`` raised while the command runs) are one line each too, after
    :meth:`parse_args`.
    """

    def parse_args(self, *args, **kwargs):
        import sys
        import warnings

        def show(message, *_, **__):
            print(f"{self.prog}: warning: {message}", file=sys.stderr)

        warnings.showwarning = show
        return super().parse_args(*args, **kwargs)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")

    def fail(self, message: str):
        """Exit 2 with ``prog: error: message``: a bad input found after parsing."""
        self.exit(2, f"{self.prog}: error: {message}\n")


class Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults shown, except where the default is ``None`` (the help then says what ``None`` means)."""

    def _get_help_string(self, action):
        return action.help if action.default is None else super()._get_help_string(action)


def program(script: str, module: str) -> str:
    """The name a command was started by: its console script's, else ``python -m module``."""
    import sys

    return script if Path(sys.argv[0]).name == script else f"python -m {module}"


def count(minimum: int, maximum: int | None = None):
    """Parser of an integer ``>= minimum`` (and ``<= maximum``), the rule of :func:`gpi_jax.problem.inputs.integer`."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        try:
            value = integer("value", value, minimum)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}") from None
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"must be <= {maximum}, got {value}")
        return value
    return parse


def path(text: str) -> Path:
    """Parser of a path that is not empty (``Path("")`` would silently be the current folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a path, got an empty string")
    return Path(text)


def number(check, what: str):
    """Parser of a finite float for which ``check`` holds (``what`` says the rule in the message)."""
    def parse(text: str) -> float:
        try:
            val = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (math.isfinite(val) and check(val)):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        return val
    return parse


def numbers(n: int, check, what: str):
    """Parser of 1 or ``n`` comma-separated numbers (one is repeated ``n`` times); ``n = 0``: any count."""
    one = number(check, what)

    def parse(text: str) -> tuple[float, ...]:
        parts = [p for p in text.replace(",", " ").split() if p]
        if n == 0 and parts:
            return tuple(one(p) for p in parts)
        if len(parts) not in (1, n):
            raise argparse.ArgumentTypeError(f"expected 1 or {n} comma-separated numbers, got {text!r}")
        vals = tuple(one(p) for p in parts)
        return vals * n if len(vals) == 1 else vals
    return parse


def join_negative_lists(argv: list[str], options: tuple[str, ...]) -> list[str]:
    """``--sigma -0.1,0.1,0.1`` as ``--sigma=-0.1,0.1,0.1``: argparse takes a value starting with '-' for an option."""
    out: list[str] = []
    for tok in argv:
        if out and out[-1] in options and re.match(r"^-[0-9.]", tok):
            out[-1] = f"{out[-1]}={tok}"
        else:
            out.append(tok)
    return out


def writable_file_problem(out: Path) -> str:
    """Why a file cannot be written at ``out`` ("" when it can), found before any work.

    The folder is proven to take a file by creating and removing a temporary one there: permission
    bits say nothing to root (``/proc`` refuses root too).
    """
    try:
        return _writable_file_problem(Path(out))
    except OSError as exc:  # a name too long, a loop of links, ...
        return exc.strerror or str(exc)


def _writable_file_problem(out: Path) -> str:
    if out.is_dir():
        return "is a directory; give a file name"
    if out.exists() and not out.is_file():
        return "exists and is not a regular file"
    parent = out.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        return f"{parent} is not a directory"
    if out.exists() and not os.access(out, os.W_OK):
        return "exists and is not writable"
    try:
        with tempfile.NamedTemporaryFile(dir=parent, prefix=f".{out.name[:200]}.", suffix=".probe"):
            pass
    except OSError as exc:
        return f"folder {parent} does not take a file ({exc.strerror or exc})"
    return ""
