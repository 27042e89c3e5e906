"""Where the shared real data lives: ``$FLOCKMAP_DATA``, else ``../shared/data`` beside the checkout."""

from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[2]  # the checkout (an editable install); cwd is the fallback


def shared_data_root() -> Path | None:
    """The data folder, or None when it is absent (callers fall back or skip, and say so)."""
    env = os.environ.get("FLOCKMAP_DATA")
    candidates = ([Path(env)] if env else []) + [PROJECT_ROOT.parent / "shared" / "data", Path.cwd().parent / "shared" / "data"]
    return next((c for c in candidates if c.is_dir()), None)
