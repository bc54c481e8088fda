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
    # the panel may also draw a platform's prediction (rtctl.platform.predict: numpy and scipy;
    # rtctl.platform imports no panel, test_nothing_but_the_command_line_imports_the_panel)
    "panel": {"control", "runtime", "analysis", "platform"},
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


def _module_of(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _import_graph() -> dict[str, set[str]]:
    """Every module of ``rtctl`` and ``hal`` and the modules of the two it imports, anywhere in
    its body (a function's import closes a cycle as surely as the top's, once it runs):
    ``from a.b import c`` names ``a.b.c`` when that is a module, else ``a.b``; a relative
    import is resolved against the module's package."""
    files = {_module_of(p): p for d in (RTCTL, HAL) for p in d.rglob("*.py")}
    graph = {}
    for mod, path in files.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([base] if base else []))
                for a in node.names:
                    targets.add(f"{base}.{a.name}" if f"{base}.{a.name}" in files else base)
        graph[mod] = {t for t in targets if t in files and t != mod}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v), on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_is_seen_whole():
    """The graph below holds the imports that matter: plant's function-level import of hal.rig,
    experiment's of plant (a graph that missed either could not see the cycle they once made)."""
    g = _import_graph()
    assert "hal.rig" in g["rtctl.plant"] and "rtctl.plant" in g["rtctl.experiment"]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle_in_rtctl_or_hal():
    """No module of rtctl or hal imports, at any depth and in any function, a module that
    imports it back: plant.card_plant once imported rtctl.experiment, which imports plant (the
    caller now loads the experiment and hands it in)."""
    assert _cycles(_import_graph()) == []
