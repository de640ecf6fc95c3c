"""The layout tells the data path: offline_train/ grouped along it, and no import circles anywhere."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("models", "realtime", "offline_train")


def _module(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every project module a file imports, at the top or inside a function."""
    mod = _module(path)
    pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}
    return {m for m in out if m.split(".")[0] in PACKAGES}


def _graph() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")]
    mods = {_module(p): p for p in files}
    graph = {}
    for name, path in mods.items():
        # an import of a package counts as an import of its __init__; names that are not modules drop out
        graph[name] = {m for m in _imports(path) if m in mods and m != name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    found, state, stack = [], {}, []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                found.append(stack[stack.index(m):] + [m])
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    return found


def test_no_module_imports_itself_round_a_circle():
    # package __init__ files re-export their modules, so a module importing its own package is no circle
    graph = {n: {m for m in deps if not n.startswith(m + ".")} for n, deps in _graph().items()}
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c", "a"]]


def test_offline_train_is_grouped_along_the_data_path():
    top = sorted(p.name for p in (REPO / "offline_train").iterdir()
                 if p.name != "__pycache__" and (p.suffix == ".py" or p.is_dir()))
    assert top == ["__init__.py", "dataset", "evaluation", "fetch.py", "licences", "make_demo.py",
                   "pipeline.py", "preview.py", "training"]


def test_the_engine_and_the_specs_never_import_torch_or_the_training_code():
    graph = _graph()
    for name, path in ((n, REPO / (n.replace(".", "/") + ".py")) for n in graph):
        if not path.exists():
            path = REPO / name.replace(".", "/") / "__init__.py"
        if name.startswith("realtime"):
            assert not any(m.startswith("offline_train") for m in graph[name]), name
        if name.startswith(("realtime", "models")) and name not in ("models.networks", "models.export",
                                                                    "models.baselines"):
            tree = ast.parse(path.read_text())
            names = {a.name for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names}
            names |= {node.module or "" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
            assert not any(n.split(".")[0] == "torch" for n in names), name
