"""The simulators' output folder rules, and their error type.

A simulator writes into a new folder, an empty one, or one that holds only a previous output
of the same simulator (re-running overwrites it, and frames beyond the new run's end are removed).
``meta.yaml`` is written last and removed first, so a folder without it is an interrupted run
(the dataset registry refuses it rather than reading its files as some other format).
"""

from __future__ import annotations

import re
from pathlib import Path

from flockmap.errors import FlockmapError


class SimulationError(FlockmapError):
    """The simulator cannot run with these settings or into this folder."""


def prepare_out_dir(out_dir: Path, ours: set[str]) -> None:
    """Create ``out_dir``, or refuse one holding anything but the names in ``ours`` (or temp files)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise SimulationError(f"{out_dir}: exists and is not a folder")
    if not out_dir.exists():
        out_dir.mkdir(parents=True)
        return
    foreign = [p.name for p in out_dir.iterdir() if p.name not in ours and not p.name.startswith(".")]
    if foreign:
        raise SimulationError(
            f"{out_dir}: folder holds files that are not simulator output ({', '.join(sorted(foreign)[:3])}"
            f"{', ...' if len(foreign) > 3 else ''}); pick an empty or new folder"
        )
    (out_dir / "meta.yaml").unlink(missing_ok=True)  # until the new run's is written, last


def remove_stale_frames(folder: Path, frames: int, pattern: re.Pattern) -> None:
    """Delete ``folder``'s files named like ``NNNNNN.ext`` (``pattern``) with an index >= ``frames``."""
    for p in folder.iterdir():
        if pattern.match(p.name) and int(p.name[:6]) >= frames:
            p.unlink()
