"""docs/architecture.md's rules, checked on the code's own structure.

The source of the backend (backend/yonosplat), the add-on (yonosplat_addon and the
extension's __init__.py) and the data generator (datagen/yonosplat_datagen) is parsed with
``ast``; every import statement, at module level or inside a function, relative or absolute,
and every string that names one of these modules (``importlib.import_module("...")``, a
child process's ``-m``), is an edge of one import graph. The rules:

- layers: every edge points to the importer's own group or to a lower layer of LAYERS
  (groups of one layer are siblings and do not import each other); the data generator may
  import only itself and the groups it lists; an import of one of our modules that does
  not exist fails, and so does a module that no group covers;
- bpy: only the add-on and the data generator import Blender's modules;
- torch: the TORCH_FREE groups load no torch when imported (module-level imports, followed
  through every module they load), and no import statement of the add-on outside its
  runner.py loads torch;
- one definition: every top-level function, class, UPPER_CASE constant and CamelCase type
  alias name (``_x`` counting as ``x``) is defined in one file across the three parts, except
  the ALLOWED_REPEATS below, each with its reason and the files it covers; no two module-level
  array constants in two files hold the same literal numbers.

docs/architecture.md ("What tests/test_architecture.py checks") states these rules and the map.

Each check is a function of a ``Tree``, so the self-tests at the bottom plant each kind of
violation in a small package under tmp_path and watch the check report it.
"""

from __future__ import annotations

import ast
import fnmatch
import re
import textwrap
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# ------------------------------------------------------------------------------- the map
# The one place that says where each module belongs. Entries are dotted module names; an
# entry covers the module and everything under it, the longest entry wins; ROOT_ONLY
# entries cover the package's __init__ alone (so a new backend module must be placed).

PACKAGES = {  # import name -> folder, relative to the repository root
    "yonosplat": "backend/yonosplat",
    "yonosplat_addon": "yonosplat_addon",
    "yonosplat_datagen": "datagen/yonosplat_datagen",
}
EXTENSION_FILE = "__init__.py"  # Blender's entry file of the extension, a module of the add-on
EXTENSION = "<extension>"

LAYERS = (  # bottom first; each layer is a dict of sibling groups
    {"base": ("yonosplat", "yonosplat.errors")},
    {"core": ("yonosplat.core",), "options": ("yonosplat.options",)},
    {"io": ("yonosplat.io",), "edit": ("yonosplat.edit",)},
    {"render": ("yonosplat.render",), "model": ("yonosplat.model",)},
    {"api": ("yonosplat.api", "yonosplat.reconstruction", "yonosplat.refine", "yonosplat.checkpoint",
             "yonosplat.weights", "yonosplat.precision")},
    {"data": ("yonosplat.data",)},
    {"evaluation": ("yonosplat.evaluation",)},
    {"train": ("yonosplat.train",), "worker": ("yonosplat.worker",)},
    {"commands": ("yonosplat.commands", "yonosplat.cli", "yonosplat.allocator", "yonosplat.worker.__main__")},
    {"addon": ("yonosplat_addon", EXTENSION)},
)
ROOT_ONLY = {"yonosplat"}
SEPARATE = {  # group -> (modules, the groups it may import besides itself)
    "datagen": (("yonosplat_datagen",), ("base", "core")),
}
TORCH_FREE = ("base", "core", "options", "io", "edit", "datagen")
TORCH = ("torch", "torchvision", "gsplat")
ADDON_TORCH_GATEWAY = "yonosplat_addon.runner"
BLENDER_MODULES = {"bpy", "bmesh", "mathutils", "gpu", "gpu_extras", "bpy_extras", "bl_ui", "bl_operators",
                   "addon_utils", "idprop", "aud", "freestyle", "_bpy"}
BLENDER_GROUPS = {"addon", "datagen"}

