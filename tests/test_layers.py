"""The package's import graph points downward only, and only cli/ and viewer/ draw (rich, typer, viser).

viewer/ is a layer above mvsrecon/, beside cli/: it may import everything of mvsrecon, mvsrecon
never imports it, and it never imports cli/ (cli/ imports it for `view` and `--view`)."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "mvsrecon"
VIEWER = PKG.parent / "viewer"
DRAWING = ("rich", "typer", "cli", "viewer", "viser")

# each layer may import itself and the layers before it in this list
LAYERS = [
    {"errors", "config", "utils", "__init__"},
    {"io", "geometry", "stage"},
    {"sfm"},
    {"scene"},
    {"model"},
    {"depth"},
    {"fusion"},
    {"synthetic", "eval", "train", "mesh", "preview"},
    {"pipeline"},
]
RANK = {name: k for k, layer in enumerate(LAYERS) for name in layer}


def _imports(path: Path) -> list[tuple[str, int]]:
    """(top-level mvsrecon module or package, line) of every import in ``path``, and the drawing
    libraries as 'rich' / 'typer'."""
    tree = ast.parse(path.read_text())
    pkg_parts = path.relative_to(PKG.parent).with_suffix("").parts[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = list(pkg_parts[: len(pkg_parts) - node.level + 1])
                mod = ".".join(base + ([node.module] if node.module else []))
                names = [mod] if node.module else [f"{mod}.{a.name}" for a in node.names]
            else:
                names = [node.module or ""]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] in DRAWING:
                found.append((parts[0], node.lineno))
            elif parts[0] == "mvsrecon" and len(parts) > 1:
                found.append((parts[1], node.lineno))
    return found


def _layer_of(path: Path) -> str:
    rel = path.relative_to(PKG).parts
    return rel[0].removesuffix(".py")


@pytest.mark.parametrize("path", sorted(PKG.rglob("*.py")), ids=lambda p: str(p.relative_to(PKG)))
def test_no_upward_imports_and_no_drawing(path):
    own = _layer_of(path)
    bad = []
    for target, line in _imports(path):
        if target in DRAWING:
            bad.append(f"line {line}: imports {target} (only cli/ and viewer/ draw)")
        elif target in RANK and RANK[target] > RANK[own]:
            bad.append(f"line {line}: {own} imports the higher layer {target}")
    assert not bad, "\n".join(bad)


def test_every_module_has_a_layer():
    tops = {_layer_of(p) for p in PKG.rglob("*.py")}
    assert tops <= set(RANK), f"modules without a layer in LAYERS: {sorted(tops - set(RANK))}"


@pytest.mark.parametrize("path", sorted(VIEWER.rglob("*.py")), ids=lambda p: str(p.relative_to(VIEWER.parent)))
def test_the_viewer_imports_no_command_line(path):
    bad = [f"line {line}: imports {target}" for target, line in _imports(path) if target in ("cli", "typer")]
    assert not bad, "\n".join(bad)
