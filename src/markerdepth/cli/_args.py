"""Argument types shared by the commands (argparse ``type=``): refused at parse time, before any work."""
from __future__ import annotations

import argparse

MAX_SEED = 2**63 - 1  # NumPy's generators take any non-negative integer, torch's seed fewer bits


def seed(text: str) -> int:
    """``--seed``: a non-negative integer (a negative one failed only after files were written)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= v <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"{v} is outside 0 to 2^63 - 1")
    return v
