"""Reading the TOML files a user writes (formations, cell files, parameters, colour ranges,
calibration events): the one place for why such a file cannot be read or parsed.

Each loader turns a `TomlFileError` into its own error, naming the file; the reason is
worded for the person who wrote the file. A byte-order mark (some editors write one) is no
error. Besides TOML syntax, Python's parser can fail in ways that are not `TOMLDecodeError`:
nesting deeper than the interpreter's recursion limit (`RecursionError`) and integers of more
than 4300 digits (`ValueError`); both are refused here as what they are.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any


class TomlFileError(ValueError):
    """Why a TOML file cannot be used (the reason, without the file's name)."""


def read_text(path: str | Path) -> str:
    """The file's text (UTF-8, a byte-order mark dropped); raises TomlFileError."""
    try:
        return Path(path).read_text(encoding="utf-8-sig")
    except FileNotFoundError as exc:
        raise TomlFileError("file not found") from exc
    except IsADirectoryError as exc:
        raise TomlFileError("is a directory") from exc
    except OSError as exc:
        raise TomlFileError(f"cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise TomlFileError(f"cannot read: not UTF-8 text ({exc.reason} at byte "
                            f"{exc.start})") from exc


def parse(text: str) -> dict[str, Any]:
    """The TOML document as a dict; raises TomlFileError."""
    try:
        return tomllib.loads(text.removeprefix("\ufeff"))
    except tomllib.TOMLDecodeError as exc:
        raise TomlFileError(f"TOML syntax error: {exc}") from exc
    except RecursionError as exc:
        raise TomlFileError("TOML nested too deeply (arrays or tables within one another)") \
            from exc
    except ValueError as exc:     # an integer past Python's 4300-digit conversion limit
        raise TomlFileError(f"TOML value out of range: {exc}") from exc


def load(path: str | Path) -> tuple[str, dict[str, Any]]:
    """The file's text and its TOML document; raises TomlFileError."""
    text = read_text(path)
    return text, parse(text)
