"""The package's import graph has no cycles (STYLE.md, "Ours": envs and modules at the bottom, the trainer on top).

The graph is read from the source with ``ast``: every ``import`` and ``from ... import`` of a ``qtopt_torchrl``
module, at module level or inside a function (a deferred import still ties the two modules together). An edge
goes to the module imported; ``from package import name`` goes to ``package.name`` where that is a module, else
to the package (its ``__init__``): importing ``__version__`` from the package whose ``__init__`` imports you is a
cycle. Run this file as a script to print the graph's cycles.
"""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "qtopt_torchrl"


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    """``{module: the package modules it imports}`` over ``package/**/*.py``."""
    root = package.parent
    modules = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        name = ".".join(parts[:-1] if is_package else parts)
        modules[name] = (path, is_package)

    def known(name: str) -> str | None:  # the module itself, else its nearest enclosing package module
        while name not in modules and "." in name:
            name = name.rsplit(".", 1)[0]
        return name if name in modules else None

    graph = {}
    for name, (path, is_package) in modules.items():
        here = name.split(".") if is_package else name.split(".")[:-1]  # the package relative imports start from
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(here[: len(here) - node.level + 1] + ([node.module] if node.module else []))
                targets |= {f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names}
        graph[name] = {m for m in map(known, (t for t in targets if t.split(".")[0] == package.name)) if m and m != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every elementary cycle, each once, starting at its smallest module (the graph is small)."""
    found = []

    def walk(start, node, path):
        for nxt in sorted(graph[node]):
            if nxt == start:
                found.append(path)
            elif nxt > start and nxt not in path:
                walk(start, nxt, path + [nxt])

    for start in sorted(graph):
        walk(start, start, [start])
    return sorted(found, key=lambda c: (len(c), c))


def test_the_graph_sees_deferred_and_package_imports(tmp_path):
    package = tmp_path / "qtopt_torchrl"
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text("__version__ = '1'\n\ndef train():\n    from qtopt_torchrl.sub import a\n")
    (package / "sub" / "__init__.py").write_text("")
    (package / "sub" / "a.py").write_text("def f():\n    from qtopt_torchrl import __version__\nfrom . import b\n")
    (package / "sub" / "b.py").write_text("import os\n")
    graph = import_graph(package)
    assert graph == {"qtopt_torchrl": {"qtopt_torchrl.sub.a"}, "qtopt_torchrl.sub": set(),
                     "qtopt_torchrl.sub.a": {"qtopt_torchrl", "qtopt_torchrl.sub.b"}, "qtopt_torchrl.sub.b": set()}
    assert cycles(graph) == [["qtopt_torchrl", "qtopt_torchrl.sub.a"]]


def test_the_package_has_no_import_cycles():
    graph = import_graph()
    assert "qtopt_torchrl.trainer" in graph and "qtopt_torchrl.config" in graph["qtopt_torchrl.trainer"]
    found = cycles(graph)
    assert not found, "import cycles:\n" + "\n".join(" -> ".join(c + c[:1]) for c in found)


def test_config_checks_import_nothing_of_the_trainers_or_ray():
    """The config checks sit below the trainers: the command line (``cli``) picks the trainer."""
    graph = import_graph()

    def reachable(start):
        seen, todo = set(), [start]
        while todo:
            for nxt in graph[todo.pop()] - seen:
                seen.add(nxt)
                todo.append(nxt)
        return seen

    below_config = reachable("qtopt_torchrl.config")
    assert not below_config & {"qtopt_torchrl.trainer", "qtopt_torchrl.distributed", "qtopt_torchrl.distributed.trainer",
                               "qtopt_torchrl.cli", "qtopt_torchrl.sweeps"}, below_config
    assert "qtopt_torchrl.distributed" not in reachable("qtopt_torchrl.trainer")


def test_the_readme_names_every_module():
    """README's "How it is built" tree names every module of the package (and the C kernel)."""
    readme = (PACKAGE.parent / "README.md").read_text()
    start = readme.index("```\nqtopt_torchrl/\n")
    tree = readme[start:readme.index("```", start + 3)]
    files = [p for p in PACKAGE.rglob("*") if p.suffix in (".py", ".c") and p.stem not in ("__init__", "__main__")]
    missing = sorted(str(p.relative_to(PACKAGE)) for p in files if p.name not in tree)
    assert not missing, f"README's module tree does not name {missing}"
    packages = sorted(p.parent.name + "/" for p in PACKAGE.rglob("__init__.py") if p.parent != PACKAGE)
    assert all(f"  {name}" in tree for name in packages), packages


if __name__ == "__main__":
    graph = import_graph()
    found = cycles(graph)
    print(f"{len(graph)} modules, {sum(map(len, graph.values()))} imports, {len(found)} cycles")
    for cycle in found:
        print(" -> ".join(cycle + cycle[:1]))


def test_every_benchmark_script_imports():
    """Each ``benchmarks/*.py`` imports (in a fresh interpreter, as ``python benchmarks/x.py`` would): a name a
    benchmark takes from another one or from the package, renamed or removed there, fails here, not in a user's run."""
    import subprocess
    import sys

    benchmarks = PACKAGE.parent / "benchmarks"
    script = ("import importlib, sys; sys.path.insert(0, sys.argv[1]); "
              "[importlib.import_module(name) for name in sys.argv[2:]]")
    names = sorted(p.stem for p in benchmarks.glob("*.py"))
    assert len(names) >= 10
    proc = subprocess.run([sys.executable, "-c", script, str(benchmarks), *names], capture_output=True, text=True,
                          cwd=PACKAGE.parent, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
