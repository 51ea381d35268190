"""The package's layers: each folder of ``src/vimd`` is one layer, no module imports a higher
layer or takes part in an import cycle, and no ``vimd`` import hides inside a function.

Every ``import`` of a ``vimd`` module, at module level, under ``TYPE_CHECKING`` or inside a
function, is read with ``ast`` from the source files. A function-level import is how a cycle
or an upward dependency stays invisible, so each one needs an entry in
:data:`FUNCTION_IMPORTS_ALLOWED` with the reason it is lazy (an import that costs something the
module's users must not pay, never a cycle).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"

# Lowest first: (layer name, folders). A module belongs to the layer of its folder
# (``vimd.data.io`` -> ``vimd.data``); ``vimd`` itself is the package API (``vimd.predict``).
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    # formulas without a dataset or a network, the metric vocabulary, atomic files
    ("core", ("vimd.files", "vimd.results", "vimd.ops")),
    # on-disk formats, readers, indexers, samples, ROS-bag decoding (vimd.data.bags)
    ("data", ("vimd.data",)),
    ("synthetic", ("vimd.synthetic",)),  # the synthetic visual-inertial world and its writers
    ("vio", ("vimd.vio",)),  # our visual-inertial odometry
    # what combines data, synthetic and vio: the dataset DataModules, vimd-prepare, indexers
    ("preparation", ("vimd.preparation",)),
    ("models", ("vimd.models",)),  # networks, losses, the LightningModule
    ("workflow", ("vimd.workflow",)),  # run dirs, checkpoints, train/eval/infer/export, CLIs
    ("package API", ("vimd",)),
]

# (module, imported module) -> why the import is inside a function. Only a cost the importing
# module's users must not pay is a reason; "pending: owned by <helper>" marks one that another
# part of the tree still has to move.
_TORCH_FREE_WORKERS = (
    "vimd.ops.geometry imports torch; the synthetic generation workers start without it"
)
_PENDING_SPLIT = "pending: owned by workflow (runs.py is being split by role)"
FUNCTION_IMPORTS_ALLOWED: dict[tuple[str, str], str] = {
    ("vimd", "vimd.workflow.inference"): "`import vimd` runs first on every vimd import: light",
    ("vimd.results", "vimd.ops.uncertainty"): "vimd-report reads results without torch",
    ("vimd.data.io", "vimd.ops.geometry"): _TORCH_FREE_WORKERS,
    ("vimd.synthetic.writers.bag", "vimd.ops.geometry"): _TORCH_FREE_WORKERS,
    ("vimd.synthetic.writers.common", "vimd.ops.geometry"): _TORCH_FREE_WORKERS,
    ("vimd.synthetic.writers.tartanair", "vimd.ops.geometry"): _TORCH_FREE_WORKERS,
    ("vimd.synthetic.writers.void", "vimd.ops.geometry"): _TORCH_FREE_WORKERS,
    ("vimd.workflow.prepare_cli", "vimd.workflow.cache_depth"): (
        "the backbone stack (timm, weights) loads only for vimd-prepare cache-depth"
    ),
    ("vimd.workflow.runs", "vimd.data.io"): _PENDING_SPLIT,
    ("vimd.workflow.runs", "vimd.files"): _PENDING_SPLIT,
}


def module_name(path: Path, root: Path = SRC) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer_of(module: str) -> int:
    """Index into :data:`LAYERS` of ``module``: the layer of its folder (``vimd.<folder>``);
    the top-level ``vimd`` is only the package itself, so a new folder must be given a layer."""
    folder = ".".join(module.split(".")[:2])
    for i, (_, folders) in enumerate(LAYERS):
        if folder in folders:
            return i
    raise KeyError(f"{module} is in no layer: add {folder} to LAYERS in {Path(__file__).name}")


def _in_function(tree: ast.AST) -> set[int]:
    """``id`` of every import node inside a function body."""
    inside: set[int] = set()
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            inside |= {id(n) for n in ast.walk(fn) if isinstance(n, (ast.Import, ast.ImportFrom))}
    return inside


def import_edges(
    source: str, module: str, known: set[str], is_package: bool = False
) -> list[tuple[str, bool]]:
    """``(imported module, inside a function)`` for every import of ``source`` that names a
    module of ``known``: ``from a import b`` counts ``a.b`` when that is a module, else ``a``;
    relative imports are resolved against ``module``."""
    out: list[tuple[str, bool]] = []
    package = module if is_package else module.rpartition(".")[0]
    tree = ast.parse(source)
    lazy = _in_function(tree)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            names = ({f"{name}.{a.name}" for a in node.names} & known) or {name}
        else:
            continue
        out += [(n, id(node) in lazy) for n in sorted(names & known)]
    return out


def imports_of(source: str, module: str, known: set[str], is_package: bool = False) -> set[str]:
    """The modules of ``known`` that ``source`` imports, anywhere in the file."""
    return {m for m, _ in import_edges(source, module, known, is_package)}


def package_modules(root: Path = SRC) -> dict[str, Path]:
    return {module_name(p, root): p for p in sorted((root / "vimd").rglob("*.py"))}


def violations(modules: dict[str, str], packages: set[str] = frozenset()) -> list[str]:
    """``"a (layer) imports b (higher layer)"`` for every upward import of ``{module: source}``;
    imported names that are not modules of ``modules`` are ignored."""
    out = []
    for mod, source in sorted(modules.items()):
        own = layer_of(mod)
        for dep in sorted(imports_of(source, mod, set(modules), mod in packages)):
            if layer_of(dep) > own:
                out.append(f"{mod} ({LAYERS[own][0]}) imports {dep} ({LAYERS[layer_of(dep)][0]})")
    return out


def import_cycles(modules: dict[str, str], packages: set[str] = frozenset()) -> list[str]:
    """Import cycles (``a -> b -> a``) among ``modules``, lazy imports included. A package's
    ``__init__`` importing its own submodules is no cycle (Python imports the package first)."""
    graph = {
        m: {
            d
            for d in imports_of(modules[m], m, set(modules), m in packages)
            if d != m and not (m in packages and d.startswith(m + "."))
        }
        for m in modules
    }
    cycles, state = [], dict.fromkeys(modules, 0)

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in sorted(graph[m]):
            if state[d] == 1:
                cycles.append(" -> ".join([*path[path.index(d) :], d]))
            elif state[d] == 0:
                visit(d, [*path, d])
        state[m] = 2

    for m in sorted(modules):
        if state[m] == 0:
            visit(m, [m])
    return cycles


def function_imports(
    modules: dict[str, str],
    packages: set[str] = frozenset(),
    allowed: dict[tuple[str, str], str] = FUNCTION_IMPORTS_ALLOWED,
) -> list[str]:
    """``"a imports b inside a function"`` for every such import not in ``allowed``."""
    out = []
    for mod, source in sorted(modules.items()):
        for dep, lazy in import_edges(source, mod, set(modules), mod in packages):
            if lazy and (mod, dep) not in allowed:
                out.append(f"{mod} imports {dep} inside a function")
    return sorted(set(out))


def _tree() -> tuple[dict[str, str], set[str]]:
    files = package_modules()
    packages = {m for m, p in files.items() if p.name == "__init__.py"}
    return {m: p.read_text() for m, p in files.items()}, packages


def test_every_module_has_a_layer() -> None:
    for mod in package_modules():
        layer_of(mod)


def test_each_folder_is_one_layer() -> None:
    """Layers are named by folders (``vimd.<folder>``), never by a module inside one."""
    for _, folders in LAYERS:
        assert all(f.count(".") <= 1 for f in folders), folders
    assert len({f for _, fs in LAYERS for f in fs}) == sum(len(fs) for _, fs in LAYERS)


def test_no_module_imports_a_higher_layer() -> None:
    modules, packages = _tree()
    assert violations(modules, packages) == []


def test_no_import_cycle() -> None:
    modules, packages = _tree()
    assert import_cycles(modules, packages) == []


def test_no_vimd_import_inside_a_function() -> None:
    modules, packages = _tree()
    assert function_imports(modules, packages) == []


def test_every_allowed_function_import_exists() -> None:
    """An allow-list entry whose import has moved to module level (or gone) is removed."""
    modules, packages = _tree()
    lazy = {
        (mod, dep)
        for mod, source in modules.items()
        for dep, is_lazy in import_edges(source, mod, set(modules), mod in packages)
        if is_lazy
    }
    assert sorted(set(FUNCTION_IMPORTS_ALLOWED) - lazy) == []


def test_the_checks_catch_upward_imports_cycles_and_lazy_imports() -> None:
    """The same checks on synthetic sources: an upward import, lazy or not, is reported, a
    downward one is not; a cycle within a layer is found, also through a ``TYPE_CHECKING``
    or a function-level import; a function-level import is reported unless allowed."""
    fake = {
        "vimd.ops.geometry": "import numpy\n",
        "vimd.data.io": "from vimd.ops.geometry import pose_from_quat\n",
        "vimd.ops.metrics": "def f():\n    from vimd.workflow.train import train\n",
        "vimd.workflow.train": "from vimd.ops import metrics\n",
        "vimd": "",
    }
    assert violations(fake, {"vimd"}) == [
        "vimd.ops.metrics (core) imports vimd.workflow.train (workflow)"
    ]
    fake["vimd.data.io"] = "from ..models import prediction\n"
    fake["vimd.models.prediction"] = ""
    expected = "vimd.data.io (data) imports vimd.models.prediction (models)"
    assert violations(fake, {"vimd"})[0] == expected
    fake["vimd.data.io"] = "from ..vio import io\n"
    fake["vimd.vio.io"] = ""
    assert violations(fake, {"vimd"})[0] == "vimd.data.io (data) imports vimd.vio.io (vio)"

    cyc = {
        "vimd.workflow.runs": "import vimd.workflow.runtime\n",
        "vimd.workflow.runtime": "def f():\n    from vimd.workflow.runs import x\n",
    }
    assert import_cycles(cyc) == [
        "vimd.workflow.runs -> vimd.workflow.runtime -> vimd.workflow.runs"
    ]
    typed = {
        "vimd.synthetic.world": "from vimd.synthetic.randomize import DomainRandomization\n",
        "vimd.synthetic.randomize": (
            "from typing import TYPE_CHECKING\n"
            "if TYPE_CHECKING:\n    from vimd.synthetic.world import WorldOptions\n"
        ),
    }
    assert import_cycles(typed) == [
        "vimd.synthetic.randomize -> vimd.synthetic.world -> vimd.synthetic.randomize"
    ]
    package = {"vimd.data": "from vimd.data.io import x\n", "vimd.data.io": "import vimd.data\n"}
    assert import_cycles(package, {"vimd.data"}) == []

    lazy = {
        "vimd.data.io": "import numpy\n\ndef f():\n    from vimd.ops import geometry\n",
        "vimd.data.views": "async def g():\n    import vimd.data.io\n",
        "vimd.data.frame": "from vimd.data.io import f\n",
        "vimd.ops.geometry": "",
    }
    assert function_imports(lazy, allowed={}) == [
        "vimd.data.io imports vimd.ops.geometry inside a function",
        "vimd.data.views imports vimd.data.io inside a function",
    ]
    allowed = {("vimd.data.io", "vimd.ops.geometry"): "torch"}
    assert function_imports(lazy, allowed=allowed) == [
        "vimd.data.views imports vimd.data.io inside a function"
    ]
    with pytest.raises(KeyError, match="in no layer"):
        layer_of("vimd_extra.thing")
    with pytest.raises(KeyError, match="add vimd.newfolder to LAYERS"):
        layer_of("vimd.newfolder.module")
