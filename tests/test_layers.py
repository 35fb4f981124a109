"""The package's import structure: layers from the bottom, no package imports a higher one, and no
import circle between modules (lazy imports inside functions included)."""

from __future__ import annotations

import ast
from pathlib import Path

import povl

SOURCE = Path(povl.__file__).parent
LAYERS: tuple[tuple[str, ...], ...] = (
    ("errors", "atomic", "defaults", "trackops", "executor", "threads"),
    ("data",),
    ("road",),
    ("features", "sim"),
    ("models",),
    ("train", "online", "eval"),
    ("plan",),
    ("closed_loop",),
    ("study",),
    ("view",),
    ("demo", "report"),
    ("cli", "__main__", "__init__"),
)
LAYER_OF = {name: level for level, names in enumerate(LAYERS) for name in names}


def module_name(path: Path) -> str:
    parts = path.relative_to(SOURCE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path) -> set[str]:
    """Every ``povl`` module ``path`` imports, at module level or inside functions."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name.startswith("povl")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and node.module.startswith("povl"):
            found.add(node.module)
            # ``from povl.x import y`` may import the module povl.x.y
            found |= {f"{node.module}.{alias.name}" for alias in node.names}
    return found


def modules() -> dict[str, Path]:
    return {module_name(path): path for path in SOURCE.rglob("*.py")}


def top_package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_every_package_has_a_layer() -> None:
    unplaced = sorted({top_package(m) for m in modules()} - set(LAYER_OF))
    assert not unplaced, f"packages without a layer: {unplaced}"


def test_no_package_imports_a_higher_layer() -> None:
    known = modules()
    wrong = []
    for name, path in known.items():
        if name == "povl":  # the package's own __init__ re-exports
            continue
        own = LAYER_OF[top_package(name)]
        for imported in imports_of(path):
            if imported in known and imported != "povl" and LAYER_OF[top_package(imported)] > own:
                wrong.append(f"{name} -> {imported}")
    assert not wrong, "imports of a higher layer:\n" + "\n".join(sorted(wrong))


def test_no_import_circle_between_modules() -> None:
    known = modules()
    graph = {name: sorted(m for m in imports_of(path) if m in known and m != name and m != "povl")
             for name, path in known.items()}
    # a package's __init__ importing its own modules is not a circle through them
    for name in graph:
        graph[name] = [m for m in graph[name] if not (known[name].name == "__init__.py" and m.startswith(name + "."))]
    state: dict[str, int] = {}
    circles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in graph[node]:
            target = nxt
            if known[target].name == "__init__.py":
                continue  # importing a package's public names: its modules are checked themselves
            if state.get(target) == 1:
                circles.append([*path[path.index(target):], target] if target in path else [node, target])
            elif target not in state:
                visit(target, [*path, target])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert not circles, "import circles:\n" + "\n".join(" -> ".join(c) for c in circles)


def test_the_planner_imports_nothing_of_the_closed_loop() -> None:
    known = modules()
    for name, path in known.items():
        if name.startswith("povl.plan"):
            above = [m for m in imports_of(path) if m.startswith(("povl.closed_loop", "povl.study"))]
            assert not above, f"{name} imports {above}"