# Documented exceptions to the layering: (importer, imported) -> why.
ALLOWED_EDGES = {
    ("yonosplat", "yonosplat.api"):
        "the package root re-exports load_model and reconstruct lazily (PEP 562 __getattr__), so "
        "`import yonosplat` loads nothing; the name is a string, not an import",
    ("yonosplat", "yonosplat.reconstruction"): "the package root's lazy re-export of Reconstruction, as above",
    ("yonosplat.commands.make_data", "yonosplat_datagen"):
        "make-data runs the generator as a child process (`python -m yonosplat_datagen`) and checks that it is "
        "installed; it never imports it",
}

# Names defined more than once on purpose: name (without leading underscores) -> (why,
# the files allowed to define it). A definition elsewhere still fails.
BLENDER_MODULE_FILES = ("__init__.py", "yonosplat_addon/*.py", "yonosplat_addon/*/*.py")
COMMAND_FILES = ("backend/yonosplat/commands/*.py",)
ALLOWED_REPEATS = {
    "register": ("Blender calls register() of the extension and of each add-on module; cli.py calls "
                 "register(subparsers) of each command module", BLENDER_MODULE_FILES + COMMAND_FILES),
    "unregister": ("Blender calls unregister() of the extension and of each add-on module", BLENDER_MODULE_FILES),
    "run": ("each command module's entry, called by cli.py through set_defaults(func=run)", COMMAND_FILES),
    "main": ("a program's entry point: the CLI, the add-on's batch command, the generator",
             ("backend/yonosplat/cli.py", "yonosplat_addon/cli_command.py", "datagen/yonosplat_datagen/generate.py")),
    "build_parser": ("the argument parser of each program whose main() is allowed above",
                     ("backend/yonosplat/cli.py", "yonosplat_addon/cli_command.py")),
    "__all__": ("a module's export list", ("*",)),
    "__getattr__": ("a package's lazy exports (PEP 562): names that load a heavier module on first use",
                    ("backend/yonosplat/__init__.py", "backend/yonosplat/render/__init__.py")),
    "scene_key": ("the scene names on both sides of make-data's process boundary: the backend may not import "
                  "the generator; tests/test_make_data.py::test_scene_names_match_the_generator checks they agree",
                  ("backend/yonosplat/commands/make_data.py", "backend/yonosplat/data/*.py",
                   "datagen/yonosplat_datagen/generate.py")),
    "iter_scenes": ("each dataset reader's entry, chosen by the data folder's layout",
                    ("backend/yonosplat/data/*.py",)),
}

CONSTANT = re.compile(r"^_*[A-Z][A-Z0-9_]*$")  # UPPER_CASE
TYPE_NAME = re.compile(r"^_*[A-Z][a-z0-9]+[A-Za-z0-9]*$")  # a CamelCase assignment: a type alias


# ------------------------------------------------------------------------------- the graph

@dataclass(frozen=True)
class Import:
    source: str  # the importing module
    path: Path
    line: int
    target: str  # one of our modules (dotted), or the top-level name of another package
    internal: bool
    module_level: bool  # runs when the importing module is imported
    by_name: bool = False  # a string naming the module, not an import statement
    missing: bool = False  # names one of our packages but no module of it


