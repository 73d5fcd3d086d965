"""The house's layering (design.md): imports point only down, between the packages and
between the rooms of ``slam/``, with no import circle; the facade stays cheap to import."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("features", "sensors", "scenarios", "viz", "slam")
#: what each top-level package may import of the others
ALLOWED = {
    "features": set(),
    "sensors": {"features"},
    "scenarios": {"features", "sensors"},
    "viz": {"features"},
    "slam": {"features", "sensors", "scenarios", "viz"},
}
#: the floors of slam/, lowest first: a room imports only from its own floor or below, and
#: rooms that share a floor do not import each other
FLOORS = (
    ("slam.core",),
    ("slam.frontend", "slam.evaluation"),
    ("slam.backends",),
    ("slam.config",),
    ("slam.line_slam",),
    ("slam.pipeline", "slam.sources", "slam.io"),
    ("slam.jobs",),
    ("slam.cli",),
)


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_imports(path: Path, known: set[str]) -> set[str]:
    """Every project module ``path`` imports, at module level or inside functions: for ``from
    P import x``, the module ``P.x`` where there is one, else ``P`` (a package's own
    ``__init__`` runs for any of its modules, so it is no edge of its own)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.add(sub if sub in known else node.module)
    return {n for n in found if n in known}


def modules() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    known = {module_name(p) for p in files}
    return {module_name(p): project_imports(p, known) - {module_name(p)} for p in files}


def room(module: str) -> str | None:
    for floor in FLOORS:
        for r in floor:
            if module == r or module.startswith(r + "."):
                return r
    return None


def floor_of(r: str) -> int:
    return next(i for i, floor in enumerate(FLOORS) if r in floor)


def test_packages_import_only_down():
    bad = [
        (m, d)
        for m, deps in modules().items()
        for d in deps
        if d.split(".")[0] != m.split(".")[0] and d.split(".")[0] not in ALLOWED[m.split(".")[0]]
    ]
    assert bad == []


def test_the_rooms_of_slam_import_only_down():
    bad = []
    for m, deps in modules().items():
        if m == "slam":  # the facade names what the rooms define, on first use
            continue
        r = room(m)
        if not m.startswith("slam"):
            continue
        assert r is not None, f"{m} is in no room of FLOORS"
        for d in deps:
            if not d.startswith("slam") or d == "slam":
                continue
            s = room(d)
            if s != r and floor_of(s) >= floor_of(r):
                bad.append((m, d))
    assert bad == []


def test_no_import_circle():
    """Tarjan's strongly connected components of the module graph are all single modules."""
    graph = modules()
    index, low, stack, on_stack, circles = {}, {}, [], set(), []

    def visit(v, counter=[0]):  # noqa: B006  (the shared counter is the point)
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    sys.setrecursionlimit(10_000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert circles == []


def test_the_layering_test_sees_a_violation(tmp_path, monkeypatch):
    """The check itself: an upward import planted in a copy is reported."""
    fake = tmp_path / "slam" / "core"
    fake.mkdir(parents=True)
    (fake / "bad.py").write_text("from slam.cli import main\nfrom slam import config\n")
    found = project_imports(fake / "bad.py", {"slam", "slam.cli", "slam.config"})
    assert found == {"slam.cli", "slam.config"}
    assert floor_of(room("slam.cli")) > floor_of(room("slam.core.bad"))


def test_the_facade_is_cheap_and_complete():
    """``import slam`` loads none of the heavy libraries, and every name it offers resolves."""
    code = (
        "import sys, slam\n"
        "heavy = [m for m in ('gtsam', 'numba', 'rerun', 'scipy', 'matplotlib')\n"
        "         if m in sys.modules]\n"
        "assert not heavy, heavy\n"
        "import importlib\n"
        "for name in slam.__all__:\n"
        "    assert getattr(slam, name) is not None, name\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


def test_no_file_of_slam_is_over_600_lines():
    long = {
        str(p.relative_to(ROOT)): n
        for p in (ROOT / "slam").rglob("*.py")
        if (n := len(p.read_text().splitlines())) > 600
    }
    assert long == {}
