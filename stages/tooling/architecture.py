"""The package's layers, its import graph, the stage table and the method table, printed::

    .venv/bin/python -m stages.tooling.architecture

Layers, lowest first (a module may import its own layer's packages and any below, never one
above; tests/test_architecture.py fails on an upward edge, naming the file and the import):

=====  ======================  ==========================================================
0      ground                  stages.io, stages.config, stages.imaging
1      data, nets, engine      stages.datasets, stages.depth, stages.training
2      image operators         stages.enhance (SIE, denoiser, classical, masks)
3      evaluation              stages.evaluation
4      methods                 stages.methods (depth/: the depth methods, auxiliary/: the
                               networks trained alone, one module per method, named as it;
                               the registry, configs, predictor at the top)
5      stages, tools, apps     stages.dag (one module per DVC stage), stages.tooling
                               (stage_table, layout, dvc_yaml, pipeline, notebooks,
                               profiles, this one), stages.apps (predict, walkthrough helpers)
=====  ======================  ==========================================================

Imports are read from the source with :mod:`ast` (imports inside functions included), so the
check needs nothing imported.
"""
from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[1]  # stages/

LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("ground", ("stages.io", "stages.config", "stages.imaging")),
    ("data, nets, engine", ("stages.datasets", "stages.depth", "stages.training")),
    ("image operators", ("stages.enhance",)),
    ("evaluation", ("stages.evaluation",)),
    ("methods", ("stages.methods",)),
)
TOP = len(LAYERS)  # every other top-level module of the package


@dataclass(frozen=True)
class Edge:
    """``importer`` (a module) imports ``imported`` (a module); both by dotted name."""

    importer: str
    imported: str
    file: Path
    line: int


def unit_of(module: str) -> str:
    """The package (``stages.<pkg>``) or top-level module a module belongs to."""
    parts = module.split(".")
    return ".".join(parts[:2])


def layer_of(module: str) -> int:
    """0 .. TOP: the layer of ``module`` (see the module docstring)."""
    unit = unit_of(module)
    for level, (_, units) in enumerate(LAYERS):
        if unit in units:
            return level
    return TOP


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE_DIR.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(name: str) -> bool:
    path = PACKAGE_DIR.parent.joinpath(*name.split("."))
    return path.is_dir() or path.with_suffix(".py").is_file()


def import_edges() -> list[Edge]:
    """Every ``stages.*`` import of every module of the package."""
    edges = []
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        module = _module_name(path)
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                # "from stages.enhance import classical" imports stages.enhance.classical
                subs = [f"{node.module}.{a.name}" for a in node.names if _is_module(f"{node.module}.{a.name}")]
                names = subs if node.module == "stages" else [node.module, *subs]
            for name in names:
                if name == "stages" or name.startswith("stages."):
                    edges.append(Edge(module, name, path, node.lineno))
    return edges


def upward_edges(edges: list[Edge] | None = None) -> list[Edge]:
    """The imports that go from a layer to a higher one (should be none)."""
    edges = import_edges() if edges is None else edges
    return [e for e in edges if layer_of(e.imported) > layer_of(e.importer)]


def stage_table() -> list[tuple[str, dict]]:
    """(DVC stage, what runs it) for every stage of :data:`stages.tooling.stage_table.DVC_STAGES`:
    its pipeline file, notebook, module, entry point, config class and params sections."""
    from stages.tooling.stage_table import DVC_STAGES, RUNNERS

    out = []
    for name, stage in DVC_STAGES.items():
        r = RUNNERS[stage.runner]
        out.append((name, {"file": stage.pipeline, "notebook": f"notebooks/{stage.runner}.ipynb",
                           "runs": f"{r.module}.{r.function}", "config": r.config_class,
                           "sections": "+".join(r.sections)}))
    return out


def method_table() -> list[tuple[str, str, bool]]:
    """(method, task class, is a depth method) for every registered method."""
    from stages.methods.registry import method_class, method_names

    out = []
    for name in method_names():
        cls = method_class(name)
        out.append((name, f"{cls.__module__}.{cls.__qualname__}", bool(cls.is_depth)))
    return out


def main(argv: list[str] | None = None) -> int:
    """Print the layers, the upward import edges, the stage table and the method table;
    exit status 1 when an upward edge exists."""
    import argparse

    argparse.ArgumentParser(prog="python -m stages.tooling.architecture", description=main.__doc__).parse_args(argv)
    print("layers (lowest first):")
    for level, (name, units) in enumerate(LAYERS):
        print(f"  {level} {name}: {', '.join(units)}")
    print(f"  {TOP} stages, tools, apps: stages.dag, stages.tooling, stages.apps")
    edges = import_edges()
    up = upward_edges(edges)
    units = {(unit_of(e.importer), unit_of(e.imported)) for e in edges if unit_of(e.importer) != unit_of(e.imported)}
    print(f"\nimport graph: {len(edges)} imports of stages.*, {len(units)} edges between packages / modules")
    print(f"upward edges: {len(up)}" + ("" if up else " (none)"))
    for e in up:
        print(f"  {e.file.relative_to(PACKAGE_DIR.parent)}:{e.line}: {e.importer} (layer {layer_of(e.importer)}) "
              f"imports {e.imported} (layer {layer_of(e.imported)})")
    print("\nstages (stages.tooling.stage_table; dvc.yaml and prepare/dvc.yaml are written from it):")
    for name, fields in stage_table():
        print(f"  {name:20s} " + "  ".join(f"{k}={v}" for k, v in fields.items()))
    print("\nmethods (stages.methods.registry):")
    for name, cls, depth in method_table():
        print(f"  {name:10s} {cls}{'  (depth)' if depth else ''}")
    return 1 if up else 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))
