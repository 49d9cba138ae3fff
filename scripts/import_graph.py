"""selfref's import graph: every selfref → selfref import, module level or deferred into a
function, and whether the module-level graph has a cycle.

    python scripts/import_graph.py
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "src"


def module_name(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def imports(path: Path) -> tuple[set[str], set[str]]:
    """(module-level, deferred) selfref imports, type-checking-only ones left out."""
    tree = ast.parse(path.read_text())
    top: set[str] = set()
    deferred: set[str] = set()

    def visit(node: ast.AST, in_function: bool, typing_only: bool) -> None:
        for child in ast.iter_child_nodes(node):
            func = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            typing = typing_only or (
                isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test)
            )
            names: list[str] = []
            if isinstance(child, ast.ImportFrom) and (child.module or "").startswith("selfref"):
                assert child.module is not None
                names = [child.module]
                if child.module == "selfref":  # `from selfref import envs`
                    names = [f"selfref.{a.name}" for a in child.names]
            elif isinstance(child, ast.Import):
                names = [a.name for a in child.names if a.name.startswith("selfref")]
            if names and not typing:
                (deferred if func else top).update(names)
            visit(child, func, typing)

    visit(tree, False, False)
    return top, deferred


def main() -> int:
    modules = {module_name(p): p for p in sorted((ROOT / "selfref").rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        top, deferred = imports(path)
        graph[name] = {m for m in top if m in modules and m != name}
        if deferred:
            print(f"{name}: deferred {', '.join(sorted(deferred))}")
    cycles = []

    def walk(node: str, stack: list[str], done: set[str]) -> None:
        if node in stack:
            cycles.append([*stack[stack.index(node) :], node])
            return
        if node in done:
            return
        for nxt in sorted(graph.get(node, ())):
            # a package's __init__ importing its own submodules is not a cycle
            if nxt.startswith(node + "."):
                continue
            walk(nxt, [*stack, node], done)
        done.add(node)

    done: set[str] = set()
    for name in sorted(graph):
        walk(name, [], done)
    for cycle in cycles:
        print("cycle:", " → ".join(cycle))
    print(f"{len(modules)} modules, {len(cycles)} module-level cycles")
    return 1 if cycles else 0


if __name__ == "__main__":
    sys.exit(main())
