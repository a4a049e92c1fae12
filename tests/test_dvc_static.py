"""Static checks on dvc.yaml and prepare/dvc.yaml (fast; the end-to-end run of the DAG is
tests/test_dvc_pipeline.py): every stage's deps cover every stages/ module its notebook and
entry point import, transitively; every ``-p`` name is a parameter of that notebook and every
notebook parameter is passed; every command quoted in README.md and docs/ exists (an
executable, a make target, a python module).

Kept apart from the smoke DAG so that pytest-xdist can run them on the other worker while the
DAG's file, the suite's long pole, runs on its own.
"""
import ast
import json
import os
import re
import shlex
import shutil
import sys
from importlib.util import find_spec
from pathlib import Path

import pytest
import yaml

from stages.tooling import pipeline

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
PIPELINE_FILES = ("dvc.yaml", "prepare/dvc.yaml")


# ---------------------------------------------------------------- import coverage of deps

def _module_file(module: str) -> Path | None:
    p = ROOT / Path(*module.split("."))
    if (p / "__init__.py").is_file():
        return p / "__init__.py"
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    return None


def _imports(source: str, package: str) -> set[str]:
    """The stages.* modules a source text imports (anywhere, lazy imports included)."""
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


def _has_code(path: Path) -> bool:
    """False for a file holding only a docstring (an empty package marker)."""
    body = ast.parse(path.read_text()).body
    return any(not (isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)) for n in body)


def import_closure(roots: set[str]) -> set[str]:
    """Files (relative to the repo) of every stages.* module reachable from ``roots``,
    packages' __init__ files included when they hold code."""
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
        path = _module_file(mod)
        if path is None:
            continue  # a name imported from a module, not a module
        if _has_code(path):
            files.add(str(path.relative_to(ROOT)))
        package = mod if path.name == "__init__.py" else ".".join(parts[:-1])
        todo.extend(_imports(path.read_text(), package))
    return files


def _stages(pipeline_file: str) -> dict[str, dict]:
    """Stage name -> definition, matrix stages once (their template)."""
    return yaml.safe_load((ROOT / pipeline_file).read_text())["stages"]


def _notebook_of(cmd: str) -> str:
    m = re.search(r"bin/run-notebook notebooks/(\w+)\.ipynb", cmd)
    assert m, f"stage command does not run a notebook through bin/run-notebook: {cmd}"
    return m.group(1)


