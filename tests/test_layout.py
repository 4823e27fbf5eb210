"""The house rules the code's shape keeps (issue 25): one call into each layer, no import
circles, no private names across modules, the library free of the app."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "torchrl_trgppo"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path, shims: bool = True) -> list[tuple[str, list[str]]]:
    """``(module, names)`` of each ``from torchrl_trgppo... import ...`` in ``path``, at
    the top or inside functions; ``shims=False`` leaves out a module ``__getattr__``'s
    (the lazy aliases that keep old import paths working)."""
    tree = ast.parse(path.read_text())
    nodes = []
    for top in tree.body:
        if not shims and isinstance(top, ast.FunctionDef) and top.name == "__getattr__":
            continue
        nodes.extend(ast.walk(top))
    return [
        (node.module, [alias.name for alias in node.names])
        for node in nodes
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("torchrl_trgppo")
    ]


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def test_no_import_circles():
    """The modules' imports, lazy ones inside functions included, form no cycle (the
    deprecation aliases of a module ``__getattr__`` aside)."""
    graph = {
        name: {m for m, _ in imports(path, shims=False) if m in MODULES and m != name}
        for name, path in MODULES.items()
    }
    state: dict[str, int] = {}

    def visit(node, stack):
        state[node] = 1
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                raise AssertionError(" -> ".join([*stack, node, nxt]))
            if nxt not in state:
                visit(nxt, [*stack, node])
        state[node] = 2

    for name in graph:
        if name not in state:
            visit(name, [])


def test_the_library_imports_nothing_of_the_app():
    for name, path in MODULES.items():
        if not name.startswith("torchrl_trgppo.experiments"):
            for module, _ in imports(path):
                assert not module.startswith("torchrl_trgppo.experiments"), (name, module)


def test_no_private_names_across_modules():
    for name, path in MODULES.items():
        for module, names in imports(path):
            private = [n for n in names if n.startswith("_") and module != name]
            assert not private, (name, module, private)


def test_the_modules_call_the_bounds_layer_through_its_entry_point():
    """The loss imports at most three names of the bounds layer and none of the math;
    KLToClip the same."""
    for module in ("loss", "modules"):
        found = imports(PACKAGE / f"{module}.py")
        from_bounds = [n for m, names in found if m == "torchrl_trgppo.bounds" for n in names]
        assert len(from_bounds) <= 3, (module, from_bounds)
        assert not [m for m, _ in found if m == "torchrl_trgppo.kl2clip"], module
