"""The README's library example runs as printed, on the simulator (its output goes to a temp folder)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_library_example_runs(tmp_path, monkeypatch, capsys):
    text = (ROOT / "README.md").read_text()
    block = re.search(r"<!-- library-example[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert block, "README.md lost its library example"
    code = block.group(1)
    assert len([line for line in code.splitlines() if line.strip()]) <= 13  # the promised ten-odd lines
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md:library-example", "exec"), {})
    out = capsys.readouterr().out
    poses, points = re.match(r"(\d+) poses, (\d+) map points", out).groups()
    assert int(poses) == 100 and int(points) > 10_000
    assert (tmp_path / "results" / "library" / "report.json").is_file()
    rows = (tmp_path / "results" / "library" / "trajectory_tum.txt").read_text().splitlines()
    assert len([r for r in rows if not r.startswith("#")]) == 100
