"""The package's architecture, read from its source with ``ast`` (nothing is imported): every
module in its layer, no import cycles, no private name taken from another module, no module
importing the root package, no long functions.

Every import counts: module level and inside functions (lazy), ``import x`` and
``from x import y``, relative ones resolved. ``from pkg import name`` depends on the submodule
``pkg.name`` where there is one, else on ``pkg``. Each test lists every offender it finds.
"""

from __future__ import annotations

import ast
import importlib.util
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

#: The layers, lowest first. A module may import from its own layer or a lower one; the root
#: ``exdof/__init__.py`` is a facade above them all and may import anything.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("exdof._version", "exdof.errors", "exdof.provenance", "exdof.images"),  # leaf utilities
    ("exdof.geometry",),  # lenses, the dual-fisheye camera and VCR, SE(3), the UR3e's kinematics
    ("exdof.viz",),  # figures
    ("exdof.data",),  # the dataset format, importers, samples (VCR + DoF expansion + masks)
    ("exdof.sim",),  # worlds, rendering; sim.collect writes datasets
    ("exdof.models",),  # networks, checkpoints, the shipped weights
    ("exdof.train",),
    ("exdof.control",),
    ("exdof.hardware",),  # a real UR arm over RTDE, its safety limits, cameras (a Robot for control)
    ("exdof.eval",),
    ("exdof.reproduce",),  # data -> train -> eval -> report, and its bundle
    ("exdof.cli", "exdof.assets"),  # commands; assets' __main__ is a script
)
#: Imports the layers would allow but the design forbids: (importer, imported) package prefixes.
#: A controller, and the hardware it drives, runs without the training code.
FORBIDDEN = (("exdof.control", "exdof.train"), ("exdof.hardware", "exdof.train"))
#: Functions that may be longer than MAX_LINES: declarative model builders, one statement per part.
LONG_ALLOWED = {"exdof.sim.ur3e:add_ur3e"}
MAX_LINES = 80


@dataclass(frozen=True)
class Import:
    """One imported module (and name) at one place of the importer's source."""

    importer: str
    target: str  # the module depended on
    name: str | None  # the name taken from it (``from target import name``), if any
    line: int
    lazy: bool  # inside a function or class body
    from_root: bool  # written ``from <package root> import ...``

    def where(self) -> str:
        what = f"{self.target}.{self.name}" if self.name else self.target
        return f"{self.importer}:{self.line} imports {what}{' (lazy)' if self.lazy else ''}"


