"""dvc.yaml and prepare/dvc.yaml, written from the stage table (:mod:`stages.tooling.stage_table`)::

    .venv/bin/python -m stages.tooling.dvc_yaml           # rewrite the pipeline files
    .venv/bin/python -m stages.tooling.dvc_yaml --check   # exit 1 if one differs (make check)

Each stage's code deps are computed, not written: the ``stages/`` files reachable from its
entry point's module and its notebook's code cells through ``import`` statements (read with
:mod:`ast`, imports inside functions included, so nothing is imported to find them), plus the
package data the table names. A folder is listed once when every code file under it is in the
closure and it holds nothing else; otherwise its files are listed one by one, so editing a
module a stage never imports does not re-run it.

Two kinds of import the walk cannot read are declared: a module that imports modules by a
computed name (:data:`DYNAMIC_IMPORTS`: the method registry imports every module of
:mod:`stages.methods`), and a ``from pkg import name`` of a package whose ``__init__`` resolves
its names lazily (a module-level ``__getattr__``), which counts as importing every module of
that package (the walk cannot tell which one provides ``name``). The stage modules that
:mod:`stages.tooling.pipeline` imports by name are the roots of the walk.
"""
from __future__ import annotations

import ast
import json
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

from stages.tooling import generated, layout
from stages.tooling.stage_table import DVC_STAGES, RUNNERS, DvcStage, Note

ROOT = Path(__file__).resolve().parents[2]
LAUNCHER = "bin/run-notebook"
WIDTH = 104  # folded command lines are wrapped before this column


# ---------------------------------------------------------------- import closure

#: module -> the packages every module of which it imports by a computed name
DYNAMIC_IMPORTS: dict[str, tuple[str, ...]] = {
    "stages.methods.registry": ("stages.methods",),  # _discover(): each method module registers itself
}


def module_file(module: str, root: Path = ROOT) -> Path | None:
    """The file of a ``stages.*`` module (a package's ``__init__.py``), None for a name that is
    not a module (an attribute imported from one)."""
    p = root / Path(*module.split("."))
    if (p / "__init__.py").is_file():
        return p / "__init__.py"
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    return None


def imports(source: str, package: str) -> set[str]:
    """The ``stages.*`` names a source text imports (anywhere, lazy imports included): modules,
    and ``module.name`` for each name taken from one (it may be a submodule)."""
    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                mod = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}  # `from pkg import submodule`
    return {m for m in out if m == "stages" or m.startswith("stages.")}


def has_code(path: Path) -> bool:
    """False for a file holding only a docstring (an empty package marker)."""
    body = ast.parse(path.read_text()).body
    return any(not (isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)) for n in body)


def _is_lazy_package(init: Path) -> bool:
    return any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__" for n in ast.parse(init.read_text()).body)


def _package_modules(init: Path, root: Path) -> list[str]:
    """Every module under the package of ``init``, subpackages included."""
    out = []
    for p in sorted(init.parent.rglob("*.py")):
        if "__pycache__" in p.parts:
            continue
        parts = p.relative_to(root).with_suffix("").parts
        out.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return out


def import_closure(roots: set[str], root: Path = ROOT) -> set[str]:
    """Files (relative to ``root``) of every ``stages.*`` module reachable from ``roots``,
    packages' ``__init__`` files included when they hold code."""
    seen: set[str] = set()
    files: set[str] = set()
    todo = list(roots)
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        parts = mod.split(".")
        for i in range(1, len(parts)):  # importing a.b.c runs a/__init__ and a/b/__init__
            todo.append(".".join(parts[:i]))
        path = module_file(mod, root)
        if path is None:
            parent = module_file(".".join(parts[:-1]), root) if len(parts) > 1 else None
            if parent is not None and parent.name == "__init__.py" and _is_lazy_package(parent):
                todo.extend(_package_modules(parent, root))
            continue  # a name imported from a module, not a module
        if has_code(path):
            files.add(str(path.relative_to(root)))
        package = mod if path.name == "__init__.py" else ".".join(parts[:-1])
        todo.extend(imports(path.read_text(), package))
        for dynamic in DYNAMIC_IMPORTS.get(mod, ()):
            todo.extend(_package_modules(module_file(dynamic, root), root))
    return files


def notebook_imports(notebook: str, root: Path = ROOT) -> set[str]:
    """The ``stages.*`` names the code cells of ``notebooks/<notebook>.ipynb`` import."""
    nb = json.loads((root / "notebooks" / f"{notebook}.ipynb").read_text())
    out: set[str] = set()
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            out |= imports("".join(cell["source"]), "")
    return out


