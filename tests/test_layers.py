"""The layer rule of the code base (docs/design.md, "Pipeline and layout"), checked on the source.

Inside ``sparq/`` every stage is a package and a module imports only from its own stage and the
stages before it; ``sparq.config`` (and the ``sparq`` package itself) sit below every stage.
``datamodules/`` and ``callbacks/`` sit on top of the library, the root entry points on top of
everything. No module imports another that (directly or not) imports it back. Imports inside
functions count: hiding an import in a function hides a cycle, it does not remove it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Stages in the order data flows. A stage that does not exist yet keeps its place, so a new
# package lands where the design says it goes.
STAGES = ("scene", "scenes", "planning", "failures", "viz", "dataset", "models", "monitor", "evaluation")
# Modules of ``sparq`` that belong to no stage and that every stage may import.
FOUNDATION = ("sparq", "sparq.config")
# Folders above the library, in order (a later one may import an earlier one, not the reverse).
TOP = ("datamodules", "callbacks")


def module_name(path: Path, root: Path) -> str:
    """Dotted module name of ``path`` (a ``.py`` file under ``root``)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def source_files(root: Path) -> dict[str, Path]:
    """Every module of the library, the top folders and the root entry points under ``root``."""
    files = [*root.glob("*.py")]
    for folder in ("sparq", *TOP):
        files += (root / folder).rglob("*.py")
    return {module_name(p, root): p for p in sorted(files) if "__pycache__" not in p.parts}


def imported_modules(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules that module ``name`` imports anywhere in its body (functions
    included); ``from pkg import sub`` counts as importing ``pkg.sub`` when that is a module."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                pkg = name.split(".") if is_package else name.split(".")[:-1]
                pkg = pkg[:len(pkg) - (node.level - 1)]
                base = ".".join([*pkg, base] if base else pkg)
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for t in targets:
            # the longest known module that ``t`` names or lies in (``import a.b.c`` -> a.b.c)
            parts = t.split(".")
            for n in range(len(parts), 0, -1):
                cand = ".".join(parts[:n])
                if cand in known:
                    if cand != name:
                        out.add(cand)
                    break
    return out


def import_graph(root: Path) -> dict[str, set[str]]:
    files = source_files(root)
    known = set(files)
    return {m: imported_modules(m, p, known) for m, p in files.items()}


def layer(module: str, entry_points: set[str]) -> tuple[int, str]:
    """``(rank, name)`` of the layer ``module`` sits in; a lower rank may not import a higher."""
    parts = module.split(".")
    if module in FOUNDATION:
        return 0, module
    if parts[0] == "sparq":
        stage = parts[1]
        if stage not in STAGES:
            raise ValueError(f"{module}: sparq.{stage} is not a stage of the design ({', '.join(STAGES)}); "
                             "place it in STAGES and in docs/design.md")
        return 1 + STAGES.index(stage), f"sparq.{stage}"
    if parts[0] in TOP:
        return 1 + len(STAGES) + TOP.index(parts[0]), parts[0]
    if module in entry_points:
        return 1 + len(STAGES) + len(TOP), "entry point"
    raise ValueError(f"{module}: not part of any layer")


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    """Every import that goes from a layer to a later one (entry points may not import each other)."""
    entry_points = {m for m in graph if "." not in m and m not in ("sparq", *TOP)}
    bad = []
    for mod, deps in sorted(graph.items()):
        rank, name = layer(mod, entry_points)
        for dep in sorted(deps):
            dep_rank, dep_name = layer(dep, entry_points)
            if dep_rank > rank or (dep in entry_points and mod != dep):
                bad.append(f"{mod} ({name}) imports {dep} ({dep_name})")
    return bad


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of ``graph``: one member list per strongly connected component of more
    than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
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
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_every_import_respects_the_stage_order():
    graph = import_graph(REPO)
    assert "sparq.dataset.generate" in graph and "train" in graph  # the walk found the code
    assert layer_violations(graph) == []


def test_no_import_cycles():
    assert cycles(import_graph(REPO)) == []


def test_the_package_docstring_states_the_stage_order():
    import sparq

    present = [s for s in STAGES if (REPO / "sparq" / s / "__init__.py").is_file()]
    doc = " ".join(sparq.__doc__.split())
    positions = [doc.find(f"``{s}``") for s in STAGES]
    assert all(p >= 0 for p in positions), doc
    assert positions == sorted(positions), "sparq/__init__.py lists the stages out of order"
    assert present == [s for s in STAGES if s in present]


def _tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return root


def test_the_checker_flags_a_backward_import_and_a_hidden_cycle(tmp_path):
    root = _tree(tmp_path, {
        "sparq/__init__.py": "",
        "sparq/config.py": "",
        "sparq/scene/__init__.py": "from sparq.config import x\n",
        "sparq/planning/__init__.py": "",
        "sparq/planning/a.py": "from sparq.scene import y\n\ndef f():\n    from sparq.dataset.b import z\n",
        "sparq/dataset/__init__.py": "",
        "sparq/dataset/b.py": "from . import c\n",
        "sparq/dataset/c.py": "def g():\n    from .b import w\n",
        "datamodules/__init__.py": "from callbacks import cb\n",
        "callbacks/__init__.py": "import datamodules\nimport sparq.dataset.b\n",
        "train.py": "import generate\nfrom sparq.planning import a\n",
        "generate.py": "",
    })
    graph = import_graph(root)
    assert graph["sparq.dataset.b"] == {"sparq.dataset.c"}
    assert graph["sparq.planning.a"] == {"sparq.scene", "sparq.dataset.b"}
    assert layer_violations(graph) == [
        "datamodules (datamodules) imports callbacks (callbacks)",
        "sparq.planning.a (sparq.planning) imports sparq.dataset.b (sparq.dataset)",
        "train (entry point) imports generate (entry point)",
    ]
    assert sorted(cycles(graph)) == [["callbacks", "datamodules"], ["sparq.dataset.b", "sparq.dataset.c"]]


def test_a_package_outside_the_stage_order_is_refused(tmp_path):
    root = _tree(tmp_path, {"sparq/__init__.py": "", "sparq/extras/__init__.py": "import sparq\n"})
    with pytest.raises(ValueError, match="sparq.extras is not a stage"):
        layer_violations(import_graph(root))
