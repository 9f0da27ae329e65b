"""argparse value types shared by the builders' commands (``acciturn build``, ``acciturn clips find``)."""

from __future__ import annotations

import argparse


def positive_int(value: str) -> int:
    """A whole number of at least 1 (e.g. ``--workers``); anything else is argparse's one-line error."""
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"{value!r} is not a whole number of at least 1")
    return n
