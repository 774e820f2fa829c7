"""What a piece of clothreg can import, read statically (the AST, nothing is imported).

A walk starts at *units*: a module's top level (what importing it runs) or one of its
top-level functions or classes. From a unit it follows the module-level functions and
classes the unit names, the methods of those classes that any walked code names, and
every import the unit's code holds (inside functions too, and
``importlib.import_module("literal")``): ``from m import f`` goes on to ``m``'s top level
and ``f``, while ``import m`` or a submodule imported by name reads ``m`` whole. Modules
are found by their files under ``src``, so moved or new modules need no list here.
"""

from __future__ import annotations

import ast
import functools
import importlib.metadata
import re
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path

PACKAGE = "clothreg"
TOP, WHOLE = "", "*"  # the unit of a module's top level; of all of it
# Import names of distributions named otherwise, for packages not installed here.
UNINSTALLED_ALIASES = {"cv2": "opencv-python", "sklearn": "scikit-learn", "yaml": "pyyaml",
                       "PIL": "pillow", "OpenGL": "PyOpenGL"}
Unit = tuple[str, str]  # (module, TOP | WHOLE | a top-level name)


def module_file(name: str, src: Path) -> Path | None:
    base = src.joinpath(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


@functools.cache
def parse(name: str, src: Path) -> ast.Module:
    path = module_file(name, src)
    return ast.parse(path.read_text(), str(path))


def definitions(tree: ast.Module) -> dict[str, ast.AST]:
    """The module's top-level functions and classes by name."""
    return {node.name: node for node in tree.body
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef)}


def binds(tree: ast.Module, name: str) -> bool:
    """Whether a module's top level binds ``name`` (def, class, assignment or import)."""
    for node in tree.body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            bound = {(alias.asname or alias.name).split(".")[0] for alias in node.names}
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            bound = {node.name}
        else:
            bound = {n.id for n in ast.walk(node)
                     if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}
        if name in bound:
            return True
    return False


def lazy_home(package: str, name: str, src: Path) -> str | None:
    """The submodule from which a package's module ``__getattr__`` would load ``name``."""
    tree = parse(package, src)
    if binds(tree, name) or not binds(tree, "__getattr__"):
        return None
    for path in sorted(module_file(package, src).parent.glob("*.py")):
        child = f"{package}.{path.stem}"
        if path.stem != "__init__" and binds(parse(child, src), name):
            return child
    return None


def walk(roots: Iterable[ast.AST], skip=lambda node: False) -> Iterator[ast.AST]:
    """The nodes under ``roots``, not descending into those ``skip`` names. The function a
    subcommand dispatches to (``set_defaults(func=run)``, ``add_command(sub, name, run,
    ...)``) is skipped: only the command that runs calls its function."""
    stack = list(roots)
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "set_defaults":
            continue
        if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "add_command":
            stack += [*node.args[:2], *node.args[3:], *node.keywords]
            continue
        yield node
        if not skip(node):
            stack += list(ast.iter_child_nodes(node))
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):  # run at definition
            stack += [*node.decorator_list, *node.args.defaults, *node.args.kw_defaults]


def is_function(node: ast.AST) -> bool:
    return isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)


def is_dunder(name: str) -> bool:
    return name.startswith("__") and name.endswith("__")


def unit_code(unit: Unit, src: Path) -> tuple[list[ast.AST], dict[str, Unit]]:
    """The nodes a unit runs, and the methods of its class that run only when some code
    names them (``obj.method``), by name."""
    module, name = unit
    tree = parse(module, src)
    if name == WHOLE:
        return list(walk([tree])), {}
    if name == TOP:
        return list(walk(tree.body, is_function)), {}
    owner, _, method = name.partition(".")
    node = definitions(tree).get(owner)
    if method and node is not None:
        node = next((n for n in node.body if getattr(n, "name", None) == method), None)
    if node is None:  # an assignment or a re-export: the module's top level holds it
        return [], {}
    if not isinstance(node, ast.ClassDef) or method:
        return list(walk([node])), {}
    methods = {n.name: n for n in node.body if is_function(n) and not is_dunder(n.name)}
    parts = [*node.decorator_list, *node.bases, *node.keywords, *node.body]
    nodes = list(walk(parts, lambda n: n in methods.values()))
    return nodes, {m: (module, f"{owner}.{m}") for m in methods}


def absolute(module: str, node: ast.ImportFrom, src: Path) -> str:
    if not node.level:
        return node.module or ""
    parts = module.split(".")
    is_package = module_file(module, src).name == "__init__.py"
    parts = parts[: len(parts) - node.level + is_package]
    return ".".join([*parts, node.module] if node.module else parts)


