"""The package's import graph in numbers: arrows between subpackages, import circles, big modules.

Run from the repository root (``python tools/import_graph.py``). It prints the arrows between
``pimbot_rl``'s top-level parts (``cli``, ``experiments``, ``trainers``, ...), every circle of
modules that import each other (runtime imports, including those inside functions; imports
under ``if TYPE_CHECKING:`` do not count), and the largest modules and classes by line count.
The layering itself is checked by import-linter (``lint-imports``, a contract in pyproject.toml).
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

import grimp


def _sccs(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, it = work[-1]
            for nxt in it:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph.get(nxt, ())))))
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        n = stack.pop()
                        on_stack.discard(n)
                        comp.append(n)
                        if n == node:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def _type_checking_lines(path: Path) -> set[int]:
    """Line numbers of imports that sit under ``if TYPE_CHECKING:`` (not runtime imports)."""
    lines: set[int] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                for inner in ast.walk(sub):
                    if isinstance(inner, (ast.Import, ast.ImportFrom)):
                        lines.add(inner.lineno)
    return lines


def _class_sizes(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [
        (node.end_lineno - node.lineno + 1, node.name)
        for node in tree.body
        if isinstance(node, ast.ClassDef) and node.end_lineno is not None
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--package", default="pimbot_rl")
    parser.add_argument("--top", type=int, default=8, help="how many of the largest modules/classes")
    args = parser.parse_args()
    graph = grimp.build_graph(args.package, cache_dir=None)
    root = Path(__import__(args.package).__file__).parent
    files = {m: root.joinpath(*m.split(".")[1:]) for m in graph.modules}
    paths = {m: (p / "__init__.py" if p.is_dir() else p.with_suffix(".py")) for m, p in files.items()}
    runtime: dict[str, set[str]] = {m: set() for m in graph.modules}
    tc = {m: _type_checking_lines(p) for m, p in paths.items() if p.exists()}
    for m in graph.modules:
        for imported in graph.find_modules_directly_imported_by(m):
            details = graph.get_import_details(importer=m, imported=imported)
            if any(d["line_number"] not in tc.get(m, set()) for d in details) or not details:
                runtime[m].add(imported)

    def part(m: str) -> str:
        bits = m.split(".")
        return ".".join(bits[:2]) if len(bits) > 1 else m

    arrows = sorted({(part(a), part(b)) for a, bs in runtime.items() for b in bs if part(a) != part(b)})
    print(f"arrows between parts of {args.package} ({len(arrows)}):")
    for a, b in arrows:
        print(f"  {a} -> {b}")
    part_graph: dict[str, set[str]] = {}
    for a, b in arrows:
        part_graph.setdefault(a, set()).add(b)
        part_graph.setdefault(b, set())
    print(f"circles between parts: {_sccs(part_graph) or 'none'}")
    circles = _sccs(runtime)
    print(f"circles between modules ({len(circles)}):")
    for c in circles:
        print("  " + " <-> ".join(c))
    sizes = sorted(
        ((len(p.read_text(encoding="utf-8").splitlines()), m) for m, p in paths.items() if p.exists()),
        reverse=True,
    )
    print("largest modules (lines):")
    for n, m in sizes[: args.top]:
        print(f"  {n:5d}  {m}")
    classes = sorted(
        ((n, f"{m}.{c}") for m, p in paths.items() if p.exists() for n, c in _class_sizes(p)), reverse=True
    )
    print("largest classes (lines):")
    for n, c in classes[: args.top]:
        print(f"  {n:5d}  {c}")


if __name__ == "__main__":
    main()
