"""Import cycles between packcool's modules, read from the source (every import statement, also those
inside functions and under ``if TYPE_CHECKING``), without importing anything.

    python scripts/import_cycles.py            # prints each cycle; exit 1 if there is one
    python scripts/import_cycles.py --json     # {"modules": N, "cycles": [[a, b, ..., a], ...]}
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("packcool_ros", "packcool_sim", "packcool_controller", "packcool_trainer", "packcool_bag")


def project_modules(repo: Path = REPO) -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the product packages."""
    modules = {}
    for package in PACKAGES:
        for path in sorted((repo / package / package).rglob("*.py")):
            parts = path.relative_to(repo / package).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def imported_modules(path: Path, module: str, known: set[str]) -> set[str]:
    """The project modules that ``module`` (the file at ``path``) imports anywhere in its source."""
    found: set[str] = set()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            # `from a import b`: the submodule a.b where b is one, else a itself (which defines b)
            names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names]
        else:
            continue
        for name in names:
            while name and name not in known:       # `import a.b.c` imports a.b.c, or the module that defines c
                name = name.rpartition(".")[0]
            if name and name != module:
                found.add(name)
    return found


def import_graph(repo: Path = REPO) -> dict[str, set[str]]:
    modules = project_modules(repo)
    return {name: imported_modules(path, name, set(modules)) for name, path in modules.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every elementary cycle, each once, starting at its smallest module name ([a, b, ..., a])."""
    found = []
    for start in sorted(graph):
        stack = [(start, [start])]
        while stack:
            node, path = stack.pop()
            for target in sorted(graph[node]):
                if target == start:
                    found.append([*path, start])
                elif target > start and target not in path:
                    stack.append((target, [*path, target]))
    return sorted(found, key=lambda cycle: (len(cycle), cycle))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON instead of one line per cycle")
    args = parser.parse_args(argv)
    graph = import_graph()
    found = cycles(graph)
    if args.json:
        print(json.dumps({"modules": len(graph), "cycles": found}))
    else:
        for cycle in found:
            print(" -> ".join(cycle))
        print(f"{len(found)} import cycle(s) among {len(graph)} modules")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