def stage_code_files(runner: str, root: Path = ROOT) -> set[str]:
    """Every ``stages/`` file the stage notebook ``runner`` and its entry point import."""
    return import_closure({RUNNERS[runner].module} | notebook_imports(runner, root), root)


def collapse(files: set[str], data: tuple[str, ...] = (), root: Path = ROOT) -> list[str]:
    """``files`` and the ``data`` paths as deps, sorted: a folder under ``stages/`` replaces its
    files when every code file under it is in ``files`` and it holds no other file; files
    under a ``data`` folder are covered by it."""
    files = {f for f in files if not any(f.startswith(d.rstrip("/") + "/") for d in data)}

    def whole(folder: Path) -> bool:
        for p in folder.rglob("*"):
            if p.is_dir() or "__pycache__" in p.parts:
                continue
            rel = str(p.relative_to(root))
            if p.suffix != ".py" or (rel not in files and has_code(p)):
                return False
        return True

    out: set[str] = set()
    for f in files:
        parts = Path(f).parts
        chosen = f
        for i in range(2, len(parts)):  # the outermost complete folder below stages/
            folder = Path(*parts[:i])
            if whole(root / folder):
                chosen = str(folder)
                break
        out.add(chosen)
    return sorted(out | set(data))


# ---------------------------------------------------------------- rendering

@dataclass(frozen=True)
class PipelineFile:
    header: str
    vars: tuple[str, ...] = ()
    wdir: str = ""
    params_file: str = ""  # list params under this file's key (a stage with wdir reads the root's)


GENERATED = ("Written by `python -m stages.tooling.dvc_yaml` from stages/tooling/stage_table.py: edit the\n"
             "table, not this file (`make check` fails when they differ). The code deps of each stage are\n"
             "the stages/ files its notebook and entry point import, transitively.")

PIPELINES: dict[str, PipelineFile] = {
    "dvc.yaml": PipelineFile(
        "The nightsteps pipeline. Every stage runs notebooks/<stage>.ipynb through bin/run-notebook\n"
        "(papermill with the checkout's .venv interpreter, whatever PATH holds) into\n"
        "artifacts/notebooks/ and calls a tested function in stages/. Values in ${...} come from\n"
        "params.yaml (DVC templating): `data` picks the dataset every stage reads, `night_methods` /\n"
        "`denoised_night_methods` x `seeds` the night runs (a matrix: one stage per variant and seed).\n"
        "\n"
        "  make repro                      = dvc repro report   (the whole DAG on the current profile)\n"
        "  dvc exp run -S 'train_night.steps.mask=mh'           (one experiment, compared by dvc exp show)\n"
        "  dvc exp run --queue -S 'train_night.steps.mask=mh,none' && dvc queue start\n"
        "\n"
        "Real-dataset preparation lives in prepare/dvc.yaml, which a plain `dvc repro` / `dvc exp run`\n"
        "never reaches (they read this file): `dvc repro prepare/dvc.yaml:prepare_nuscenes`, see\n"
        "docs/datasets.md. Every plain output is cached: one `cache: false` out turns DVC's run-cache\n"
        "off for its stage, and a queued experiment (which starts from a clean copy) then re-runs that\n"
        "stage and everything after it instead of restoring them. Only the git-tracked metrics and\n"
        "curves are `cache: false`.\n"
        "\n" + GENERATED),
    "prepare/dvc.yaml": PipelineFile(
        "Real-dataset preparation, apart from the main DAG: `dvc repro` and `dvc exp run` read the\n"
        "top-level dvc.yaml, so they never reach these stages (the raw folders exist only on machines\n"
        "that hold a copy of nuScenes / RobotCar / CARLA-EPE). Run one by naming it, from the\n"
        "repository root (docs/datasets.md):\n"
        "\n"
        "  .venv/bin/dvc repro prepare/dvc.yaml:prepare_nuscenes\n"
        "\n"
        "Each writes data/<dataset>/ in the project's schema; with `data.dir` pointing there the main\n"
        "DAG reads it like SynthNight. The raw folders (`raw.*` in params.yaml) lie outside the\n"
        "repository and are not hashed by DVC: they are the user's read-only copies. Stages run in the\n"
        "repository root (wdir: ..) and read its params.yaml.\n"
        "\n" + GENERATED,
        vars=("../params.yaml",), wdir="..", params_file="params.yaml"),
}


