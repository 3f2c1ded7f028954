"""No import cycle among posekit's modules (module-level imports; those inside functions are deferred on purpose)."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = (("framework", "posekit"), ("plugins", "posekit.plugins"))


def _modules() -> dict[str, Path]:
    out = {}
    for folder, prefix in PACKAGES:
        for path in (ROOT / folder).rglob("*.py"):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([prefix, *parts])] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _top_level_imports(name: str, path: Path, known: set[str]) -> set[str]:
    """Modules of posekit that ``name`` imports when it is imported (not inside functions or TYPE_CHECKING)."""
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    found: set[str] = set()

    def visit(nodes):
        for node in nodes:
            if isinstance(node, ast.If) and _is_type_checking(node):
                visit(node.orelse)
                continue
            if isinstance(node, (ast.If, ast.Try, ast.With)):
                visit(getattr(node, "body", []))
                visit(getattr(node, "orelse", []))
                visit(getattr(node, "finalbody", []))
                for handler in getattr(node, "handlers", []):
                    visit(handler.body)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    stem = ".".join(base[: len(base) - node.level + 1] + ([node.module] if node.module else []))
                else:
                    stem = node.module or ""
                found.add(stem)
                found.update(f"{stem}.{a.name}" for a in node.names)

    visit(ast.parse(path.read_text()).body)
    return {m for m in found if m in known and m != name}


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Cycles of a dependency graph (each closed: first == last), found by depth-first search."""
    cycles, state, stack = [], {}, []

    def dfs(node):
        state[node] = "open"
        stack.append(node)
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == "open":
                cycles.append(stack[stack.index(dep):] + [dep])
            elif dep not in state:
                dfs(dep)
        stack.pop()
        state[node] = "done"

    for name in sorted(graph):
        if name not in state:
            dfs(name)
    return cycles


def test_no_import_cycle():
    modules = _modules()
    graph = {name: _top_level_imports(name, path, set(modules)) for name, path in modules.items()}
    cycles = find_cycles(graph)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_cycles_are_found():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_real_imports():
    modules = _modules()
    deps = _top_level_imports("posekit.training.export", modules["posekit.training.export"], set(modules))
    assert "posekit.training.models" in deps
    # training's config and models do not import each other, not even inside functions.
    assert "from .config" not in modules["posekit.training.models"].read_text()
    assert "from .models" not in modules["posekit.training.config"].read_text()


def _imports_anywhere(name: str, path: Path, known: set[str]) -> set[str]:
    """Modules of posekit that ``name`` imports anywhere (inside functions too)."""
    base = name.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            stem = (".".join(base[: len(base) - node.level + 1] + ([node.module] if node.module else []))
                    if node.level else node.module or "")
            found.add(stem)
            found.update(f"{stem}.{a.name}" for a in node.names)
    return {m for m in found if m in known and m != name}


def _caches_kernels(path: Path) -> bool:
    """Whether the module compiles numba functions with ``cache=True``."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and any(k.arg == "cache" and isinstance(k.value, ast.Constant)
                                              and k.value.value is True for k in node.keywords):
            func = node.func
            if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name) and func.value.id == "numba":
                return True
    return False


def test_cached_kernels_call_only_their_own_module():
    # numba's on-disk cache does not notice an edit of a compiled function imported from another
    # file: a cached kernel calling it would keep the old code. So such modules import no posekit module.
    modules = _modules()
    cached = {name: path for name, path in modules.items() if _caches_kernels(path)}
    assert {"posekit.plugins.pose.ppf._numba", "posekit.plugins.verifiers._shade"} <= set(cached)
    bad = {name: sorted(deps) for name, path in cached.items() if (deps := _imports_anywhere(name, path, set(modules)))}
    assert not bad, f"modules of cached numba kernels import other posekit modules: {bad}"


def test_the_kernel_check_sees_an_import(tmp_path):
    path = tmp_path / "k.py"
    path.write_text("import numba\nfrom .helpers import f\n\n@numba.njit(cache=True)\ndef g():\n    return f()\n")
    assert _caches_kernels(path)
    assert _imports_anywhere("posekit.plugins.x.k", path, {"posekit.plugins.x.helpers"}) == {"posekit.plugins.x.helpers"}
    path.write_text("import numba\n\n@numba.njit(cache=False)\ndef g():\n    return 1\n")
    assert not _caches_kernels(path)
