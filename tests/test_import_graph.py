"""The package's import graph has no cycles, counting imports inside functions too (a lazy import that
closes a cycle still couples the two modules both ways) and names imported through a package's lazy
exports (``from pfp_rl.models import build_model`` is an import of ``pfp_rl.models.pfp_model``)."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "pfp_rl"


def _module_name(file: Path, package: Path) -> str:
    parts = file.relative_to(package.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def lazy_exports(file: Path) -> dict[str, str]:
    """The ``_EXPORTS`` literal of a package's ``__init__.py`` (name -> defining module), {} without one;
    ``**{name: module for name in NAMES}`` entries are expanded when NAMES is a tuple literal there."""
    tree = ast.parse(file.read_text())
    constants = {node.targets[0].id: node.value for node in tree.body
                 if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name)}
    value = constants.get("_EXPORTS")
    if not isinstance(value, ast.Dict):
        return {}
    exports: dict[str, str] = {}
    for key, item in zip(value.keys, value.values):
        if key is not None:
            exports[ast.literal_eval(key)] = ast.literal_eval(item)
        elif isinstance(item, ast.DictComp):  # {name: "module" for name in NAMES}
            names = ast.literal_eval(constants[item.generators[0].iter.id])
            exports.update(dict.fromkeys(names, ast.literal_eval(item.value)))
    return exports


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    """Module -> the package's modules it imports anywhere in its file (``from a import b`` counts a.b
    when b is a module, and the module defining b when a's ``__init__`` exports it lazily)."""
    files = {_module_name(f, package): f for f in package.rglob("*.py")}
    exports = {name: lazy_exports(file) for name, file in files.items() if file.name == "__init__.py"}
    graph: dict[str, set[str]] = {name: set() for name in files}
    for name, file in files.items():
        here = name if file.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = here.split(".")[: len(here.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
                targets += [exports.get(base, {}).get(alias.name, base) for alias in node.names]
            else:
                continue
            graph[name] |= {t for t in targets if t in files and t != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_package_has_no_import_cycles():
    graph = import_graph()
    assert len(graph) > 40 and "pfp_rl.models.perception" in graph["pfp_rl.models.pfp_model"]
    assert cycles(graph) == []


def test_a_cycle_is_found_even_through_a_lazy_import(tmp_path):
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("from pkg import b\n")
    (package / "b.py").write_text("def f():\n    from pkg.c import g\n")
    (package / "c.py").write_text("from . import a\n")
    assert cycles(import_graph(package)) == [["pkg.a", "pkg.b", "pkg.c"]]


def test_a_cycle_through_a_lazy_export_is_found(tmp_path):
    package = tmp_path / "pkg"
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "sub" / "__init__.py").write_text('_EXPORTS = {"f": "pkg.sub.impl"}\n')
    (package / "sub" / "impl.py").write_text("from pkg.user import g\n")
    (package / "user.py").write_text("def g():\n    from pkg.sub import f\n")
    assert cycles(import_graph(package)) == [["pkg.sub.impl", "pkg.user"]]


def test_every_lazy_export_names_a_module_of_the_package():
    for name, file in ((n, f) for n, f in ((_module_name(f, PACKAGE), f) for f in PACKAGE.rglob("__init__.py"))):
        modules = set(lazy_exports(file).values())
        missing = [m for m in modules if not (PACKAGE.parent / Path(*m.split("."))).with_suffix(".py").exists()
                   and not (PACKAGE.parent / Path(*m.split(".")) / "__init__.py").exists()]
        assert not missing, f"{name} exports names from modules that do not exist: {missing}"
