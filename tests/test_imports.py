"""The layers (docs/architecture.md), read from the files: every module of both packages sits in exactly one
layer; each import (at the top of a file or inside a function) points to a module of the same layer or one
below; the import graph has no circle; and an import inside a function of a module below the commands says
why it is there (`# lazy: ...`: an optional or heavy dependency), since a lazy import must never be what
hides a circle. A type named only for annotations (`if TYPE_CHECKING:`) is not an import."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parents[1]
C, T = "thinkjepa_cache", "thinkjepa_train"
LAYERS = [  # bottom first: a module may import its own layer and those above it in this list, never below
    ("infrastructure", [f"{C}.infra"]),
    ("formats, simulators, environments, the cluster", [f"{C}.formats", f"{C}.simulate", f"{C}.envs", f"{C}.cluster"]),
    ("the store and the encoders", [f"{C}.store", f"{C}.encoders"]),
    ("datasets", [f"{C}.datasets"]),
    ("tools over a store, the release's cache", [f"{C}.tools", f"{C}.release"]),
    ("the build", [f"{C}.build"]),
    ("stage one's Python API", [f"{C}.api"]),
    ("stage two's parts", [f"{T}.config", f"{T}.viz", f"{T}.models"]),
    ("tasks", [f"{T}.tasks"]),
    ("data and the world model", [f"{T}.data", f"{T}.world"]),
    ("training and evaluation", [f"{T}.training"]),
    ("planning", [f"{T}.planning"]),
    ("the run, the release's checkpoints", [f"{T}.run", f"{T}.release"]),
    ("experiments and the Python API", [f"{T}.experiments", f"{T}.api"]),
    ("commands", [f"{C}.cli", f"{T}.cli"]),
    ("entry points", [C, T, f"{C}.__main__", f"{T}.__main__"]),
]
COMMANDS = ("commands", "entry points")  # they import what is below them inside each command: parsing stays light


def modules() -> dict[str, Path]:
    out = {}
    for pkg in (C, T):
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def layer_of(name: str) -> int:
    """The layer of the folder `name` lives in (a folder stands for every module under it); the entry
    points and the APIs are named as modules."""
    for k, (_, places) in enumerate(LAYERS):
        if any(name == p or (p not in (C, T) and name.startswith(p + ".")) for p in places):
            return k
    raise KeyError(name)


def imports(name: str, path: Path, known) -> list[tuple[str, int, bool, str]]:
    """(module, line, inside a function, the line's text) for each project module `name` imports; a name
    imported from a package counts as its submodule when there is one; TYPE_CHECKING blocks are skipped."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    text = path.read_text()
    lines = text.splitlines()
    found = []

    def visit(node, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and getattr(child.test, "id", getattr(child.test, "attr", "")) == "TYPE_CHECKING":
                continue
            if isinstance(child, ast.Import):
                targets = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = package.split(".")[: len(package.split(".")) - child.level + 1] if child.level else []
                prefix = ".".join([*base, *([child.module] if child.module else [])])
                targets = [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in known else prefix for a in child.names]
            else:
                visit(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)))
                continue
            found.extend((t, child.lineno, in_function, lines[child.lineno - 1]) for t in targets
                         if t in known and t != name)

    visit(ast.parse(text), False)
    return found


def circles(graph: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components of more than one module (Tarjan's algorithm, iteratively)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = set()
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.add(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(comp)
            elif child not in index:
                index[child] = low[child] = counter
                counter += 1
                stack.append(child)
                on.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on:
                low[v] = min(low[v], index[child])
    return out


@pytest.fixture(scope="module")
def graph():
    known = modules()
    return {m: imports(m, p, known) for m, p in known.items()}


def test_every_module_has_a_layer(graph):
    missing = [m for m in graph if not _has_layer(m)]
    assert not missing, f"modules in no layer of tests/test_imports.py (and docs/architecture.md): {missing}"


def _has_layer(m: str) -> bool:
    try:
        layer_of(m)
        return True
    except KeyError:
        return False


def test_imports_point_down_only(graph):
    up = [f"{m}:{line} ({LAYERS[layer_of(m)][0]}) imports {t} ({LAYERS[layer_of(t)][0]})"
          for m, found in graph.items() for t, line, _, _ in found if layer_of(t) > layer_of(m)]
    assert not up, "imports that point up a layer:\n" + "\n".join(up)


def test_no_import_circle(graph):
    found = circles({m: {t for t, *_ in f} for m, f in graph.items()})
    assert not found, f"import circles: {[sorted(c) for c in found]}"


def test_an_import_inside_a_function_says_why(graph):
    """Below the commands, a project import inside a function is for an optional or heavy dependency and
    says which (`# lazy: ...`); anything else belongs at the top of the file."""
    silent = [f"{m}:{line}: {text.strip()}" for m, found in graph.items() if LAYERS[layer_of(m)][0] not in COMMANDS
              for t, line, inside, text in found if inside and "# lazy:" not in text and "lazy:" not in text]
    assert not silent, "imports inside functions without a `# lazy:` reason:\n" + "\n".join(silent)


def test_the_checks_find_a_circle_and_an_upward_import():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]
    assert circles({"a": {"b"}, "b": set()}) == []
    assert layer_of(f"{C}.store.core") < layer_of(f"{C}.datasets.physion") < layer_of(f"{T}.tasks.contact")
    assert layer_of(f"{T}.tasks.base") < layer_of(f"{T}.data") < layer_of(f"{T}.run") < layer_of(f"{T}.cli.fit")


def test_every_module_lives_in_a_folder():
    """The folders are the architecture: beside them, a package holds only its entry points."""
    loose = [f"{pkg}/{f.name}" for pkg in (C, T) for f in sorted((ROOT / pkg).glob("*.py"))
             if f.name not in ("__init__.py", "__main__.py", "api.py")]
    assert not loose, f"modules outside a folder (docs/architecture.md says where each kind of thing goes): {loose}"