def _comment(text: str, indent: int) -> list[str]:
    return [(" " * indent + "# " + line).rstrip() for line in text.splitlines()]


def _word(value: object) -> str:
    """A shell word for ``value``; DVC's ``${...}`` stays bare (DVC fills it before the shell runs)."""
    text = str(value)
    if text and re.fullmatch(r"[\w/.\-]*", re.sub(r"\$\{[\w.]+\}", "", text)):
        return text
    return shlex.quote(text)


def command(name: str, stage: DvcStage) -> list[str]:
    """The stage's command as the lines of a folded block (``>-``)."""
    runner = RUNNERS[stage.runner]
    w = stage.where()
    args: list[tuple[str, object]] = [("params_path", "params.yaml")]
    if runner.variant is not None:
        args.append(("variant", w.variant))
    if runner.seeded:
        args.append(("seed", w.seed))
    args += [(n, getattr(w, field)) for n, field in runner.scalars]
    args += list(stage.path_args().items())
    lines = [f"{LAUNCHER} notebooks/{stage.runner}.ipynb {layout.stage_notebook(stage.executed_notebook())}"]
    current = ""
    for n, v in args:
        piece = f"-p {n} {_word(v)}"
        if current and len(current) + 1 + len(piece) > WIDTH - 6:
            lines.append(current)
            current = piece
        else:
            current = f"{current} {piece}" if current else piece
    lines.append(current)
    return lines


def _items(entries, indent: int, options: list[str] | None = None) -> list[str]:
    out = []
    for e in entries:
        value = e.value if isinstance(e, Note) else e
        if isinstance(e, Note):
            out += _comment(e.comment, indent)
        if options:
            out.append(" " * indent + f"- {value}:")
            out += [" " * (indent + 4) + o for o in options]
        else:
            out.append(" " * indent + f"- {value}")
    return out


def render_stage(name: str, stage: DvcStage, pipeline: PipelineFile, root: Path = ROOT) -> list[str]:
    w = stage.where()
    out = _comment(stage.comment, 2) if stage.comment else []
    out.append(f"  {name}:")
    if stage.matrix:
        out.append("    matrix:")
        out += [f"      {k}: {v}" for k, v in stage.matrix]
    if pipeline.wdir:
        out.append(f"    wdir: {pipeline.wdir}")
    out.append("    cmd: >-")
    out += ["      " + line for line in command(name, stage)]
    code = collapse(stage_code_files(stage.runner, root), stage.data_deps, root)
    out.append("    deps:")
    out += _items([LAUNCHER, f"notebooks/{stage.runner}.ipynb", *code, *stage.deps(w)], 6)
    params = stage.params(w)
    if params:
        out.append("    params:")
        if pipeline.params_file:
            out.append(f"      - {pipeline.params_file}:")
            out += _items(params, 10)
        else:
            out += _items(params, 6)
    out.append("    outs:")
    out += _items(stage.outs(w), 6)
    if stage.metrics(w):
        out.append("    metrics:")
        out += _items(stage.metrics(w), 6, ["cache: false"])
    if stage.plots(w):
        out.append("    plots:")
        out += _items(stage.plots(w), 6, ["x: step", "cache: false"])
    return out


def render(pipeline_file: str, root: Path = ROOT) -> str:
    """The text of one pipeline file (a key of :data:`PIPELINES`)."""
    pipeline = PIPELINES[pipeline_file]
    lines = _comment(pipeline.header, 0)
    if pipeline.vars:
        lines.append("vars:")
        lines += [f"  - {v}" for v in pipeline.vars]
    lines.append("stages:")
    blocks = [render_stage(n, s, pipeline, root) for n, s in DVC_STAGES.items() if s.pipeline == pipeline_file]
    for i, block in enumerate(blocks):
        if i:
            lines.append("")
        lines += block
    return "\n".join(lines) + "\n"


def stale(out_dir: Path = ROOT) -> list[str]:
    """The pipeline files under ``out_dir`` that are missing or differ from what the table generates."""
    return [f for f in PIPELINES if not (out_dir / f).is_file() or (out_dir / f).read_text() != render(f)]


def write_all() -> list[str]:
    """Rewrite every pipeline file from the table; their paths."""
    for f in PIPELINES:
        (ROOT / f).write_text(render(f))
    return list(PIPELINES)


def main(argv: list[str] | None = None) -> int:
    return generated.main(argv, "pipeline files", "dvc-yaml", stale, write_all, prog="python -m stages.tooling.dvc_yaml")


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))
