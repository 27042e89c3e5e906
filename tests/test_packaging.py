"""The wheel: one import name (``flockmap``), every module and the packaged defaults inside it.

The repository's top-level folders (``app/``, ``registration/``, ...) are the user's layout, not
import names; ``pip install .`` must put only ``flockmap`` into site-packages.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"app": "flockmap", "registration": "flockmap/registration", "mapping": "flockmap/mapping",
           "fusion": "flockmap/fusion", "assets": "flockmap/assets"}


def test_wheel_holds_one_namespace_and_every_module(tmp_path):
    # build from a copy: setuptools' build/ folder in the checkout would keep stale modules
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for folder in FOLDERS:
        shutil.copytree(ROOT / folder, src / folder, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(tmp_path)], check=True, cwd=tmp_path)
    (wheel,) = tmp_path.glob("flockmap-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    assert tops == {"flockmap"}, tops
    expected = set()
    for folder, package in FOLDERS.items():
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in (".py", ".yaml") and "__pycache__" not in path.parts:
                if folder == "app" and path.relative_to(ROOT / folder).parts[0] in FOLDERS:
                    continue
                expected.add(f"{package}/{path.relative_to(ROOT / folder).as_posix()}")
    missing = sorted(expected - names)
    assert not missing, f"not in the wheel: {missing}"
    extra = sorted(n for n in names - expected if n.endswith((".py", ".yaml")))
    assert not extra, f"in the wheel but not in the source: {extra}"
    assert "flockmap/assets/default.yaml" in names
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "flockmap = flockmap.cli:main" in zipfile.ZipFile(wheel).read(entry).decode()
