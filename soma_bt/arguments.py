"""Value types for the commands' options that several commands share (argparse `type=`)."""

from __future__ import annotations

import argparse


def seed(text: str) -> int:
    """A seed: a whole number, 0 or more (numpy's generators take no negative seed)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value