@dataclass
class Tree:
    root: Path
    modules: dict[str, Path] = field(default_factory=dict)
    imports: list[Import] = field(default_factory=list)

    def rel(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()

    def where(self, item: Import) -> str:
        return f"{self.rel(item.path)}:{item.line}"

    def parents(self, module: str) -> list[str]:
        """Packages that importing ``module`` runs first (their __init__ files)."""
        parts = module.split(".")
        return [name for name in (".".join(parts[:i]) for i in range(1, len(parts))) if name in self.modules]

    def load_chain(self, module: str, wanted) -> list[str] | None:
        """The chain of module-level imports by which importing ``module`` loads a module for
        which ``wanted(name)`` holds, or None."""
        first = {module: None}
        queue = [module]
        while queue:
            current = queue.pop(0)
            if wanted(current):
                chain = [current]
                while first[chain[-1]] is not None:
                    chain.append(first[chain[-1]])
                return chain[::-1]
            nexts = list(self.parents(current)) + [i.target for i in self._loads.get(current, ())]
            for nxt in nexts:
                if nxt not in first:
                    first[nxt] = current
                    queue.append(nxt)
        return None

    def __post_init__(self):
        self._loads: dict[str, list[Import]] = {}

    def index(self):
        self._loads = defaultdict(list)
        for item in self.imports:
            if item.module_level and not item.by_name:
                self._loads[item.source].append(item)


def module_names(root: Path, packages=PACKAGES, extension_file=EXTENSION_FILE) -> dict[str, Path]:
    modules = {}
    if (root / extension_file).is_file():
        modules[EXTENSION] = root / extension_file
    for name, folder in packages.items():
        for path in sorted((root / folder).rglob("*.py")):
            parts = list(path.relative_to(root / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join([name, *parts])] = path
    return modules


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    inside = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            inside |= {id(sub) for stmt in node.body for sub in ast.walk(stmt)}
    return inside


def _module_level_nodes(tree: ast.Module) -> set[int]:
    """Nodes that run when the module is imported: outside any def (class bodies run)."""
    found = set()

    def visit(node):
        found.add(id(node))
        for child in ast.iter_child_nodes(node):
            if not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                visit(child)

    visit(tree)
    return found


def _docstrings(tree: ast.Module) -> set[int]:
    return {id(node.value) for node in ast.walk(tree)
            if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)}


def load_tree(root: Path = ROOT, packages=PACKAGES, extension_file=EXTENSION_FILE) -> Tree:
    tree = Tree(root, module_names(root, packages, extension_file))
    by_path = {path: name for name, path in tree.modules.items()}
    ours = tuple(packages)

    def ours_name(name: str) -> bool:
        return name.split(".")[0] in ours

    def resolve_absolute(name: str) -> tuple[str, bool]:
        """The longest of our modules that ``name`` names, and whether all of it exists."""
        parts = name.split(".")
        for i in range(len(parts), 0, -1):
            if ".".join(parts[:i]) in tree.modules:
                return ".".join(parts[:i]), i == len(parts)
        return name, False

    def resolve_relative(path: Path, level: int, module: str | None) -> str | None:
        folder = path.parent
        for _ in range(level - 1):
            folder = folder.parent
        base = folder.joinpath(*module.split(".")) if module else folder
        for candidate in (base.with_suffix(".py"), base / "__init__.py"):
            if candidate in by_path:
                return by_path[candidate]
        return None

    for source, path in tree.modules.items():
        syntax = ast.parse(path.read_text(), filename=str(path))
        top = _module_level_nodes(syntax)
        typing_only = _type_checking_nodes(syntax)
        docs = _docstrings(syntax)

        def add(node, target, internal, missing=False, by_name=False):
            tree.imports.append(Import(source, path, node.lineno, target, internal,
                                       id(node) in top and id(node) not in typing_only, by_name, missing))

        for node in ast.walk(syntax):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if ours_name(alias.name):
                        target, whole = resolve_absolute(alias.name)
                        add(node, target, True, missing=not whole)
                    else:
                        add(node, alias.name.split(".")[0], False)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = resolve_relative(path, node.level, node.module)
                    if base is None:
                        add(node, "." * node.level + (node.module or ""), True, missing=True)
                        continue
                elif ours_name(node.module):
                    base, whole = resolve_absolute(node.module)
                    if not whole:
                        add(node, node.module, True, missing=True)
                        continue
                else:
                    add(node, node.module.split(".")[0], False)
                    continue
                for alias in node.names:  # `from . import x`: x may be a module of its own
                    sub = f"{base}.{alias.name}" if base != EXTENSION else alias.name
                    add(node, sub if sub in tree.modules else base, True)
            elif (isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs
                  and re.fullmatch(r"[A-Za-z_][\w.]*", node.value) and ours_name(node.value)):
                target, whole = resolve_absolute(node.value)
                if whole:
                    add(node, target, True, by_name=True)
    tree.index()
    return tree


# ------------------------------------------------------------------------------- groups

def group_of(module: str) -> str | None:
    best, best_group = "", None
    for group, (names, _) in SEPARATE.items():
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > len(best):
                best, best_group = name, group
    for layer in LAYERS:
        for group, names in layer.items():
            for name in names:
                covers = module == name if name in ROOT_ONLY else (module == name or module.startswith(name + "."))
                if covers and len(name) > len(best):
                    best, best_group = name, group
    return best_group


def layer_of(group: str) -> int | None:
    return next((i for i, layer in enumerate(LAYERS) if group in layer), None)


def may_import(source_group: str, target_group: str) -> bool:
    if source_group == target_group:
        return True
    if source_group in SEPARATE:
        return target_group in SEPARATE[source_group][1]
    low, high = layer_of(target_group), layer_of(source_group)
    return low is not None and high is not None and low < high


# ------------------------------------------------------------------------------- the checks

def unmapped_modules(tree: Tree) -> list[str]:
    return [f"{tree.rel(path)}:1: {name} belongs to no group: add it to LAYERS in tests/test_architecture.py "
            "(and to docs/architecture.md) [rule: every module has a layer]"
            for name, path in tree.modules.items() if group_of(name) is None]


def missing_modules(tree: Tree) -> list[str]:
    return [f"{tree.where(i)}: {i.source} imports {i.target}, which is none of our modules "
            "[rule: imports name existing modules]" for i in tree.imports if i.missing]


def upward_imports(tree: Tree) -> list[str]:
    problems = []
    for item in tree.imports:
        if not item.internal or item.missing:
            continue
        source, target = group_of(item.source), group_of(item.target)
        if None in (source, target) or may_import(source, target):
            continue
        if (item.source, item.target) in ALLOWED_EDGES or (item.source, item.target.split(".")[0]) in ALLOWED_EDGES:
            continue
        how = "names" if item.by_name else "imports"
        problems.append(f"{tree.where(item)}: {item.source} (group {source}, layer {layer_of(source)}) {how} "
                        f"{item.target} (group {target}, layer {layer_of(target)}) "
                        "[rule: layers import only downward]")
    return problems


def blender_imports(tree: Tree) -> list[str]:
    return [f"{tree.where(i)}: {i.source} imports {i.target}; only the add-on and the data generator import "
            "Blender's modules [rule: the backend never imports bpy]"
            for i in tree.imports if not i.internal and i.target in BLENDER_MODULES
            and group_of(i.source) not in BLENDER_GROUPS]


def _is_torch(name: str) -> bool:
    return name in TORCH


def torch_at_import(tree: Tree) -> list[str]:
    problems = []
    for name, path in tree.modules.items():
        if group_of(name) not in TORCH_FREE:
            continue
        chain = tree.load_chain(name, _is_torch)
        if chain:
            first = next((i for i in tree._loads[chain[0]] if i.target == chain[1]), None)
            problems.append(f"{tree.where(first) if first else tree.rel(path) + ':1'}: importing {name} loads torch: "
                            f"{' -> '.join(chain)} [rule: {group_of(name)} is torch-free]")
    return problems


def addon_torch_imports(tree: Tree) -> list[str]:
    problems = []
    for item in tree.imports:
        if group_of(item.source) != "addon" or item.source == ADDON_TORCH_GATEWAY:
            continue
        chain = [item.target] if _is_torch(item.target) else (tree.load_chain(item.target, _is_torch)
                                                              if item.internal else None)
        if chain:
            problems.append(f"{tree.where(item)}: {item.source} imports {item.target}, which loads torch "
                            f"({' -> '.join(chain)}); the add-on reaches torch only through "
                            f"{ADDON_TORCH_GATEWAY} [rule: the add-on's torch goes through runner.py]")
    return problems


@dataclass(frozen=True)
class Definition:
    name: str
    kind: str
    path: Path
    line: int
    value: ast.AST | None = None


def definitions(tree: Tree) -> list[Definition]:
    """Top-level functions, classes, constants and type aliases of every module (also those
    under a top-level if/try/with, never inside a def or class)."""
    found = []
    for path in tree.modules.values():
        body = list(ast.parse(path.read_text()).body)
        while body:
            node = body.pop(0)
            if isinstance(node, (ast.If, ast.Try, ast.With)):
                body[:0] = [*node.body, *getattr(node, "orelse", []), *getattr(node, "finalbody", []),
                            *[s for h in getattr(node, "handlers", []) for s in h.body]]
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                found.append(Definition(node.name, "function", path, node.lineno))
            elif isinstance(node, ast.ClassDef):
                found.append(Definition(node.name, "class", path, node.lineno))
            elif isinstance(node, (ast.Assign, ast.AnnAssign)):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                for target in targets:
                    for name in (n.id for n in ast.walk(target) if isinstance(n, ast.Name)):
                        if name.startswith("__") and name.endswith("__"):
                            found.append(Definition(name, "constant", path, node.lineno))
                        elif CONSTANT.match(name):
                            found.append(Definition(name, "constant", path, node.lineno, node.value))
                        elif TYPE_NAME.match(name):
                            found.append(Definition(name, "type", path, node.lineno))
    return found


def key_of(name: str) -> str:
    return name if name.startswith("__") and name.endswith("__") else name.lstrip("_")


def repeated_names(tree: Tree) -> list[str]:
    seen: dict[str, dict[tuple[Path, str], Definition]] = defaultdict(dict)
    for item in definitions(tree):
        seen[key_of(item.name)].setdefault((item.path, item.name), item)
    problems = []
    for key, found in sorted(seen.items()):
        why, allowed = ALLOWED_REPEATS.get(key, ("", ()))
        counted = [d for d in found.values() if not any(fnmatch.fnmatch(tree.rel(d.path), g) for g in allowed)]
        if len(found) > 1 and counted:
            first, *others = counted
            places = ", ".join(f"{d.name} {tree.rel(d.path)}:{d.line}" for d in found.values() if d is not first)
            problems.append(f"{tree.rel(first.path)}:{first.line}: {first.kind} {first.name} is also defined as "
                            f"{places}: define '{key}' once and import it, or give the exception in "
                            "ALLOWED_REPEATS [rule: one definition per name]")
    return problems


class _Numbers(ast.NodeTransformer):
    """1 and 1.0 and -1 written either way compare equal; numpy's alias does not matter."""

    def visit_Constant(self, node):
        if isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
            return ast.Constant(float(node.value))
        return node

    def visit_UnaryOp(self, node):
        self.generic_visit(node)
        if isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant) \
                and isinstance(node.operand.value, float):
            return ast.Constant(-node.operand.value)
        return node

    def visit_Name(self, node):
        return ast.Name("numpy") if node.id == "np" else node


