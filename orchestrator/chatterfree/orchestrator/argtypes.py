"""Argument types shared by the command-line parsers: each refuses bad input in one line."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def positive_float(name: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            val = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(val) or val <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be a finite number > 0, got {text!r}")
        return val

    return parse


def robot_id(text: str) -> int:
    try:
        val = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"robot id must be an integer, got {text!r}") from None
    if not 1 <= val <= 1_000_000:
        raise argparse.ArgumentTypeError(f"robot id must be in 1..1000000, got {val}")
    return val


def positive_int(name: str, limit: int = 10_000_000) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            val = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if not 1 <= val <= limit:
            raise argparse.ArgumentTypeError(f"{name} must be in 1..{limit}, got {val}")
        return val

    return parse


def float_in(name: str, lo: float, hi: float, *, above_lo: bool = False) -> Callable[[str], float]:
    """A number in [lo, hi] (in (lo, hi] with ``above_lo``); NaN is never in range."""

    def parse(text: str) -> float:
        try:
            val = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not ((lo < val if above_lo else lo <= val) and val <= hi):
            raise argparse.ArgumentTypeError(f"{name} must be in {'(' if above_lo else '['}{lo:g}, {hi:g}], got {text!r}")
        return val

    return parse
