"""Argument types for the command-line tools: a bad number is argparse's one-line error naming the flag
("argument --seed: must be an integer >= 0, got -1"), never a traceback from deep in the work."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

__all__ = ["nonnegative_int", "positive_float", "positive_int", "seed"]


def _int(text: str, lo: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {text!r}") from None
    if v < lo:
        raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {v}")
    return v


def positive_int(text: str) -> int:
    return _int(text, 1)


def nonnegative_int(text: str) -> int:
    return _int(text, 0)


seed = nonnegative_int  # a random seed: numpy's generators take no negative one


def positive_float(hi: float = math.inf) -> Callable[[str], float]:
    """A finite number > 0 and <= hi."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}") from None
        if not (math.isfinite(v) and 0 < v <= hi):
            bound = "" if math.isinf(hi) else f" and <= {hi:g}"
            raise argparse.ArgumentTypeError(f"must be a number > 0{bound}, got {text}")
        return v

    return parse