def _literal_array(value: ast.AST | None) -> bool:
    """A call whose arguments hold a literal list or tuple of numbers, e.g. np.diag([1, -1, -1, 1])."""
    if not isinstance(value, ast.Call):
        return False
    lists = [a for a in value.args if isinstance(a, (ast.List, ast.Tuple))]
    return bool(lists) and all(isinstance(n, (ast.List, ast.Tuple, ast.Constant, ast.UnaryOp, ast.USub, ast.Load))
                               for a in lists for n in ast.walk(a))


def repeated_constant_values(tree: Tree) -> list[str]:
    first: dict[str, Definition] = {}
    problems = []
    for item in definitions(tree):
        if item.kind != "constant" or not _literal_array(item.value):
            continue
        shape = ast.dump(_Numbers().visit(item.value))
        other = first.setdefault(shape, item)
        if other is not item and other.path != item.path:
            problems.append(f"{tree.rel(item.path)}:{item.line}: {item.name} holds the value of {other.name} "
                            f"({tree.rel(other.path)}:{other.line}): import that one "
                            "[rule: one definition per constant]")
    return problems


CHECKS = (unmapped_modules, missing_modules, upward_imports, blender_imports, torch_at_import,
          addon_torch_imports, repeated_names, repeated_constant_values)


# ------------------------------------------------------------------------------- on the project

