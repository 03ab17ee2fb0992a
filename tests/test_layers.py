"""The package's layers (issue 17): read from the source with ``ast``, not from the docs.

``src/avalips`` is in layers, ``core < avatar < network < runtime < training < cli``: a module
imports only from its own layer or the layers to its left, no imports form a cycle, and no
function imports an avalips module, so a module's first lines say what it depends on. Two
exceptions, both by design: a module that needs an optional extra at import time (a top-level
``require(...)``, as ``network.model`` needs torch) may be imported inside a function, which
is how the light runtime stays torch-free; and the ``avalips`` package itself (the public
API, lazy so that ``import avalips`` stays light) is exempt. ``cli`` imports each command's
module by name when the command runs; the names must be modules of the tree.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
LAYERS = ("core", "avatar", "network", "runtime", "training", "cli")


def _modules(src: Path) -> dict[str, Path]:
    """``{"avalips.core.audio": path, "avalips.avatar": path/__init__.py, ...}``."""
    out = {}
    for path in sorted((src / "avalips").rglob("*.py")):
        parts = path.relative_to(src).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else None


def _needs_extra(tree: ast.Module) -> bool:
    """Whether the module calls ``require(...)`` at its top level (imports an extra)."""
    for node in tree.body:
        value = getattr(node, "value", None)
        if isinstance(value, ast.Call) and getattr(value.func, "id", None) == "require":
            return True
    return False


def _imports(tree: ast.Module, module: str, is_package: bool, known) -> list[tuple]:
    """``(imported module, line, inside a function)`` of every avalips import in ``tree``."""
    found = []

    def resolve(node: ast.ImportFrom) -> str:
        if not node.level:
            return node.module or ""
        base = module.split(".")[: len(module.split(".")) - node.level + is_package]
        return ".".join(base + ([node.module] if node.module else []))

    def walk(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(
                child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)
            )
            if isinstance(child, ast.Import):
                targets = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = resolve(child)
                # `from avalips.core import audio` imports the module avalips.core.audio
                targets = [
                    f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in child.names
                ]
            else:
                walk(child, inner)
                continue
            for t in dict.fromkeys(targets):
                if t == "avalips" or t.startswith("avalips."):
                    found.append((t, child.lineno, in_function))

    walk(tree, False)
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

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
            if len(comp) > 1 or v in graph.get(v, ()):
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def layer_problems(src: Path) -> list[str]:
    """Every upward import, in-function import of an avalips module and import cycle under
    ``src/avalips``, one line each."""
    modules = _modules(src)
    trees = {m: ast.parse(p.read_text(encoding="utf-8"), str(p)) for m, p in modules.items()}
    extra = {m for m, tree in trees.items() if _needs_extra(tree)}
    problems, graph = [], {}
    for m, tree in trees.items():
        if m == "avalips":
            continue  # the public namespace: lazy on purpose
        where = modules[m].relative_to(src)
        for target, line, in_function in _imports(tree, m, modules[m].stem == "__init__", modules):
            graph.setdefault(m, set()).add(target)
            src_layer, dst_layer = _layer(m), _layer(target)
            if src_layer is not None and dst_layer is not None and dst_layer > src_layer:
                problems.append(
                    f"{where}:{line}: {LAYERS[src_layer]} imports {target} "
                    f"({LAYERS[dst_layer]}, a layer above)"
                )
            if in_function and target not in extra:
                problems.append(f"{where}:{line}: {target} imported inside a function")
    for comp in _cycles(graph):
        problems.append(f"import cycle: {' -> '.join(comp)}")
    return problems


def test_the_package_is_in_layers_without_cycles():
    assert layer_problems(SRC) == []


def test_every_module_lies_in_a_layer():
    outside = [m for m in _modules(SRC) if _layer(m) is None]
    assert outside == ["avalips", "avalips.__main__"]


def test_the_cli_names_modules_of_the_tree():
    """The modules cli imports by name when a command runs exist (a typo would only show when
    someone ran that command)."""
    modules = _modules(SRC)
    tree = ast.parse((SRC / "avalips" / "cli" / "__init__.py").read_text(encoding="utf-8"))
    named = {
        n.value
        for n in ast.walk(tree)
        if isinstance(n, ast.Constant)
        and isinstance(n.value, str)
        and n.value.startswith("avalips.")
        and " " not in n.value
    }
    assert len(named) >= 10 and named <= set(modules), named - set(modules)


def _tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / "avalips" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_the_checker_finds_upward_imports_cycles_and_imports_in_functions(tmp_path):
    """A tiny tree with one fault of each kind, and what is allowed beside them."""
    src = _tree(
        tmp_path,
        {
            "__init__.py": "def __getattr__(name):\n    from avalips.runtime import b\n",
            "core/__init__.py": "",
            "core/a.py": "from avalips.runtime.b import X\n",  # upward
            "network/__init__.py": "",
            "network/torchy.py": "from avalips.core.errors import require\n"
            "torch = require('torch', 'train')\n",
            "runtime/__init__.py": "",
            "runtime/b.py": "from avalips.runtime import c\nX = 1\n",
            "runtime/c.py": "import avalips.runtime.b\n",  # b <-> c
            "runtime/d.py": "def f():\n    from avalips.core import a\n",  # in a function
            "runtime/e.py": "from avalips.network import torchy\n"  # downward: fine
            "def f():\n    import torch\n"  # an extra: fine
            "    from avalips.network.torchy import torch as t\n",  # needs an extra: fine
            "cli/__init__.py": "from avalips.runtime import e\n",
        },
    )
    assert sorted(layer_problems(src)) == sorted(
        [
            "avalips/core/a.py:1: core imports avalips.runtime.b (runtime, a layer above)",
            "avalips/runtime/d.py:2: avalips.core.a imported inside a function",
            "import cycle: avalips.runtime.b -> avalips.runtime.c",
        ]
    )


def test_the_checker_passes_a_tree_in_layers(tmp_path):
    src = _tree(
        tmp_path,
        {
            "__init__.py": "",
            "core/__init__.py": "",
            "core/a.py": "X = 1\n",
            "avatar/__init__.py": "from avalips.avatar.m import Y\n",
            "avatar/m.py": "from avalips.core.a import X\nY = X\n",
            "training/t.py": "from avalips import avatar\nfrom avalips.core import a\n",
        },
    )
    assert layer_problems(src) == []