def find_modules(src: Path, package: str) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under ``src/package`` (a package is named by
    its ``__init__.py``)."""
    out = {}
    for path in sorted((src / package).rglob("*.py")):
        parts = path.relative_to(src).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def find_imports(modules: dict[str, Path], package: str) -> list[Import]:
    """Every import of a module of ``package`` by a module of ``modules``."""
    out = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        base = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node, lazy in _walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if _inside(alias.name, package):
                        out.append(Import(name, _owner(alias.name, modules), None, node.lineno, lazy, False))
            elif isinstance(node, ast.ImportFrom):
                module = node.module or ""
                if node.level:
                    parts = base.split(".")
                    module = ".".join(parts[: len(parts) - node.level + 1] + ([module] if module else []))
                if not _inside(module, package):
                    continue
                for alias in node.names:
                    sub = f"{module}.{alias.name}"
                    target, taken = (sub, None) if sub in modules else (_owner(module, modules), alias.name)
                    out.append(Import(name, target, taken, node.lineno, lazy, module == package))
    return out


def _walk(tree: ast.Module):
    """``(node, lazy)`` for every node; lazy: inside a function or class body."""
    stack = [(child, False) for child in ast.iter_child_nodes(tree)]
    while stack:
        node, lazy = stack.pop()
        yield node, lazy
        inner = lazy or isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef | ast.Lambda)
        stack.extend((child, inner) for child in ast.iter_child_nodes(node))


def _inside(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _owner(module: str, modules: dict[str, Path]) -> str:
    """The longest known module that ``module`` names or lies in."""
    while module not in modules and "." in module:
        module = module.rpartition(".")[0]
    return module


def layer_of(module: str) -> int | None:
    for i, prefixes in enumerate(LAYERS):
        if any(_inside(module, p) for p in prefixes):
            return i
    return None


def _is_private(part: str) -> bool:
    return part.startswith("_") and not (part.startswith("__") and part.endswith("__"))


# ---------------------------------------------------------------------- the checks
def unlayered(modules: dict[str, Path], package: str) -> list[str]:
    return [f"{m}: in no layer of LAYERS" for m in modules if m != package and layer_of(m) is None]


def layer_violations(imports: list[Import], package: str) -> list[str]:
    bad = []
    for imp in imports:
        if imp.importer == package:
            continue  # the facade
        src, dst = layer_of(imp.importer), layer_of(imp.target)
        if src is not None and dst is not None and dst > src:
            bad.append(f"{imp.where()}: layer {dst} above the importer's {src}")
        for a, b in FORBIDDEN:
            if _inside(imp.importer, a) and _inside(imp.target, b):
                bad.append(f"{imp.where()}: {a} never imports {b}")
    return bad


def private_imports(imports: list[Import]) -> list[str]:
    """A private name taken from another module, or a private module imported from outside the
    package that holds it (``exdof.sim._gl`` is for ``exdof.sim.*``; ``exdof._version`` for all)."""
    bad = []
    for imp in imports:
        if imp.name is not None and _is_private(imp.name):
            bad.append(f"{imp.where()}: a private name of another module")
        parts = imp.target.split(".")
        for i, part in enumerate(parts):
            owner = ".".join(parts[:i])
            if _is_private(part) and not _inside(imp.importer, owner):
                bad.append(f"{imp.where()}: a private module of {owner}")
    return bad


def private_attributes(modules: dict[str, Path]) -> list[str]:
    """``obj._name`` in a module that defines no ``_name`` itself, where another module of the
    package does (a private method or attribute used across modules; third-party ones such as
    ``argparse._SubParsersAction`` are not the package's to judge)."""
    trees = {name: ast.parse(path.read_text()) for name, path in modules.items()}
    defined = {name: _private_definitions(tree) for name, tree in trees.items()}
    bad = []
    for name, tree in trees.items():
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _is_private(node.attr) and node.attr not in defined[name]:
                owners = sorted(m for m, names in defined.items() if node.attr in names)
                if owners:
                    bad.append(f"{name}:{node.lineno} uses {ast.unparse(node)}, private to {', '.join(owners)}")
    return bad


def _private_definitions(tree: ast.Module) -> set[str]:
    """The private names a module defines: functions, classes, variables, attributes, arguments."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            names.add(node.attr)
        elif isinstance(node, ast.arg):
            names.add(node.arg)
    return {n for n in names if _is_private(n)}


def root_imports(imports: list[Import], package: str) -> list[str]:
    """Imports of the root package (its ``__init__`` imports most of it) from inside it."""
    return [
        f"{imp.where()}: import the defining submodule, not the root {package}"
        for imp in imports
        if imp.importer != package and (imp.target == package or imp.from_root)
    ]


def cycles(imports: list[Import]) -> list[str]:
    """Every strongly connected component of more than one module (Tarjan's algorithm), with the
    imports that join it."""
    graph: dict[str, set[str]] = {}
    for imp in imports:
        if imp.target != imp.importer:
            graph.setdefault(imp.importer, set()).add(imp.target)
            graph.setdefault(imp.target, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(component)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [
        f"cycle {sorted(c)}: "
        + "; ".join(
            sorted({i.where() for i in imports if i.importer in c and i.target in c and i.importer != i.target})
        )
        for c in components
    ]


def long_functions(modules: dict[str, Path], allowed: set[str] = LONG_ALLOWED) -> list[str]:
    """Functions (methods and nested ones included) longer than MAX_LINES, ``def`` to last line."""
    bad = []
    for name, path in modules.items():
        for qual, node in _functions(ast.parse(path.read_text()), ""):
            n = node.end_lineno - node.lineno + 1
            if n > MAX_LINES and f"{name}:{qual}" not in allowed:
                bad.append(f"{name}:{qual} (line {node.lineno}) is {n} lines, more than {MAX_LINES}")
    return bad


def _functions(node: ast.AST, prefix: str):
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            qual = prefix + child.name
            if not isinstance(child, ast.ClassDef):
                yield qual, child
            yield from _functions(child, qual + ".")


#: A transform or rotation between two frames: ``T_world_from_camera`` (STYLE.md), never
#: ``T_world_camera``. One-frame names (``T_c``, ``T_l``, ``T_ad``) are not frame pairs.
_FRAME_PAIR = re.compile(r"^[TR]_[A-Za-z0-9]+_[A-Za-z0-9_]+$")


def frame_names(modules: dict[str, Path]) -> list[str]:
    """Names of a frame pair (variables, arguments, attributes, functions) not spelled
    ``X_a_from_b``."""
    bad = set()
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text())):
            ident = (
                node.id
                if isinstance(node, ast.Name)
                else node.arg
                if isinstance(node, ast.arg)
                else node.attr
                if isinstance(node, ast.Attribute)
                else node.name
                if isinstance(node, ast.FunctionDef | ast.ClassDef)
                else None
            )
            if ident and _FRAME_PAIR.match(ident) and "_from_" not in ident.lower():
                bad.add(f"{name}:{node.lineno} {ident}")
    return sorted(bad)


# ---------------------------------------------------------------------- exdof
def _exdof() -> tuple[dict[str, Path], list[Import]]:
    spec = importlib.util.find_spec("exdof")  # the exdof that tests import, without importing it
    assert spec is not None and spec.origin is not None
    modules = find_modules(Path(spec.origin).parents[1], "exdof")
    return modules, find_imports(modules, "exdof")


@pytest.fixture(scope="module")
def exdof_graph() -> tuple[dict[str, Path], list[Import]]:
    return _exdof()


def _fail_on(offenders: list[str], what: str) -> None:
    if offenders:
        pytest.fail(f"{len(offenders)} {what}:\n" + "\n".join(offenders), pytrace=False)


def test_every_module_is_in_a_layer(exdof_graph):
    modules, _ = exdof_graph
    _fail_on(unlayered(modules, "exdof"), "modules outside the layers")


def test_no_import_from_a_higher_layer(exdof_graph):
    _, imports = exdof_graph
    _fail_on(layer_violations(imports, "exdof"), "imports against the layers")


def test_no_import_cycles(exdof_graph):
    _, imports = exdof_graph
    _fail_on(cycles(imports), "import cycles")


def test_no_private_name_of_another_module(exdof_graph):
    modules, imports = exdof_graph
    _fail_on(private_imports(imports) + private_attributes(modules), "private names used across modules")


def test_no_module_imports_the_root_package(exdof_graph):
    _, imports = exdof_graph
    _fail_on(root_imports(imports, "exdof"), "imports of the root package")


def test_no_long_functions(exdof_graph):
    modules, _ = exdof_graph
    _fail_on(long_functions(modules), "long functions")


def test_frame_names_are_spelled_a_from_b(exdof_graph):
    modules, _ = exdof_graph
    _fail_on(frame_names(modules), "frame names not spelled X_a_from_b")


# ---------------------------------------------------------------------- the checks can fail
def test_the_checks_find_each_kind_of_offender(tmp_path):
    """A small package with one offender of each kind: each check names it, and only it."""
    files = {
        "exdof/__init__.py": "from exdof.cli import run\n",
        "exdof/errors.py": "import exdof.geometry\n",  # layer 0 importing layer 1
        "exdof/geometry/__init__.py": "from . import lenses\n",
        "exdof/geometry/lenses.py": "def f():\n    from exdof.geometry import se3\n",
        "exdof/geometry/se3.py": "from .lenses import _impl\n",  # private name; cycle with lenses
        "exdof/geometry/_fast.py": "class Cam:\n    def _rays(self):\n        return self._rays\n",
        "exdof/sim/_gl.py": "",
        "exdof/sim/world.py": "from exdof.sim import _gl\nfrom exdof.geometry import _fast\n_fast.Cam()._rays()\n",
        "exdof/control/robot.py": "from exdof import errors\nimport exdof.train.run\n",
        "exdof/train/run.py": "def train():\n" + "    pass\n" * MAX_LINES,
        "exdof/cli/__init__.py": "def run():\n    pass\n",
        "exdof/loose.py": "",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    modules = find_modules(tmp_path, "exdof")
    imports = find_imports(modules, "exdof")
    assert unlayered(modules, "exdof") == ["exdof.loose: in no layer of LAYERS"]
    layers = sorted(layer_violations(imports, "exdof"))
    assert len(layers) == 2, layers
    assert layers[0].startswith("exdof.control.robot:2 imports exdof.train.run") and "never imports" in layers[0]
    assert layers[1].startswith("exdof.errors:1 imports exdof.geometry: layer 1 above the importer's 0")
    found = cycles(imports)
    assert len(found) == 1 and found[0].startswith("cycle ['exdof.geometry.lenses', 'exdof.geometry.se3']")
    assert "exdof.geometry.lenses:2 imports exdof.geometry.se3 (lazy)" in found[0]
    private = sorted(private_imports(imports))
    assert len(private) == 2, private  # exdof.sim._gl inside exdof.sim is allowed
    assert private[0].startswith("exdof.geometry.se3:1 imports exdof.geometry.lenses._impl")
    assert private[1].startswith("exdof.sim.world:2 imports exdof.geometry._fast")
    assert private_attributes(modules) == ["exdof.sim.world:3 uses _fast.Cam()._rays, private to exdof.geometry._fast"]
    assert [r.split(":")[0] for r in root_imports(imports, "exdof")] == ["exdof.control.robot"]
    assert long_functions(modules, allowed=set()) == [
        f"exdof.train.run:train (line 1) is {MAX_LINES + 1} lines, more than {MAX_LINES}"
    ]
    assert long_functions(modules, allowed={"exdof.train.run:train"}) == []
    assert frame_names(modules) == []
    bad = tmp_path / "exdof" / "geometry" / "frames.py"
    bad.write_text("def f(T_world_camera, T_a_from_b, T_c):\n    R_world_body = T_c\n    return T_a_from_b\n")
    assert frame_names(find_modules(tmp_path, "exdof")) == [
        "exdof.geometry.frames:1 T_world_camera",
        "exdof.geometry.frames:2 R_world_body",
    ]