@pytest.fixture(scope="module")
def project() -> Tree:
    return load_tree(ROOT)


@pytest.mark.parametrize("check", CHECKS, ids=[c.__name__ for c in CHECKS])
def test_the_project(project, check):
    problems = check(project)
    assert not problems, "\n".join(problems)


def test_the_graph_sees_what_it_should(project):
    """The parser finds the kinds of edge the rules rest on (a parser that found none would pass)."""
    edges = {(i.source, i.target, i.module_level) for i in project.imports}
    assert (EXTENSION, "yonosplat_addon", True) in edges  # `from . import yonosplat_addon`
    assert (ADDON_TORCH_GATEWAY, "torch", False) in edges  # runner.py imports torch inside a function
    assert any(s.startswith("yonosplat.core.") and t == "yonosplat.errors" for s, t, _ in edges)  # `from ..errors`
    assert any(group_of(s) == "addon" and t.startswith("yonosplat.") and not level for s, t, level in edges)
    assert project.load_chain("yonosplat.render", _is_torch)
    assert len(definitions(project)) > 500


def test_the_map_names_only_modules_that_exist(project):
    names = [n for layer in LAYERS for ns in layer.values() for n in ns if n != EXTENSION] + \
            [n for ns, _ in SEPARATE.values() for n in ns]
    stale = [n for n in names if n not in project.modules]
    stale += [f"{a} -> {b}" for a, b in ALLOWED_EDGES if a not in project.modules or b not in project.modules]
    assert not stale, f"LAYERS / ALLOWED_EDGES name modules that no longer exist: {stale}"


