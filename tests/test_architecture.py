"""The layout rules of the package, checked on its source (no Blender, no imports run).

- no import cycle inside ``shapenetcoco/`` (imports inside functions count too);
- the layers of docs/architecture.md: a module imports only its own package and packages
  on lower layers, so no two packages import each other;
- the Blender worker imports only the job schema and the EXR reader of the package;
- only ``shapenetcoco/model/`` and the CLI import the optional reference model;
- the package never imports bpy; Blender code lives in ``blender_scripts/``;
- no module over 500 lines unless its docstring says why ("long because");
- the one import that runs up the layers: the package's ``__init__`` re-exports the public
  reading API (``shapenetcoco.open_dataset``) from a module-level ``__getattr__`` (PEP 562),
  so nothing is imported until a user asks for it (:data:`FACADE`).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "shapenetcoco"
MAX_LINES = 500
#: What ``shapenetcoco/__init__.py``'s lazy ``__getattr__`` may import: the public reading API.
FACADE = {"shapenetcoco.dataset.reader"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in PACKAGE.rglob("*.py")}


def imported(path: Path, name: str, known: set[str]) -> set[str]:
    """Package modules that ``path`` (module ``name``) imports anywhere in its body."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    tree = ast.parse(path.read_text())
    if name == "shapenetcoco":  # the lazy facade is checked on its own (test_the_facade_is_lazy)
        tree.body = [n for n in tree.body if not (isinstance(n, ast.FunctionDef) and n.name == "__getattr__")]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            # "from . import x" and "from .pkg import mod" name modules; "from .mod import f" names mod
            targets = [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in known else prefix for a in node.names]
        else:
            continue
        found |= {t for t in targets if t in known and t != name}
    return found


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imported(path, name, known) for name, path in mods.items()}


def test_no_import_cycle():
    edges = graph()
    state: dict[str, int] = {}
    cycles = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt] if nxt in stack else [node, nxt])
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_the_walk_sees_imports():
    """The checker itself: it must find edges we know exist (so an empty graph cannot pass)."""
    edges = graph()
    assert "shapenetcoco.dataset.contract" in edges["shapenetcoco.pipeline.composite"]
    assert "shapenetcoco.pipeline.build" in edges["shapenetcoco.pipeline.executors"]
    assert "shapenetcoco.geometry.dlt" in edges["shapenetcoco.verify.geometry"]
    assert "shapenetcoco.dataset.out" in edges["shapenetcoco.dataset.merge"]


ARCHITECTURE = ROOT / "docs" / "architecture.md"


def layers() -> dict[str, int]:
    """unit -> layer, from the table under docs/architecture.md's "## Layers" heading; a unit
    is a package of ``shapenetcoco/`` or a module directly in it (``__init__``: the package's own)."""
    text = ARCHITECTURE.read_text().split("## Layers", 1)[1].split("\n## ", 1)[0]
    table = {}
    for line in text.splitlines():
        row = re.match(r"^\|\s*(\d+)\s*\|(.*)\|\s*$", line)
        if row:
            for unit in re.findall(r"`([^`]+)`", row.group(2)):
                table[unit] = int(row.group(1))
    return table


def unit_of(module: str) -> str:
    parts = module.split(".")
    return "__init__" if len(parts) == 1 else parts[1]


def test_every_unit_has_a_layer():
    table = layers()
    assert len(table) >= 10, table  # the table was read
    units = {unit_of(m) for m in modules()}
    assert units - set(table) == set(), f"not in docs/architecture.md's Layers table: {sorted(units - set(table))}"
    assert set(table) - units == set(), f"in the Layers table but not in the package: {sorted(set(table) - units)}"


def test_imports_only_run_down_the_layers():
    table = layers()
    wrong = sorted(f"{a} (layer {table[unit_of(a)]}) imports {b} (layer {table[unit_of(b)]})"
                   for a, targets in graph().items() for b in targets
                   if unit_of(a) != unit_of(b) and table[unit_of(b)] >= table[unit_of(a)])
    assert not wrong, "imports that do not run down the layers of docs/architecture.md:\n" + "\n".join(wrong)


