"""The package's layers, and that no module imports one of a higher layer (so the structure
stays): every ``import`` of a ``vimd`` module, at module level or inside a function, is read with
``ast`` from the source files.

A module may import its own layer and the layers below it. The workflow layers must also stay
free of cycles among themselves.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"

# Lowest first: (layer name, module prefixes). A module belongs to the layer of its longest
# matching prefix; ``vimd`` itself is the package API (``vimd.predict``), at the top.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    # formulas without a dataset or a network (vimd.ops: geometry, alignment, scaffold, metrics,
    # uncertainty), the metric vocabulary, atomic files and pictures
    ("core", ("vimd.files", "vimd.results", "vimd.ops", "vimd.workflow.visualisation")),
    ("data", ("vimd.data", "vimd.synthetic", "vimd.vio")),  # datasets, worlds, VIO
    ("models", ("vimd.models", "vimd.workflow.callbacks", "vimd.workflow.loggers")),
    # run dirs, checkpoints, Hydra/Lightning plumbing
    ("runs", ("vimd.workflow.runs", "vimd.workflow.runtime")),
    (
        "tools",
        (
            "vimd.workflow.export",
            "vimd.workflow.cache_depth",
            "vimd.workflow.report",
            "vimd.workflow.streaming",
        ),
    ),
    ("jobs", ("vimd.workflow.train", "vimd.workflow.evaluate", "vimd.workflow.inference")),
    ("entry points", ("vimd.workflow.prepare_cli", "vimd")),
]
WORKFLOW = {"runs", "tools", "jobs", "entry points"}


def module_name(path: Path, root: Path = SRC) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer_of(module: str) -> int:
    """Index into :data:`LAYERS` of ``module`` (longest matching prefix)."""
    best, best_len = -1, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best_len:
                best, best_len = i, len(p)
    if best < 0:
        raise KeyError(f"{module} is in no layer: add it to LAYERS in {Path(__file__).name}")
    return best


def imports_of(source: str, module: str, known: set[str], is_package: bool = False) -> set[str]:
    """The modules of ``known`` that ``source`` imports: ``from a import b`` counts ``a.b``
    when that is a module, else ``a``; relative imports are resolved against ``module``."""
    out: set[str] = set()
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            subs = {f"{name}.{a.name}" for a in node.names} & known
            out |= subs or {name}
    return out & known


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


def workflow_cycles(modules: dict[str, str], packages: set[str] = frozenset()) -> list[str]:
    """Import cycles among the workflow modules (``a -> b -> a``)."""
    wf = {m for m in modules if LAYERS[layer_of(m)][0] in WORKFLOW and m != "vimd"}
    graph = {m: imports_of(modules[m], m, wf, m in packages) - {m} for m in wf}
    cycles, state = [], dict.fromkeys(wf, 0)

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in sorted(graph[m]):
            if state[d] == 1:
                cycles.append(" -> ".join([*path[path.index(d) :], d]))
            elif state[d] == 0:
                visit(d, [*path, d])
        state[m] = 2

    for m in sorted(wf):
        if state[m] == 0:
            visit(m, [m])
    return cycles


def _tree() -> tuple[dict[str, str], set[str]]:
    files = package_modules()
    packages = {m for m, p in files.items() if p.name == "__init__.py"}
    return {m: p.read_text() for m, p in files.items()}, packages


def test_every_module_has_a_layer() -> None:
    for mod in package_modules():
        layer_of(mod)


def test_no_module_imports_a_higher_layer() -> None:
    modules, packages = _tree()
    assert violations(modules, packages) == []


def test_the_workflow_modules_have_no_import_cycle() -> None:
    modules, packages = _tree()
    assert workflow_cycles(modules, packages) == []


def test_the_check_catches_an_upward_import() -> None:
    """The same check on synthetic sources: an upward import, lazy or not, is reported; a
    downward one is not."""
    fake = {
        "vimd.ops.geometry": "import numpy\n",
        "vimd.data.io": "from vimd.ops.geometry import pose_from_quat\n",
        "vimd.ops.metrics": "def f():\n    from vimd.workflow.train import train\n",
        "vimd.workflow.train": "from vimd.ops import metrics\n",
        "vimd": "",
    }
    assert violations(fake, {"vimd"}) == [
        "vimd.ops.metrics (core) imports vimd.workflow.train (jobs)"
    ]
    fake["vimd.data.io"] = "from ..models import prediction\n"
    fake["vimd.models.prediction"] = ""
    expected = "vimd.data.io (data) imports vimd.models.prediction (models)"
    assert violations(fake, {"vimd"})[0] == expected
    cyc = {
        "vimd.workflow.runs": "import vimd.workflow.runtime\n",
        "vimd.workflow.runtime": "from vimd.workflow.runs import x\n",
    }
    assert workflow_cycles(cyc) == [
        "vimd.workflow.runs -> vimd.workflow.runtime -> vimd.workflow.runs"
    ]
    with pytest.raises(KeyError, match="in no layer"):
        layer_of("vimd_extra.thing")