def _notebook_sources(name: str) -> list[str]:
    nb = json.loads((ROOT / "notebooks" / f"{name}.ipynb").read_text())
    return ["".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code"]


def uncovered_deps(definition: dict) -> list[str]:
    """The stages/ files a stage imports (from its notebook's cells and its registry entry
    point) that none of its deps covers."""
    nb = _notebook_of(definition["cmd"])
    roots = {pipeline.spec(nb).module}
    for src in _notebook_sources(nb):
        roots |= _imports(src, "")
    deps = [str(d) for d in definition.get("deps", [])]
    return sorted(f for f in import_closure(roots)
                  if not any(f == d or f.startswith(d.rstrip("/") + "/") for d in deps))


@pytest.mark.parametrize("pipeline_file", PIPELINE_FILES)
def test_deps_cover_every_imported_module(pipeline_file):
    missing = {name: uncovered_deps(d) for name, d in _stages(pipeline_file).items()}
    missing = {k: v for k, v in missing.items() if v}
    assert not missing, f"{pipeline_file}: stages import files their deps miss: {missing}"


@pytest.mark.parametrize("pipeline_file", PIPELINE_FILES)
def test_plain_outputs_are_cached_so_the_run_cache_restores_stages(pipeline_file):
    """A `cache: false` out deactivates DVC's run-cache for its stage (metrics and plots do
    not), and queued experiments then re-run the stage instead of restoring it."""
    uncached = []
    for name, stage in _stages(pipeline_file).items():
        for out in stage.get("outs", []):
            if isinstance(out, dict):
                path, opts = next(iter(out.items()))
                if opts and opts.get("cache") is False:
                    uncached.append(f"{name}: {path}")
    assert not uncached, f"{pipeline_file}: uncached plain outputs: {uncached}"


def test_import_coverage_names_a_removed_dep():
    definition = dict(_stages("dvc.yaml")["train_day"])
    definition["deps"] = [d for d in definition["deps"] if d != "stages/training"]
    missing = uncovered_deps(definition)
    assert "stages/training/engine.py" in missing and "stages/training/checkpoint.py" in missing


# ---------------------------------------------------------------- -p names against notebooks

def _notebook_parameters(name: str) -> set[str]:
    nb = json.loads((ROOT / "notebooks" / f"{name}.ipynb").read_text())
    cell = next(c for c in nb["cells"] if "parameters" in c.get("metadata", {}).get("tags", []))
    tree = ast.parse("".join(cell["source"]))
    return {t.id for n in tree.body if isinstance(n, ast.Assign) for t in n.targets if isinstance(t, ast.Name)}


def _passed(cmd: str) -> list[str]:
    words = shlex.split(cmd.replace("${", "X").replace("}", "X"))
    return [words[i + 1] for i, w in enumerate(words) if w == "-p"]


@pytest.mark.parametrize("pipeline_file", PIPELINE_FILES)
def test_every_p_name_is_a_notebook_parameter_and_every_parameter_is_passed(pipeline_file):
    for name, definition in _stages(pipeline_file).items():
        nb = _notebook_of(definition["cmd"])
        passed = _passed(definition["cmd"])
        params = _notebook_parameters(nb)
        assert len(passed) == len(set(passed)), f"{pipeline_file}:{name} passes a -p name twice: {passed}"
        unknown = sorted(set(passed) - params)
        assert not unknown, f"{pipeline_file}:{name}: -p {unknown} are not parameters of notebooks/{nb}.ipynb ({sorted(params)})"
        # `overrides` is the user's hook (papermill -y); every other parameter comes from dvc.yaml
        unpassed = sorted(params - set(passed) - {"overrides"})
        assert not unpassed, f"{pipeline_file}:{name}: notebooks/{nb}.ipynb parameters {unpassed} are not passed"


def test_every_stage_notebook_runs_through_the_launcher():
    for pipeline_file in PIPELINE_FILES:
        for name, definition in _stages(pipeline_file).items():
            assert definition["cmd"].startswith("bin/run-notebook "), f"{pipeline_file}:{name}"
            assert "papermill" not in definition["cmd"], f"{pipeline_file}:{name} calls papermill from PATH"


# ---------------------------------------------------------------- documented commands exist

DOCS = ("README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")))


def _quoted_commands(text: str) -> list[str]:
    """Shell lines of ```bash blocks and inline `code` spans that start like a command."""
    lines = []
    for block in re.findall(r"```(?:bash|sh|console)\n(.*?)```", text, re.S):
        joined = block.replace("\\\n", " ")
        lines += [ln.split("#")[0].strip() for ln in joined.splitlines()]
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    lines += re.findall(r"`([^`\n]+)`", text)
    starts = ("make ", ".venv/bin/", "python -m ", "bin/", "torchrun ")
    return [ln for ln in lines if ln.startswith(starts) and not ln.endswith("/")]  # not a folder name


def _make_targets() -> set[str]:
    return set(re.findall(r"^([A-Za-z][\w-]*):", (ROOT / "Makefile").read_text(), re.M))


def _missing_command(cmd: str) -> str | None:
    first = cmd.split("&&")[0].split("|")[0].split(";")[0]
    try:
        words = shlex.split(first)
    except ValueError:  # an inline span quoting half a command
        words = first.split()
    if words[0] == "torchrun":
        words = words[words.index("-m"):] if "-m" in words else words
        words = ["python", *words] if words[0] == "-m" else words
    head = words[0]
    if head == "make":
        targets = [w for w in words[1:] if "=" not in w and not w.startswith("-")]
        bad = [t for t in targets if t not in _make_targets()]
        return f"make target(s) {bad}" if bad else None
    if head.startswith(".venv/bin/"):
        exe = head.split("/")[-1]
        if exe in ("python", "python3"):
            words = ["python", *words[1:]]
        elif shutil.which(exe, path=str(BIN)) is None:
            return f"executable {exe} (not in the venv)"
        else:
            return None
    if head.startswith("bin/"):
        return None if (ROOT / head).is_file() and os.access(ROOT / head, os.X_OK) else f"script {head}"
    if words[0] == "python" and len(words) > 2 and words[1] == "-m":
        return None if find_spec(words[2]) is not None else f"module {words[2]}"
    return None


@pytest.mark.parametrize("doc", DOCS)
def test_every_documented_command_exists(doc):
    commands = _quoted_commands((ROOT / doc).read_text())
    missing = {c: why for c in commands if (why := _missing_command(c))}
    assert not missing, f"{doc} quotes commands that do not exist: {missing}"
