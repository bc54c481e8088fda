"""The layering of STYLE.md: ``hal`` imports nothing of rtctl, and inside rtctl every import
points down: commands -> analysis -> runtime -> control -> base (units, errors) -> hal. The
front panel (``rtctl/panel/``) is a room above analysis that nothing imports but the command
line: the daemon never maps Bokeh."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HAL = ROOT / "hal"
RTCTL = ROOT / "rtctl"
BASE = {"rtctl.units", "rtctl.errors", "rtctl"}   # 'rtctl' itself: the package's __version__

# What each room may import from rtctl (besides itself and the base modules).
ALLOWED = {
    "control": set(),
    "runtime": {"control"},
    "analysis": {"control", "runtime"},
    "panel": {"control", "runtime", "analysis"},
}


def _imports(path: Path) -> list[str]:
    """Every module an import statement in ``path`` names (also inside functions)."""
    names = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
    return names


def test_hal_imports_nothing_from_rtctl():
    offenders = []
    for path in sorted(HAL.rglob("*.py")):
        offenders += [f"{path.name}: {n}" for n in _imports(path) if n == "rtctl" or n.startswith("rtctl.")]
    assert HAL.is_dir() and list(HAL.glob("*.py")), "hal package not found"
    assert offenders == []


@pytest.mark.parametrize("room", sorted(ALLOWED))
def test_rooms_import_only_downwards(room):
    files = sorted((RTCTL / room).glob("*.py"))
    assert len(files) > 1, f"rtctl/{room}/ holds no modules"
    offenders = []
    for path in files:
        for name in _imports(path):
            if not (name == "rtctl" or name.startswith("rtctl.")) or name in BASE:
                continue
            target = name.split(".")[1]
            if target != room and target not in ALLOWED[room]:
                offenders.append(f"rtctl/{room}/{path.name} imports {name}")
    assert offenders == []


def test_base_modules_import_only_hal():
    for mod in ("units", "errors"):
        bad = [n for n in _imports(RTCTL / f"{mod}.py") if n.startswith("rtctl")]
        assert bad == [], f"rtctl/{mod}.py must import nothing of rtctl, imports {bad}"


def test_nothing_but_the_command_line_imports_the_panel():
    offenders = []
    for path in sorted(RTCTL.rglob("*.py")):
        if path.parent.name == "panel" or path == RTCTL / "cli.py":
            continue
        offenders += [f"{path.relative_to(ROOT)}: {n}" for n in _imports(path)
                      if n == "rtctl.panel" or n.startswith("rtctl.panel.") or n.split(".")[0] in ("bokeh", "tornado")]
    assert offenders == []