def test_every_exception_is_used(project):
    found = defaultdict(set)
    for item in definitions(project):
        found[key_of(item.name)].add(item.path)
    unused = [name for name in ALLOWED_REPEATS if len(found[name]) < 2]
    edges = {(i.source, i.target) for i in project.imports} | {(i.source, i.target.split(".")[0])
                                                                for i in project.imports}
    unused += [f"{a} -> {b}" for a, b in ALLOWED_EDGES if (a, b) not in edges]
    assert not unused, f"exceptions that nothing needs any more (remove them): {unused}"


# ------------------------------------------------------------------------------- each check can fail

CLEAN = {
    "__init__.py": "from . import yonosplat_addon\n\ndef register():\n    yonosplat_addon.register()\n\n"
                   "def unregister():\n    yonosplat_addon.unregister()\n",
    "backend/yonosplat/__init__.py": '"""The package."""\n',
    "backend/yonosplat/errors.py": "class InputError(ValueError):\n    pass\n",
    "backend/yonosplat/core/__init__.py": "from .geometry import look_at\n",
    "backend/yonosplat/core/geometry.py": "import numpy as np\n\nfrom ..errors import InputError\n\n"
                                          "OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])\n\n"
                                          "def look_at(eye):\n    return eye\n\n"
                                          "def to_torch(x):\n    import torch\n    return torch.as_tensor(x)\n",
    "backend/yonosplat/io/__init__.py": "",
    "backend/yonosplat/io/ply.py": "from ..core import geometry\n\n"
                                   "def read_ply(path):\n    return geometry.look_at(path)\n",
    "backend/yonosplat/render/__init__.py": "import torch\n\nfrom ..io import ply\n\n"
                                            "def render(scene):\n    return torch.zeros(1)\n",
    "backend/yonosplat/commands/__init__.py": "",
    "backend/yonosplat/commands/convert.py": "def register(subparsers):\n    pass\n\ndef run(args):\n"
                                             "    from ..render import render\n    return render(args)\n",
    "backend/yonosplat/commands/render.py": "def register(subparsers):\n    pass\n\ndef run(args):\n"
                                            "    return 0\n",
    "yonosplat_addon/__init__.py": "import bpy\n\nfrom . import demo, runner\n\n"
                                   "def register():\n    pass\n\ndef unregister():\n    pass\n",
    "yonosplat_addon/runner.py": "from yonosplat.io import ply\n\ndef reconstruct_in_process(images):\n"
                                 "    import torch\n    from yonosplat.render import render\n"
                                 "    return render(images)\n",
    "yonosplat_addon/demo.py": "def write_demo():\n    from yonosplat.io.ply import read_ply\n"
                               "    from . import runner\n    return read_ply, runner\n",
    "datagen/yonosplat_datagen/__init__.py": "",
    "datagen/yonosplat_datagen/render.py": "import bpy\nimport numpy as np\n\n"
                                           "from yonosplat.core.geometry import OPENCV_TO_OPENGL, look_at\n",
}

