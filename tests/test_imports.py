"""The package's imports run one way: every module imports, no cycle among darswin_jax modules (function-local
imports included), and no private name imported from another module."""

import ast
import importlib
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "darswin_jax"


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: pathlib.Path) -> list[tuple[str, str | None, int]]:
    """Every darswin_jax import anywhere in the module (top level and inside functions):
    (imported module, imported name or None, line)."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names if a.name.split(".")[0] == "darswin_jax"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "darswin_jax":
                continue
            for a in node.names:
                sub = f"{target}.{a.name}"
                out.append((sub, None, node.lineno) if sub in MODULES else (target, a.name, node.lineno))
    return out


GRAPH = {m: sorted({t for t, _, _ in _imports(m, p) if t in MODULES and t != m}) for m, p in MODULES.items()}


@pytest.mark.parametrize("name", sorted(MODULES))
def test_every_module_imports(name):
    importlib.import_module(name)


def test_no_import_cycle():
    """Depth-first search for a back edge; the cycle found is named in the failure."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for t in GRAPH[m]:
            if state.get(t) == 1:
                return path[path.index(t) :] + [t]
            if t not in state and (cycle := visit(t)) is not None:
                return cycle
        path.pop()
        state[m] = 2
        return None

    for m in sorted(GRAPH):
        if m not in state and (cycle := visit(m)) is not None:
            pytest.fail("import cycle: " + " -> ".join(cycle))


def test_no_private_name_imported_across_modules():
    found = [
        f"{m}:{line} imports {name} from {target}"
        for m, p in MODULES.items()
        for target, name, line in _imports(m, p)
        if name is not None and name.startswith("_") and target != m
    ]
    assert not found, "\n".join(found)


def test_graph_sees_function_local_imports():
    """The parser finds an import inside a function body (sources.open_source imports the folder source there)."""
    assert "darswin_jax.data.folders" in GRAPH["darswin_jax.data.sources"]


def test_models_and_inference_do_not_depend_on_training():
    def reachable(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for t in GRAPH[todo.pop()]:
                if t not in seen:
                    seen.add(t)
                    todo.append(t)
        return seen

    for m in MODULES:
        if m.startswith("darswin_jax.models"):
            assert not any(t.startswith("darswin_jax.train") for t in reachable(m)), m
    for m in ("darswin_jax.train.evaluate", "darswin_jax.train.predict"):
        assert "darswin_jax.train.loop" not in reachable(m), m
