"""Reading a dataset's small text files with one-line errors that name them."""

from __future__ import annotations

from pathlib import Path

from flockmap.errors import DatasetError


def read_text_file(path: Path) -> str:
    """The text of a file, or a one-line DatasetError naming it."""
    if not path.is_file():
        raise DatasetError(f"{path}: no such file" if not path.exists() else f"{path}: not a regular file")
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