def imports(module: str, nodes: Iterable[ast.AST], src: Path) -> Iterator[tuple[str, str]]:
    """(module, name) pairs that ``nodes`` import; name is WHOLE for ``import m``."""
    for node in nodes:
        if isinstance(node, ast.Import):
            yield from ((alias.name, WHOLE) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = absolute(module, node, src)
            yield from ((base, alias.name) for alias in node.names)
        elif (isinstance(node, ast.Call) and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)
              and (getattr(node.func, "attr", None) == "import_module"
                   or getattr(node.func, "id", None) in ("import_module", "__import__"))):
            yield node.args[0].value, WHOLE


def with_parents(name: str) -> list[str]:
    """Importing ``a.b.c`` runs ``a``, ``a.b`` and ``a.b.c``."""
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def targets(module: str, name: str, src: Path) -> list[Unit]:
    """The clothreg units that ``from module import name`` (``import module`` for
    WHOLE, which is also ``*``) runs."""
    units = [(parent, TOP) for parent in with_parents(module) if module_file(parent, src)]
    if not module_file(module, src):
        return units
    if name == WHOLE:
        return [*units, (module, WHOLE)]
    if module_file(f"{module}.{name}", src):  # a submodule, used as an object
        return [*units, (f"{module}.{name}", WHOLE)]
    home = lazy_home(module, name, src)
    return [*units, *targets(home, name, src)] if home else [*units, (module, name)]


def reachable_imports(entries: Iterable[Unit], src: Path) -> dict[str, str]:
    """Every module (and clothreg unit, as ``module:name``) that a walk from ``entries``
    may import, each with the unit that imports it first (for messages).

    A method counts once any walked code names it (``x.name``) on any object: a static
    walk cannot tell which class ``x`` is."""
    importer: dict[str, str] = {}
    named: set[str] = set()  # attribute names the walked code uses
    waiting: dict[str, list[Unit]] = {}  # methods of reached classes not yet named
    todo = [(unit, "") for unit in entries]
    while todo:
        unit, by = todo.pop()
        label = f"{unit[0]}:{unit[1]}"
        if label in importer:
            continue
        importer[label] = by
        nodes, methods = unit_code(unit, src)
        for method, method_unit in methods.items():
            if method in named:
                todo.append((method_unit, label))
            else:
                waiting.setdefault(method, []).append(method_unit)
        defs = definitions(parse(unit[0], src))
        for node in nodes:
            if isinstance(node, ast.Name) and node.id in defs:
                todo.append(((unit[0], node.id), label))
            elif isinstance(node, ast.Attribute) and node.attr not in named:
                named.add(node.attr)
                todo += [(method_unit, label) for method_unit in waiting.pop(node.attr, [])]
        for module, name in imports(unit[0], nodes, src):
            if module.split(".")[0] == PACKAGE:
                todo += [(target, label) for target in targets(module, name, src)]
            else:
                for parent in with_parents(module):
                    importer.setdefault(parent, label)
    return importer


def import_chain(importer: dict[str, str], name: str) -> str:
    """``name <- unit <- unit ...``: who imports ``name``, back to an entry."""
    chain = [name]
    while importer.get(chain[-1]) and len(chain) < 100:
        chain.append(importer[chain[-1]])
    return " <- ".join(chain)


def third_party(modules: Iterable[str]) -> set[str]:
    """Top-level import names outside the standard library and clothreg."""
    tops = {re.split(r"[.:]", name)[0] for name in modules}
    return {t for t in tops if t and t != PACKAGE and t not in sys.stdlib_module_names}


def distribution_key(name: str) -> str:
    """The PEP 503 normal form: PyYAML, pyyaml and py_yaml are one distribution."""
    return re.sub(r"[-_.]+", "-", name).lower()


@functools.cache
def installed_distributions() -> dict[str, list[str]]:
    return importlib.metadata.packages_distributions()


def distributions(import_name: str) -> set[str]:
    """The distributions that can provide an import name (sklearn -> scikit-learn):
    those installed here, else a known alias, else the name itself."""
    found = installed_distributions().get(import_name) or [
        UNINSTALLED_ALIASES.get(import_name, import_name)]
    return {distribution_key(d) for d in found}


def missing_from(provided: set[str], modules: Iterable[str]) -> list[str]:
    """Third-party import names among ``modules`` that no distribution in ``provided``
    (normalised names) provides."""
    return sorted(t for t in third_party(modules) if not distributions(t) & provided)
