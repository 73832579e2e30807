"""The import graph of the ``studio`` package and its cycles (static: parsed with :mod:`ast`).

Every ``import studio...`` and ``from studio... import ...`` counts, wherever it is: at module
level, inside functions, under ``if TYPE_CHECKING:``. Relative imports are resolved against
the importing module's package. ``from studio.x import y`` is an edge to ``studio.x.y`` when
that is a module (a file or a package), else to ``studio.x``. Importing a submodule is not
counted as importing its parent package (Python runs the parent's ``__init__`` first, but a
package importing its own submodules is no cycle worth reporting).

``python tests/import_graph.py [REPO_ROOT]`` prints the cycles.
"""

from __future__ import annotations

import ast
import sys
from collections import deque
from pathlib import Path

PACKAGE = "studio"


def _modules(root: Path) -> dict[str, Path]:
    """Module name -> file, for every ``.py`` file of the package under ``root``."""
    out = {}
    for f in sorted((root / PACKAGE).rglob("*.py")):
        parts = list(f.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str:
    """The longest prefix of the dotted ``name`` that is a module (``name`` itself if none is)."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        cand = ".".join(parts[:n])
        if cand in modules:
            return cand
    return name


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the ``studio`` modules it imports, for every module of the package.

    Args:
        root: the repository root (the folder holding ``studio/``); the package folder itself
            is accepted too.
    """
    root = Path(root)
    if root.name == PACKAGE and (root / "__init__.py").is_file():
        root = root.parent
    modules = _modules(root)
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for mod, path in modules.items():
        is_pkg = path.name == "__init__.py"
        package = mod if is_pkg else mod.rpartition(".")[0]
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [_resolve(a.name, modules) for a in node.names if a.name.split(".")[0] == PACKAGE]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                    src = ".".join(base + ([node.module] if node.module else []))
                else:
                    src = node.module or ""
                if src.split(".")[0] != PACKAGE:
                    continue
                for a in node.names:
                    sub = f"{src}.{a.name}"
                    targets.append(sub if sub in modules else _resolve(src, modules))
            graph[mod].update(t for t in targets if t != mod)
    return graph


def _strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    nodes = sorted(set(graph) | {t for ts in graph.values() for t in ts})
    for start in nodes:
        if start in index:
            continue
        work = [(start, iter(sorted(graph.get(start, ()))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    out.append(sorted(comp))
    return out


def _shortest_cycle_through(node: str, graph: dict[str, set[str]], within: set[str]) -> list[str]:
    """A shortest cycle ``[node, ..., last]`` (``last`` imports ``node``) inside ``within``."""
    prev: dict[str, str] = {}
    queue = deque([node])
    seen = {node}
    while queue:
        v = queue.popleft()
        for w in sorted(graph.get(v, ())):
            if w not in within:
                continue
            if w == node:
                path = [v]
                while path[-1] != node:
                    path.append(prev[path[-1]])
                return path[::-1]
            if w not in seen:
                seen.add(w)
                prev[w] = v
                queue.append(w)
    return []


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Import cycles: each a list of modules ``[a, b, ..., z]`` where a imports b, ..., z imports a.

    Every module that lies on some cycle appears in at least one of them: per strongly
    connected component, a shortest cycle through each of its modules not yet covered. Each
    cycle starts at its alphabetically first module; the list is sorted and has no duplicates.
    """
    cycles: set[tuple[str, ...]] = set()
    for comp in _strongly_connected(graph):
        members = set(comp)
        if len(comp) == 1 and comp[0] not in graph.get(comp[0], set()):
            continue
        covered: set[str] = set()
        for node in comp:
            if node in covered:
                continue
            cyc = _shortest_cycle_through(node, graph, members)
            if not cyc:
                continue
            covered.update(cyc)
            k = cyc.index(min(cyc))
            cycles.add(tuple(cyc[k:] + cyc[:k]))
    return [list(c) for c in sorted(cycles)]


if __name__ == "__main__":
    repo = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1]
    found = find_cycles(import_graph(repo))
    for c in found:
        print(" -> ".join(c + [c[0]]))
    print(f"{len(found)} cycle(s)")
