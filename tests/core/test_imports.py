"""The import rules of the package, read from the source (imports inside functions count).

- no cycle among the package's modules: a function-level import that hides a cycle is
  still one;
- layers go down only: core < scene < operators < panels (the root ``__init__`` above all);
- every import of the package's own modules is relative (Blender imports the package as
  ``bl_ext.<repo>.<id>``, where ``core`` means nothing), and it imports nothing of the
  repository outside it (``batch/``, ``dev/``, the entry points, the tests: not shipped);
- inside ``core`` each part imports only the parts below it (``CORE_PARTS``), and the shared
  modules at its top (camera, device, files, meshfile, weights) import no part;
- the entry points in ``scripts/`` and ``bench/`` never import each other: what they share
  lives in the package, in ``batch/`` or in ``dev/``.

The checker is tested on a small tree of its own first, so the rules cannot pass for want
of finding anything.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LAYERS = ("core", "scene", "operators", "panels")
# The parts of core, each with the parts it may import (the shared top modules: always).
CORE_PARTS = {
    "vector": set(),
    "gaussians": set(),
    "guidance": {"vector", "gaussians"},
    "visibility": {"vector", "gaussians", "guidance"},
    "training": {"vector", "gaussians", "guidance", "visibility"},
}
ENTRY_POINTS = ("scripts", "bench")
# The repository's own top-level names: an absolute import of one inside the package breaks it.
OWN = LAYERS + ("batch", "dev", "tests") + ENTRY_POINTS


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def package_files(root: Path) -> list[Path]:
    return [root / "__init__.py"] + sorted(p for layer in LAYERS for p in (root / layer).rglob("*.py"))


def imports(root: Path) -> tuple[dict[str, set[tuple[str, int]]], list[str]]:
    """(module -> {(imported module, line)}, absolute imports of the package's own modules).

    ``from .x import y`` counts as an import of ``x.y`` when that is a module, else of ``x``;
    every ``import``/``from`` statement counts, wherever it sits."""
    files = package_files(root)
    names = {module_name(p, root) for p in files}
    graph: dict[str, set[tuple[str, int]]] = {name: set() for name in names}
    absolute = []
    for path in files:
        name = module_name(path, root)
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        package = [p for p in package if p]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                absolute += [f"{name}:{node.lineno} import {a.name}" for a in node.names
                             if a.name.split(".")[0] in OWN]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                if (node.module or "").split(".")[0] in OWN:
                    absolute.append(f"{name}:{node.lineno} from {node.module}")
            elif isinstance(node, ast.ImportFrom):
                base = package[:len(package) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
                for alias in node.names:
                    sub = f"{target}.{alias.name}".strip(".")
                    graph[name].add((sub if sub in names else target, node.lineno))
    return graph, absolute


def cycles(graph: dict[str, set[tuple[str, int]]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), sorted."""
    adjacency = {m: sorted({t for t, _ in edges if t in graph and t != m}) for m, edges in graph.items()}
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in adjacency[v]:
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
                found.append(sorted(component))

    for v in sorted(adjacency):
        if v not in index:
            visit(v)
    return sorted(found)


def layer_breaks(graph: dict[str, set[tuple[str, int]]]) -> list[str]:
    """Imports from a lower layer into a higher one (the root package ranks above all)."""
    rank = {layer: i for i, layer in enumerate(LAYERS)}
    rank[""] = len(LAYERS)
    out = []
    for module, edges in graph.items():
        for target, line in edges:
            if rank[target.split(".")[0]] > rank[module.split(".")[0]]:
                out.append(f"{module}:{line} imports {target}")
    return sorted(out)


def core_part(module: str) -> str | None:
    """``core.vector.paths`` -> "vector"; a shared module of core -> ""; outside core -> None."""
    parts = module.split(".")
    if parts[0] != "core":
        return None
    return parts[1] if len(parts) > 1 and parts[1] in CORE_PARTS else ""


def part_breaks(graph: dict[str, set[tuple[str, int]]]) -> list[str]:
    """Imports inside core from one part into another it may not import."""
    out = []
    for module, edges in graph.items():
        source = core_part(module)
        for target, line in edges:
            part = core_part(target)
            if source is None or part in (None, "", source):
                continue
            if part not in CORE_PARTS.get(source, set()):
                out.append(f"{module}:{line} imports {target}")
    return sorted(out)


def entry_point_imports(root: Path) -> list[str]:
    """Imports in ``scripts/`` or ``bench/`` of a module of the other folder (or of its
    own: an entry point is no library), by package name or as a sibling on sys.path. A
    package at the root (``batch``) is the package: the entry points put the root first."""
    siblings = {folder: {p.stem for p in (root / folder).glob("*.py")} for folder in ENTRY_POINTS}
    out = []
    for folder in ENTRY_POINTS:
        for path in sorted((root / folder).glob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
                else:
                    continue
                for name in names:
                    first = name.split(".")[0]
                    if (root / first / "__init__.py").is_file() and first not in ENTRY_POINTS:
                        continue
                    if first in ENTRY_POINTS or any(first in siblings[f] for f in ENTRY_POINTS):
                        out.append(f"{folder}/{path.name}:{node.lineno} imports {name}")
                        break
    return sorted(out)


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in {"__init__.py": "", **{f"{layer}/__init__.py": "" for layer in LAYERS}, **files}.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text, encoding="utf-8")


def test_the_checker_finds_a_hidden_cycle_a_layer_break_and_an_absolute_import(tmp_path):
    _write(tmp_path, {
        "core/a.py": "from .b import thing\n",
        "core/b.py": "def thing():\n    from . import a\n    return a\n",
        "scene/low.py": "def f():\n    from ..operators import high\n\n\nfrom dev.meshes import suzanne\n",
        "operators/high.py": "from ..scene import low\nfrom core import a\n",
        "panels/top.py": "from ..operators.high import x\nfrom ..core import b\n",
    })
    graph, absolute = imports(tmp_path)
    assert graph["core.a"] == {("core.b", 1)}
    assert cycles(graph) == [["core.a", "core.b"], ["operators.high", "scene.low"]]
    assert layer_breaks(graph) == ["scene.low:2 imports operators.high"]
    assert absolute == ["operators.high:2 from core", "scene.low:5 from dev.meshes"]


def test_the_checker_finds_a_part_importing_one_above_it_and_an_entry_point_importing_another(tmp_path):
    _write(tmp_path, {
        **{f"core/{part}/__init__.py": "" for part in CORE_PARTS},
        "core/camera.py": "from .vector import paths\n",
        "core/vector/paths.py": "from ..camera import Camera\n",
        "core/vector/svg.py": "def f():\n    from ..training import trainer\n",
        "core/guidance/mesh.py": "from ..vector.paths import VectorArt\nfrom ..visibility import field\n",
        "core/visibility/field.py": "",
        "core/training/trainer.py": "from ..visibility import field\n",
        "scripts/demo.py": "from core.camera import Camera\n",
        "scripts/extra.py": "import demo\n",
        "bench/quality.py": "from scripts.demo import main\nfrom bench import lineart\n",
        "bench/lineart.py": "from dev.lineart import add_lineart\n",
        "bench/batch.py": "from batch import cli\n",  # the package at the root, not scripts/batch.py
        "scripts/batch.py": "from batch.cli import main\n",
        "batch/__init__.py": "",
    })
    graph, _ = imports(tmp_path)
    assert part_breaks(graph) == ["core.camera:1 imports core.vector.paths", "core.guidance.mesh:2 imports core.visibility.field",
                                  "core.vector.svg:2 imports core.training.trainer"]
    assert entry_point_imports(tmp_path) == ["bench/quality.py:1 imports scripts.demo", "bench/quality.py:2 imports bench",
                                             "scripts/extra.py:1 imports demo"]


def test_no_import_cycle_in_the_package():
    graph, _ = imports(ROOT)
    assert {"", "core.guidance.mesh", "scene.read", "operators.generate", "panels.main"} <= set(graph)
    assert cycles(graph) == []


def test_layers_only_import_downwards():
    graph, _ = imports(ROOT)
    assert layer_breaks(graph) == []


def test_the_package_imports_itself_relatively():
    _, absolute = imports(ROOT)
    assert absolute == []


def test_each_part_of_core_imports_only_the_parts_below_it():
    graph, _ = imports(ROOT)
    assert {core_part(m) for m in graph} >= {"", *CORE_PARTS}  # every part is there to be checked
    assert part_breaks(graph) == []


def test_scripts_and_benchmarks_import_the_package_not_each_other():
    assert entry_point_imports(ROOT) == []
