"""The package's shape: every import points down the layers, and no modules import each other in a circle.

cli and experiments -> handlers and pipelines -> backends -> coordinator -> store, queue ->
scene -> geometry and the ground utilities. Lazy imports inside functions count as imports.
pybullet, torch, open3d and bpy are imported only by their backends (and what runs them).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "factory"

# (module prefix, rank): a module may import modules of its own rank or lower. Longest prefix wins.
LAYERS: tuple[tuple[str, int], ...] = (
    ("factory.errors", 0), ("factory.metrics", 0), ("factory.sheet", 0), ("factory.geometry", 0),
    ("factory.scene", 1),
    ("factory.store", 2), ("factory.queue", 2),
    ("factory.pipelines.base", 3), ("factory.coordinator", 3),
    ("factory.backends", 4),
    ("factory.handlers", 5), ("factory.pipelines", 5),
    ("factory.experiments", 6),
    ("factory.cli", 7),
    ("factory", 0),  # the package itself: its version
)
# heavy native libraries and the only layers that may import them
# (open3d also decimates render meshes when a model is prepared, lazily, in scene.meshes)
NATIVE = {"pybullet": ("factory.backends.physics", "factory.backends.render"),
          "torch": ("factory.backends.detector",), "torchvision": ("factory.backends.detector",),
          "open3d": ("factory.backends.register", "factory.scene.meshes"), "bpy": ("factory.backends.render",)}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports_of(path: Path, name: str, known: set[str]) -> set[str]:
    """The project modules (and native libraries) a module imports, lazily or not."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in known)
    out = {m for m in found if m in known and m != name}
    out |= {m.split(".")[0] for m in found if m.split(".")[0] in NATIVE}
    return out


def rank(name: str) -> int:
    return max((p for p in LAYERS if name == p[0] or name.startswith(p[0] + ".")), key=lambda p: len(p[0]))[1]


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {name: imports_of(path, name, set(mods)) for name, path in mods.items()}


def test_no_module_imports_upward() -> None:
    upward = [f"{a} (layer {rank(a)}) imports {b} (layer {rank(b)})"
              for a, deps in graph().items() for b in sorted(deps) if b.startswith("factory") and rank(b) > rank(a)]
    assert not upward, "\n".join(upward)


def test_native_libraries_stay_in_their_backends() -> None:
    wrong = [f"{a} imports {lib}" for a, deps in graph().items() for lib in sorted(deps & set(NATIVE))
             if not a.startswith(NATIVE[lib]) and not a.startswith(("factory.handlers", "factory.experiments", "factory.cli"))]
    assert not wrong, "\n".join(wrong)


def test_no_import_circles() -> None:
    g = {a: {b for b in deps if b.startswith("factory")} for a, deps in graph().items()}
    # a package's __init__ and its own modules are one unit only when the __init__ re-exports them
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in g.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    assert not circles, "import circles: " + "; ".join(" <-> ".join(c) for c in circles)


def test_the_check_sees_an_upward_import(tmp_path: Path) -> None:
    """The checker itself: a geometry module that imports the CLI is an upward import."""
    probe = tmp_path / "probe.py"
    probe.write_text("from factory.cli import main\nimport torch\n")
    deps = imports_of(probe, "factory.geometry.probe", set(modules()))
    assert "factory.cli" in deps and "torch" in deps
    assert rank("factory.cli") > rank("factory.geometry.probe")


def test_every_module_says_what_it_is_for() -> None:
    missing = [name for name, path in modules().items() if not ast.get_docstring(ast.parse(path.read_text()))]
    assert not missing, "modules without a docstring: " + ", ".join(missing)


def closure(start: str, g: dict[str, set[str]]) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(g.get(m, ()))
    return seen


def test_workers_load_only_their_own_engines() -> None:
    """A train or register worker never loads pybullet, nor a simulate or render worker torch;
    the coordinator loads neither (lazy imports counted: an upper bound)."""
    g = graph()
    wrong = {
        "factory.handlers.train": {"pybullet", "open3d"},
        "factory.handlers.register": {"pybullet"},
        "factory.handlers.simulate": {"torch", "torchvision"},
        "factory.handlers.render": {"torch", "torchvision"},
        "factory.coordinator.core": {"pybullet", "torch", "torchvision"},  # open3d: scene.meshes, see NATIVE
        "factory.queue.worker": {"pybullet", "torch", "torchvision", "open3d"},
    }
    found = {m: sorted(closure(m, g) & libs) for m, libs in wrong.items() if closure(m, g) & libs}
    assert not found, found
