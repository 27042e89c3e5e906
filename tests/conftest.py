"""Shared fixtures: where the real data lives, and a skip when it is absent."""

from __future__ import annotations

from pathlib import Path

import pytest

from flockmap.datasets.paths import shared_data_root


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = shared_data_root()
    if root is None:
        pytest.skip("real data not found: set FLOCKMAP_DATA or place it at ../shared/data")
    return root


def require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data file missing: {path}")
    return path


def simulate_motion_distorted(tmp_path_factory, frames: int) -> Path:
    """``flockmap simulate --size 50 --seed 3 --frames N --motion-distortion`` into a fresh folder."""
    from flockmap.cli import main

    out = tmp_path_factory.mktemp("md") / "sim"
    assert main(["simulate", "--size", "50", "--seed", "3", "--frames", str(frames), "--motion-distortion",
                 "--out", str(out), "--no-progress"]) == 0
    return out
