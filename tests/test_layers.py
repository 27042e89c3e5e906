"""Which way imports go: each package of flockmap imports only the layers below it.

The layers (docs/ARCHITECTURE.md draws them): the library (errors, geometry, io, registration,
fusion, mapping) never imports the application (config and up); the mappers never import the
batch pipeline, the experiments or the CLI. Parsed from the source, imports inside functions too
(only ``if TYPE_CHECKING:`` blocks are left out: they name types, they load nothing).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: bottom first; a package may import its own layer's members only when they are the same package
LAYERS = [
    {"errors", "ranges"},
    {"geometry"},
    {"io"},
    {"registration", "fusion"},
    {"mapping"},
    {"config"},
    {"datasets", "simulator", "evaluation"},
    {"export", "baselines"},
    {"mappers"},
    {"pipeline"},
    {"experiments", "bench"},
    {"sweep"},  # flockmap sweep: tasks of the experiments' systems on an engine
    {"commands"},
    {"cli"},
]
LEVEL = {name: k for k, layer in enumerate(LAYERS) for name in layer}
FOLDERS = {"registration": "registration", "mapping": "mapping", "fusion": "fusion"}


def _package_of_file(path: Path) -> str | None:
    rel = path.relative_to(ROOT)
    if rel.parts[0] in FOLDERS:
        return rel.parts[0]
    if rel.parts[0] == "app":
        inner = rel.parts[1:]
        return inner[0] if len(inner) > 1 else (None if inner[0] == "__init__.py" else inner[0][:-3])
    return None


def _imported_packages(tree: ast.AST) -> set[str]:
    """Packages imported at run time (``if TYPE_CHECKING:`` blocks only name types for checkers)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            node.body = []
    out = set()
    for node in ast.walk(tree):
        names = [node.module] if isinstance(node, ast.ImportFrom) and node.module else \
            [a.name for a in node.names] if isinstance(node, ast.Import) else []
        for name in names:
            parts = name.split(".")
            if parts[0] == "flockmap" and len(parts) > 1:
                out.add(parts[1])
    return out


def test_every_package_has_a_layer():
    packages = {_package_of_file(p) for folder in ("app", *FOLDERS) for p in (ROOT / folder).rglob("*.py")}
    assert packages - {None} <= set(LEVEL), sorted(packages - {None} - set(LEVEL))


def test_imports_only_go_down():
    upward = []
    for folder in ("app", *FOLDERS):
        for path in (ROOT / folder).rglob("*.py"):
            pkg = _package_of_file(path)
            if pkg is None:
                continue
            for target in _imported_packages(ast.parse(path.read_text())) - {pkg}:
                if target in LEVEL and LEVEL[target] >= LEVEL[pkg]:
                    upward.append(f"{path.relative_to(ROOT)}: {pkg} imports {target}")
    assert not upward, "\n".join(sorted(upward))