def test_no_two_packages_import_each_other():
    """Between packages, in either direction and through any module."""
    edges: dict[str, set[str]] = {}
    for a, targets in graph().items():
        for b in targets:
            if unit_of(a) != unit_of(b):
                edges.setdefault(unit_of(a), set()).add(unit_of(b))

    def reaches(start: str, goal: str) -> bool:
        seen, todo = set(), [start]
        while todo:
            node = todo.pop()
            for nxt in edges.get(node, ()):
                if nxt == goal:
                    return True
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return False

    assert edges, "no edges between packages: the walk is broken"
    loops = sorted((a, b) for a in edges for b in edges[a] if reaches(b, a))
    assert not loops, f"packages that import each other: {loops}"


def test_the_worker_imports_only_the_job_and_the_exr_reader():
    """blender_scripts/ runs inside Blender: it may import the job schema and the EXR reader
    (standard library, numpy, OpenEXR), nothing else of the package."""
    allowed = {"shapenetcoco.pipeline.job", "shapenetcoco.dataset.exr"}
    found = set()
    for path in (ROOT / "blender_scripts").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("shapenetcoco"):
                found.add(node.module)
            elif isinstance(node, ast.Import):
                found |= {a.name for a in node.names if a.name.startswith("shapenetcoco")}
    assert found, "the worker imports nothing of the package: the walk is broken"
    assert found <= allowed, f"blender_scripts imports {sorted(found - allowed)}"
    for module in allowed:  # and those import nothing else of the package but errors
        assert graph()[module] <= {"shapenetcoco.errors"}, (module, graph()[module])
    for package in ("shapenetcoco", "shapenetcoco.pipeline", "shapenetcoco.dataset"):  # run on the way there
        body = ast.parse(modules()[package].read_text()).body
        assert all(isinstance(n, (ast.Expr, ast.Assign)) or (package == "shapenetcoco" and isinstance(
            n, ast.FunctionDef) and n.name == "__getattr__") for n in body), f"{package} imports"


def test_the_facade_is_lazy():
    """``shapenetcoco/__init__.py`` imports nothing when it runs; its ``__getattr__`` imports only
    the reading API, and only when ``shapenetcoco.open_dataset`` is asked for."""
    tree = ast.parse(modules()["shapenetcoco"].read_text())
    lazy = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "__getattr__"]
    assert len(lazy) == 1
    found = set()
    for node in ast.walk(lazy[0]):
        if isinstance(node, ast.ImportFrom):
            base = "shapenetcoco" + ("." + node.module if node.module else "") if node.level == 1 else node.module
            found |= {f"{base}.{a.name}" if f"{base}.{a.name}" in modules() else base for a in node.names}
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
    assert found and found <= FACADE, found
    import subprocess
    import sys

    code = ("import sys, shapenetcoco; before = 'shapenetcoco.dataset.reader' in sys.modules; "
            "shapenetcoco.open_dataset; print(before, 'shapenetcoco.dataset.reader' in sys.modules, "
            "'torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert done.stdout.split() == ["False", "True", "False"], done.stdout + done.stderr


def test_only_model_and_cli_import_the_model():
    offenders = [(a, b) for a, targets in graph().items() for b in targets
                 if b.startswith("shapenetcoco.model") and not a.startswith("shapenetcoco.model")
                 and a != "shapenetcoco.cli"]
    assert not offenders, f"modules outside model/ that import it: {offenders}"


def test_package_never_imports_bpy():
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] in ("bpy", "mathutils") for n in names), f"{path} imports bpy"


def test_modules_are_small():
    long = []
    for path in list(PACKAGE.rglob("*.py")) + list((ROOT / "blender_scripts").glob("*.py")):
        lines = len(path.read_text().splitlines())
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        if lines > MAX_LINES and "long because" not in doc.lower():
            long.append(f"{path.relative_to(ROOT)}: {lines} lines")
    assert not long, "modules over 500 lines without a reason in their docstring:\n" + "\n".join(long)


def test_every_package_is_shipped():
    """pyproject lists packages explicitly (two of them live outside shapenetcoco/): a new
    package folder must be added there, or the wheel would lack it."""
    import tomllib

    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    on_disk = {module_name(p.parent) for p in PACKAGE.rglob("__init__.py")}
    assert on_disk - listed == set(), f"packages missing from pyproject.toml: {sorted(on_disk - listed)}"
    mapped = config["package-dir"]
    for name in ("shapenetcoco.blender_scripts", "shapenetcoco.manifests"):
        assert name in listed and (ROOT / mapped[name] / "__init__.py").is_file()
