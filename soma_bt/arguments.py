"""What the commands share: their exit codes, and value types for the options that several
commands take (argparse `type=`)."""

from __future__ import annotations

import argparse

EXIT_SUCCESS = 0      # done (a run: the tree returned SUCCESS; a check: nothing wrong)
EXIT_FAILURE = 1      # it ran and failed (a run's tree did not succeed, a camera gave no frame)
EXIT_BAD_INPUT = 2    # refused before anything moved: a bad file or option, said on stderr
EXIT_SIGINT = 130     # stopped by Ctrl-C (128 + SIGINT)
EXIT_SIGTERM = 143    # stopped by SIGTERM (128 + SIGTERM)


def seed(text: str) -> int:
    """A seed: a whole number, 0 or more (numpy's generators take no negative seed)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value
