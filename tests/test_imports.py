"""Import circles may not grow (docs/testing.md, "Import circles"): the import graph of both packages, read from
their files (every import, at the top of a file or inside a function), has no strongly connected
component that is not inside one of the circles listed here, which are the ones still to be taken
apart (issue 33). A new circle, or a module drawn into an old one, fails this test."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parents[1]
KNOWN = [  # the circles on record, to shrink to nothing; never to add to
    {"thinkjepa_cache.datasets", "thinkjepa_cache.datasets.bair", "thinkjepa_cache.datasets.base",
     "thinkjepa_cache.datasets.egodex", "thinkjepa_cache.datasets.egoexo4d", "thinkjepa_cache.datasets.lerobot",
     "thinkjepa_cache.datasets.physion", "thinkjepa_cache.datasets.videos", "thinkjepa_cache.pipeline",
     "thinkjepa_cache.sampling"},
    {"thinkjepa_cache", "thinkjepa_cache.api", "thinkjepa_cache.build", "thinkjepa_cache.encoders.qwen",
     "thinkjepa_cache.encoders.resolve", "thinkjepa_cache.encoders.tiny", "thinkjepa_cache.encoders.vjepa",
     "thinkjepa_cache.inspection", "thinkjepa_cache.store", "thinkjepa_cache.store.core", "thinkjepa_cache.store.header",
     "thinkjepa_cache.store.upgrade", "thinkjepa_cache.store.views"},
    {"thinkjepa_cache.cli", "thinkjepa_cache.cli.build", "thinkjepa_cache.cli.collect", "thinkjepa_cache.cli.import_release",
     "thinkjepa_cache.cli.manifest", "thinkjepa_cache.cli.prompt_baseline", "thinkjepa_cache.cli.simulate",
     "thinkjepa_cache.cli.store_tools"},
    {"thinkjepa_train.cli.run_options", "thinkjepa_train.config", "thinkjepa_train.data", "thinkjepa_train.loop",
     "thinkjepa_train.losses", "thinkjepa_train.models.world", "thinkjepa_train.render", "thinkjepa_train.tasks",
     "thinkjepa_train.tasks.base", "thinkjepa_train.tasks.contact", "thinkjepa_train.tasks.rollout",
     "thinkjepa_train.tasks.trajectory"},
    {"thinkjepa_train.cli", "thinkjepa_train.cli.evaluate", "thinkjepa_train.cli.fit", "thinkjepa_train.cli.grid",
     "thinkjepa_train.cli.import_release", "thinkjepa_train.cli.plan", "thinkjepa_train.cli.predict",
     "thinkjepa_train.cli.render", "thinkjepa_train.cli.rollout", "thinkjepa_train.cli.slurm", "thinkjepa_train.cli.tabulate"},
]


def modules() -> dict[str, Path]:
    out = {}
    for pkg in ("thinkjepa_cache", "thinkjepa_train"):
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The project modules `name` imports anywhere in its file (a name imported from a package counts as
    its submodule when there is one)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
            prefix = ".".join([*base, *([node.module] if node.module else [])])
            found.update(f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in known else prefix for a in node.names)
    return {m for m in found if m in known and m != name}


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


def test_no_import_circle_beyond_the_known_ones():
    known = modules()
    graph = {m: imports(m, p, known) for m, p in known.items()}
    bad = [sorted(c) for c in circles(graph) if not any(c <= k for k in KNOWN)]
    assert not bad, f"a new import circle (or a module drawn into a known one): {bad}"


def test_the_circle_finder_finds_a_circle_and_only_circles():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]
    assert circles({"a": {"b"}, "b": set()}) == []
