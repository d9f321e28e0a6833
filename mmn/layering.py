"""The package's layering, read from the code: which module imports which, and does that follow the
table in :mod:`mmn`'s docstring?

``python -m mmn.layering`` prints every module with its layer, its length and the mmn modules it
imports, then any import that breaks the rule: a module imports only from layers below its own, and
within its layer only from modules listed before it. ``tests/test_layering.py`` runs the same check
and also fails on an import cycle or an mmn import placed inside a function.

Example:
    >>> from mmn.layering import declared_layers, module_imports, violations
    >>> layers = declared_layers()            # {"foundations": ["errors", ...], ...}
    >>> violations(layers, module_imports())  # [] when the code follows the table
    []
"""

from __future__ import annotations

import argparse
import ast
import re
from dataclasses import dataclass, field
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent


@dataclass
class ModuleImports:
    """What one module of the package imports from the package."""

    name: str                                   # dotted below mmn, e.g. "world" or "city.route"
    path: Path
    lines: int
    top: set = field(default_factory=set)       # mmn modules imported at module level
    inner: list = field(default_factory=list)   # (line, module) imported inside a function or class


def declared_layers(doc: str | None = None) -> dict[str, list[str]]:
    """The layer table of the package docstring: ``{layer: [module, ...]}``, lowest layer first.

    The table's rows look like ``foundations   errors, utils, geometry`` between two ``====`` rules
    of a reStructuredText simple table whose header row starts with ``layer``.
    """
    if doc is None:
        import mmn

        doc = mmn.__doc__ or ""
    lines = doc.splitlines()
    start = next(i for i, ln in enumerate(lines) if re.match(r"^\s*layer\s{2,}", ln))
    layers: dict[str, list[str]] = {}
    for ln in lines[start + 2:]:
        if ln.strip().startswith("==="):
            break
        parts = re.split(r"\s{2,}", ln.strip(), maxsplit=1)
        if len(parts) == 2:
            layers[parts[0]] = [m.strip(" `") for m in parts[1].split(",") if m.strip()]
        elif parts and parts[0] and layers:                      # a continuation line
            last = list(layers)[-1]
            layers[last] += [m.strip(" `") for m in parts[0].split(",") if m.strip()]
    return layers


def _module_name(path: Path, package_dir: Path) -> str:
    rel = path.relative_to(package_dir).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom, package_dir: Path) -> list[str]:
    """The mmn modules an ``from ... import ...`` names (dotted below mmn)."""
    if node.level == 0:
        if not (node.module or "").startswith("mmn"):
            return []
        base = node.module.split(".")[1:]
    else:
        here = importer.split(".") if importer else []
        package = here if is_package else here[:-1]
        base = package[:len(package) - (node.level - 1)] + (node.module.split(".") if node.module else [])
    out = []
    for alias in node.names:
        candidate = ".".join(base + [alias.name])
        if (package_dir / Path(*candidate.split("."))).with_suffix(".py").exists() or \
                (package_dir / Path(*candidate.split(".")) / "__init__.py").exists():
            out.append(candidate)
        elif base:
            out.append(".".join(base))
    return out


def module_imports(package_dir: Path = PACKAGE_DIR) -> dict[str, ModuleImports]:
    """Every module of the package with the mmn modules it imports (parsed, nothing imported)."""
    result = {}
    for path in sorted(package_dir.rglob("*.py")):
        name = _module_name(path, package_dir)
        text = path.read_text()
        info = ModuleImports(name or "__init__", path, len(text.splitlines()))
        tree = ast.parse(text, filename=str(path))
        nested = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                nested.update(id(n) for n in ast.walk(node) if n is not node)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                targets = _resolve(name, path.name == "__init__.py", node, package_dir)
            elif isinstance(node, ast.Import):
                targets = [".".join(a.name.split(".")[1:]) for a in node.names
                           if a.name.startswith("mmn.")]
            else:
                continue
            targets = [t for t in targets if t and t != name]
            if id(node) in nested:
                info.inner += [(node.lineno, t) for t in targets]
            else:
                info.top.update(targets)
        result[info.name] = info
    return result


def layer_of(module: str, layers: dict[str, list[str]]) -> tuple[int, int] | None:
    """(layer index, position in the layer) of a module or of the subpackage that holds it."""
    for li, members in enumerate(layers.values()):
        for mi, member in enumerate(members):
            if module == member or module.startswith(member + "."):
                return li, mi
    return None


def violations(layers: dict[str, list[str]], imports: dict[str, ModuleImports]) -> list[str]:
    """Every import that breaks the table's rule, and every module the table does not place."""
    out = []
    for name, info in sorted(imports.items()):
        if name in ("__init__", "__main__", "layering"):
            continue
        here = layer_of(name, layers)
        if here is None:
            out.append(f"{name}: not in the layer table of mmn/__init__.py")
            continue
        for target in sorted(info.top | {t for _, t in info.inner}):
            there = layer_of(target, layers)
            if there is None or target == "__init__":
                continue
            same_unit = here == there                 # two parts of one subpackage
            if not same_unit and there >= here:
                out.append(f"{name} ({list(layers)[here[0]]}) imports {target} "
                           f"({list(layers)[there[0]]}): not below it")
        for line, target in info.inner:
            out.append(f"{name}:{line}: imports {target} inside a function")
    return out


def import_cycles(imports: dict[str, ModuleImports]) -> list[list[str]]:
    """The cycles of the module-level import graph (each as a list of modules, first repeated)."""
    graph = {n: sorted(t for t in i.top if t in imports) for n, i in imports.items()}
    cycles, state, stack = [], {}, []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in graph[n]:
            if state.get(m) == 1:
                cycles.append(stack[stack.index(m):] + [m])
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    return cycles


def table(layers: dict[str, list[str]], imports: dict[str, ModuleImports]) -> str:
    rows = [f"{'layer':<12} {'module':<26} {'lines':>6}  imports (mmn)"]
    placed = set()
    for layer, members in layers.items():
        for member in members:
            for name in sorted(n for n in imports if n == member or n.startswith(member + ".")):
                placed.add(name)
                info = imports[name]
                rows.append(f"{layer:<12} {name:<26} {info.lines:>6}  "
                            f"{', '.join(sorted(info.top)) or '-'}")
    for name in sorted(set(imports) - placed):
        rows.append(f"{'(none)':<12} {name:<26} {imports[name].lines:>6}  "
                    f"{', '.join(sorted(imports[name].top)) or '-'}")
    return "\n".join(rows)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    ap = argparse.ArgumentParser(prog=prog or "python -m mmn.layering", description=(
        "Print every mmn module with its layer, lines and imports; list the imports that break the "
        "layer table of the package docstring (exit status 1 if any)."))
    ap.parse_args(argv)
    layers, imports = declared_layers(), module_imports()
    print(table(layers, imports))
    problems = violations(layers, imports) + [" -> ".join(c) + ": import cycle"
                                              for c in import_cycles(imports)]
    print("\n" + ("\n".join(problems) if problems else "every import follows the layer table"))
    return 1 if problems else 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