PLANTED = {  # what is planted -> (file, text appended to it, the rule that must catch it, line)
    "core imports io inside a function": (
        "backend/yonosplat/core/geometry.py", "\ndef f():\n    from ..io import ply\n", "layers import only downward"),
    "core imports io by `from .. import io`": (
        "backend/yonosplat/core/__init__.py", "from .. import io\n", "layers import only downward"),
    "io imports render (a higher layer)": (
        "backend/yonosplat/io/ply.py", "from yonosplat.render import render\n", "layers import only downward"),
    "the backend names the add-on": (
        "backend/yonosplat/io/ply.py", 'ADDON = "yonosplat_addon"\n', "layers import only downward"),
    "the data generator imports the add-on": (
        "datagen/yonosplat_datagen/render.py", "import yonosplat_addon\n", "layers import only downward"),
    "an import of a module that does not exist": (
        "backend/yonosplat/io/ply.py", "from ..core.images import load\n", "imports name existing modules"),
    "a new module nobody placed": (
        "backend/yonosplat/newroom.py", "", "every module has a layer"),
    "the backend imports bpy inside a function": (
        "backend/yonosplat/commands/render.py", "\ndef g():\n    import bpy\n", "the backend never imports bpy"),
    "io loads torch at import through render": (
        "backend/yonosplat/io/__init__.py", "from .. import render\n", "io is torch-free"),
    "core imports torch at module level": (
        "backend/yonosplat/core/geometry.py", "import torch\n", "core is torch-free"),
    "the add-on's demo imports yonosplat.render": (
        "yonosplat_addon/demo.py", "\ndef fidelity():\n    from yonosplat.render import render\n",
        "the add-on's torch goes through runner.py"),
    "the add-on imports torch inside a function": (
        "yonosplat_addon/__init__.py", "\ndef g():\n    import torch\n", "the add-on's torch goes through runner.py"),
    "_look_at beside look_at": (
        "backend/yonosplat/io/ply.py", "\ndef _look_at(eye):\n    return eye\n", "one definition per name"),
    "a run() outside the command modules": (
        "yonosplat_addon/runner.py", "\ndef run():\n    pass\n", "one definition per name"),
    "a constant defined twice": (
        "yonosplat_addon/demo.py", "\nOPENCV_TO_OPENGL = None\n", "one definition per name"),
    "OPENCV_TO_BLENDER holding OPENCV_TO_OPENGL's value": (
        "datagen/yonosplat_datagen/render.py", "OPENCV_TO_BLENDER = np.diag([1, -1, -1, 1])\n",
        "one definition per constant"),
}


def write_tree(root: Path, files: dict[str, str]) -> Tree:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(textwrap.dedent(text))
    return load_tree(root)


def test_the_clean_fixture_passes(tmp_path):
    tree = write_tree(tmp_path, CLEAN)
    assert not [p for check in CHECKS for p in check(tree)]


@pytest.mark.parametrize("what", PLANTED)
def test_a_planted_violation_is_reported_at_its_line(tmp_path, what):
    name, text, rule = PLANTED[what]
    files = dict(CLEAN)
    files[name] = files.get(name, "") + text
    tree = write_tree(tmp_path, files)
    problems = [p for check in CHECKS for p in check(tree)]
    planted_lines = range(len(CLEAN.get(name, "").splitlines()) + 1, len(files[name].splitlines()) + 2)
    caught = [p for p in problems if f"[rule: {rule}]" in p
              and any(re.search(rf"(^|\s){re.escape(name)}:{line}\b", p) for line in planted_lines)]
    assert caught, f"{what}: no '{rule}' problem at {name}:{list(planted_lines)}; found {problems}"
