"""A results folder always holds one run's files, and a failed run loses nothing.

``results_folder(out, inputs)`` is how every command that writes a results folder uses it:

1. **Checked before any work:** ``out`` must not be a file, sit under a file, be unwritable, or
   lie inside one of the command's inputs (results would mix with the data, and ``run D --out
   D`` would read its own ``map.ply`` as a scan next time). A folder holding files flockmap did
   not write is refused, never overwritten.
2. **Staged by moving the previous run aside:** an earlier run's folder is renamed to the hidden
   sibling ``.NAME.previous`` and the command writes into a fresh ``out``. On success the previous
   run is deleted; on an error or an interrupt (Ctrl-C, SIGTERM) the partial new folder is removed
   and the previous one put back, as it was.
3. **Marked complete last:** ``.flockmap-results`` is written after everything else, so a folder
   without it was cut short (a killed process); the next run into it restores the previous
   complete run first, if one was set aside.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

from flockmap.errors import OutputError

MARKER = ".flockmap-results"


def _previous(out: Path) -> Path:
    return out.with_name(f".{out.name}.previous")


def _written_by_flockmap(folder: Path) -> bool:
    """The marker, or (results from before the marker) the resolved ``config.yaml`` every run writes."""
    return (folder / MARKER).is_file() or (folder / "config.yaml").is_file()


def check_output_folder(out: str | Path, inputs: Iterable[str | Path | None] = ()) -> Path:
    """Refuse, with one line naming ``out``, a results folder that cannot or must not be written."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    existing = next(p for p in (out.absolute(), *out.absolute().parents) if p.exists())
    if not existing.is_dir():
        raise OutputError(f"{out}: {existing} is a file, so nothing can be written under it")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as exc:
        raise OutputError(f"{out}: cannot write in {existing} ({exc.strerror or exc})") from None
    resolved = out.resolve()
    for inp in inputs:
        if inp is None:
            continue
        src = Path(inp).resolve()
        if src.is_dir() and (resolved == src or src in resolved.parents):
            raise OutputError(f"{out}: lies inside the input {inp}; write the results elsewhere")
    if out.is_dir() and any(out.iterdir()) and not _written_by_flockmap(out):
        names = sorted(p.name for p in out.iterdir())
        raise OutputError(f"{out}: holds files flockmap did not write ({', '.join(names[:3])}"
                          f"{', ...' if len(names) > 3 else ''}); pick an empty or new folder")
    return out


@contextmanager
def results_folder(out: str | Path, inputs: Iterable[str | Path | None] = (), what: str = "flockmap") -> Iterator[Path]:
    """Yield ``out``, empty, for one run's files; see the module docstring."""
    out = check_output_folder(out, inputs)
    previous = _previous(out)
    if previous.is_dir():  # left by a killed run
        if out.is_dir() and not (out / MARKER).is_file():
            shutil.rmtree(out)  # that run's partial output: the set-aside run is the last complete one
            os.replace(previous, out)
        else:
            shutil.rmtree(previous)
    moved = False
    if out.is_dir() and any(out.iterdir()):
        os.replace(out, previous)
        moved = True
    out.mkdir(parents=True, exist_ok=True)
    try:
        yield out
        (out / MARKER).write_text(f"{what}\n")
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        if moved:
            os.replace(previous, out)
        raise
    if moved:
        shutil.rmtree(previous, ignore_errors=True)
