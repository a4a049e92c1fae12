"""Static checks on dvc.yaml and prepare/dvc.yaml (fast; the end-to-end run of the DAG is
tests/test_dvc_pipeline.py): both are what the stage table generates
(stages/tooling/dvc_yaml.py); every stage's deps cover every stages/ module its notebook and
entry point import, transitively, and list no stages/ file it does not import; every ``-p`` name is a parameter of that notebook and every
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

from stages.tooling import dvc_yaml, pipeline
from stages.tooling.dvc_yaml import import_closure, imports

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
PIPELINE_FILES = ("dvc.yaml", "prepare/dvc.yaml")


# ---------------------------------------------------------------- import coverage of deps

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


def _code_closure(definition: dict) -> set[str]:
    nb = _notebook_of(definition["cmd"])
    roots = {pipeline.spec(nb).module}
    for src in _notebook_sources(nb):
        roots |= imports(src, "")
    return import_closure(roots)


def uncovered_deps(definition: dict) -> list[str]:
    """The stages/ files a stage imports (from its notebook's cells and its registry entry
    point) that none of its deps covers."""
    deps = [str(d) for d in definition.get("deps", [])]
    return sorted(f for f in _code_closure(definition)
                  if not any(f == d or f.startswith(d.rstrip("/") + "/") for d in deps))


def unimported_deps(definition: dict) -> list[str]:
    """The stages/ code files a stage's deps list (a folder: each code file under it) that its
    code never imports: editing one would re-run the stage for nothing."""
    closure = _code_closure(definition)
    listed = set()
    for d in map(str, definition.get("deps", [])):
        path = ROOT / d
        if not d.startswith("stages/"):
            continue
        files = [path] if path.is_file() else [p for p in path.rglob("*.py") if "__pycache__" not in p.parts]
        listed |= {str(p.relative_to(ROOT)) for p in files if p.suffix == ".py" and dvc_yaml.has_code(p)}
    return sorted(listed - closure)


@pytest.mark.parametrize("pipeline_file", PIPELINE_FILES)
def test_deps_cover_every_imported_module(pipeline_file):
    missing = {name: uncovered_deps(d) for name, d in _stages(pipeline_file).items()}
    missing = {k: v for k, v in missing.items() if v}
    assert not missing, f"{pipeline_file}: stages import files their deps miss: {missing}"


@pytest.mark.parametrize("pipeline_file", PIPELINE_FILES)
def test_deps_list_no_module_the_stage_does_not_import(pipeline_file):
    extra = {name: unimported_deps(d) for name, d in _stages(pipeline_file).items()}
    extra = {k: v for k, v in extra.items() if v}
    assert not extra, f"{pipeline_file}: stages list files they never import: {extra}"


@pytest.mark.parametrize("pipeline_file", PIPELINE_FILES)
def test_pipeline_file_is_what_the_stage_table_generates(pipeline_file):
    assert (ROOT / pipeline_file).read_text() == dvc_yaml.render(pipeline_file), (
        f"{pipeline_file} differs from stages/tooling/stage_table.py: run `make dvc-yaml`")


def test_the_check_command_fails_on_a_stale_pipeline_file(tmp_path, capsys):
    for f in PIPELINE_FILES:
        (tmp_path / f).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / f).write_text((ROOT / f).read_text())
    assert dvc_yaml.stale(tmp_path) == []
    (tmp_path / "dvc.yaml").write_text((ROOT / "dvc.yaml").read_text().replace("      - stages/io.py\n", "", 1))
    assert dvc_yaml.stale(tmp_path) == ["dvc.yaml"]
    assert dvc_yaml.main(["--check"]) == 0
    assert "up to date" in capsys.readouterr().out


def test_the_registry_discovery_and_lazy_packages_reach_their_modules():
    # the method registry imports every method module by a computed name; stages.training
    # resolves its names lazily: a stage that names Trainer depends on the engine
    closure = import_closure({"stages.methods.registry"})
    assert "stages/methods/depth/rnw.py" in closure and "stages/methods/depth/steps.py" in closure
    assert "stages/training/engine.py" in import_closure({"stages.dag.train"})
    light = import_closure({"stages.evaluation.curves"})
    assert "stages/training/tracking.py" in light and "stages/training/engine.py" not in light


def test_every_dynamic_import_is_declared():
    """A module that imports by a computed name (importlib / pkgutil) is either a root of the
    walk (the stage tooling, which imports the table's modules), a lazy package (which the walk
    expands) or declared in DYNAMIC_IMPORTS."""
    found = set()
    for path in sorted((ROOT / "stages").rglob("*.py")):
        text = path.read_text()
        if "import_module(" in text or "pkgutil" in text:
            parts = path.relative_to(ROOT).with_suffix("").parts
            found.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    tooling = {m for m in found if m.startswith("stages.tooling.") or m == "stages.training"}
    assert found - tooling == set(dvc_yaml.DYNAMIC_IMPORTS)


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
