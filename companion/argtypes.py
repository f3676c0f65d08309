"""Argument types and the parser for the command-line tools: a bad number is argparse's one-line error naming the
flag ("argument --seed: must be an integer >= 0, got -1"), never a traceback from deep in the work."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import NoReturn

__all__ = [
    "DURATION_MAX_S",
    "FPS_MAX",
    "OneLineParser",
    "add_version",
    "integer",
    "nonnegative_float",
    "nonnegative_int",
    "number",
    "positive_float",
    "positive_int",
    "seed",
]


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit 2 (argparse prints the whole usage first)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def add_version(p: argparse.ArgumentParser) -> None:
    """`--version`: the installed package's version, so that a log or a bug report can say what ran."""
    from companion import __version__

    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")


def _int(text: str, lo: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {text!r}") from None
    if v < lo:
        raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {v}")
    return v


def integer(lo: int) -> Callable[[str], int]:
    """An integer >= lo."""
    return lambda text: _int(text, lo)


def positive_int(text: str) -> int:
    return _int(text, 1)


def nonnegative_int(text: str) -> int:
    return _int(text, 0)


seed = nonnegative_int  # a random seed: numpy's generators take no negative one

DURATION_MAX_S = 3600.0  # a simulated flight's longest: a battery's hour; a typo's 1e9 s would run for days
FPS_MAX = 1000.0  # a simulated camera's highest frame rate that is still a camera


def number(lo: float, hi: float = math.inf, *, lo_open: bool = False) -> Callable[[str], float]:
    """A finite number >= lo (> lo with `lo_open`) and <= hi."""
    low = f"> {lo:g}" if lo_open else f">= {lo:g}"
    bound = "" if math.isinf(hi) else f" and <= {hi:g}"

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number {low}, got {text!r}") from None
        if not (math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi):
            raise argparse.ArgumentTypeError(f"must be a number {low}{bound}, got {text}")
        return v

    return parse


def positive_float(hi: float = math.inf) -> Callable[[str], float]:
    """A finite number > 0 and <= hi."""
    return number(0.0, hi, lo_open=True)


def nonnegative_float(hi: float = math.inf) -> Callable[[str], float]:
    """A finite number >= 0 and <= hi."""
    return number(0.0, hi)
