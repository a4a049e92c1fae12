"""Every command line of the project: `--help` works, and a user error ends in one line.

The entry points are found, not listed by hand: every script under scripts/ and bench/ with a
``main``, every module of stages.tooling and stages.apps with a ``main``, the console scripts
of pyproject.toml, and each stage of the stage CLI (``python -m stages.tooling.pipeline``)."""
import ast
import importlib
import importlib.util
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from stages.config import InputError, run_cli
from stages.tooling import pipeline

ROOT = Path(__file__).resolve().parent.parent
SCRIPT_DIRS = ("scripts", "bench")
MODULE_PACKAGES = ("stages/tooling", "stages/apps")


def defines_main(path: Path) -> bool:
    """A command line: a module-level ``main`` and an ``if __name__ == "__main__":`` block."""
    text = path.read_text(encoding="utf-8")
    tree = ast.parse(text)
    return ('if __name__ == "__main__":' in text
            and any(isinstance(node, ast.FunctionDef) and node.name == "main" for node in tree.body))


def script_paths() -> list[Path]:
    return sorted(p for d in SCRIPT_DIRS for p in (ROOT / d).glob("*.py") if defines_main(p))


def module_names() -> list[str]:
    return sorted(".".join(p.relative_to(ROOT).with_suffix("").parts)
                  for d in MODULE_PACKAGES for p in (ROOT / d).glob("*.py") if defines_main(p))


def load_script(path: Path):
    """Import a script by path (bench/ scripts import their neighbours, so their folder goes first)."""
    sys.path.insert(0, str(path.parent))
    spec = importlib.util.spec_from_file_location(f"cli_test_{path.parent.name}_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def assert_help(main, capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage:"), out[:200]
    return out


def test_every_entry_point_is_found():
    # the discovery above must see the known ones, or the tests below would pass on nothing
    names = {p.name for p in script_paths()}
    assert {"compare_day_priors.py", "diagnose_depth.py", "bench_train.py", "run_all.py"} <= names
    assert {"stages.tooling.pipeline", "stages.tooling.profiles", "stages.apps.predict"} <= set(module_names())


@pytest.mark.parametrize("path", script_paths(), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_help_of_every_script(path, capsys):
    assert_help(load_script(path).main, capsys)


@pytest.mark.parametrize("name", module_names())
def test_help_of_every_module_command(name, capsys):
    assert_help(importlib.import_module(name).main, capsys)


@pytest.mark.parametrize("stage", sorted(pipeline.STAGES))
def test_help_of_every_stage(stage, capsys):
    out = assert_help(lambda argv: pipeline.main([stage, *argv]), capsys)
    assert "--path NAME=PATH" in out


def test_every_console_script_runs_its_help():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts, "pyproject.toml declares no console script"
    for name, target in scripts.items():
        module, _, function = target.partition(":")
        assert callable(getattr(importlib.import_module(module), function)), target
        exe = Path(sys.executable).parent / name
        if not exe.exists():  # an environment without the project installed as a package
            pytest.skip(f"{name} is not installed beside {sys.executable}")
        done = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        assert done.stdout.startswith("usage: "), done.stdout[:200]


def one_line_error(done: subprocess.CompletedProcess) -> str:
    """The error line of a refused command: exit status 2, no traceback, one line saying
    ``error:`` (argparse's usage lines may stand before it)."""
    assert done.returncode == 2, (done.returncode, done.stderr)
    assert "Traceback" not in done.stderr, done.stderr
    errors = [line for line in done.stderr.splitlines() if "error: " in line]
    assert len(errors) == 1, done.stderr
    return errors[0]


def test_stage_cli_names_a_missing_dataset_in_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "stages.tooling.pipeline", "train_day", "--path",
                           "data_dir=/nonexistent", "--path", f"out_dir={tmp_path / 'out'}"],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert "not a dataset (missing /nonexistent/dataset.json)" in one_line_error(done)
    assert not (tmp_path / "out").exists()  # nothing written for a refused input


@pytest.mark.parametrize("argv, message", [
    (["stages.tooling.profiles", "nosuch"], "unknown profile 'nosuch'"),
    (["stages.apps.predict", "/nonexistent.pt", "/nonexistent.png", "--out", "/nonexistent/out"], "/nonexistent"),
    (["stages.tooling.sweep", "-S", "nokey"], "'nokey' is not KEY=VALUE"),
])
def test_module_commands_end_a_user_error_in_one_line(argv, message):
    done = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert message in one_line_error(done)


@pytest.mark.parametrize("script, argv, message", [
    ("scripts/diagnose_depth.py", ["errors", "/nonexistent/best.pt", "/nonexistent"], "/nonexistent/best.pt"),
    ("scripts/diagnose_sie.py", ["/nonexistent/run", "/nonexistent"], "/nonexistent/run"),
    ("bench/bench_validation.py", ["--data", "/nonexistent"], "missing /nonexistent/dataset.json"),
])
def test_scripts_end_a_user_error_in_one_line(script, argv, message, capsys):
    main = load_script(ROOT / script).main
    assert run_cli(lambda: main(argv), prog=Path(script).name) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_run_cli_keeps_a_bug_traceback_and_passes_the_exit_code(capsys):
    def bad_input():
        raise InputError("params.yaml: engine.max_steps must be >= 1, got 0")

    def missing_file():
        open("/nonexistent/file.json")

    def bug():
        raise KeyError("a programming error")

    assert run_cli(bad_input, prog="tool") == 2
    assert capsys.readouterr().err == "tool: error: params.yaml: engine.max_steps must be >= 1, got 0\n"
    assert run_cli(missing_file, prog="tool") == 2
    assert capsys.readouterr().err == "tool: error: No such file or directory: /nonexistent/file.json\n"
    assert run_cli(lambda: 3) == 3 and run_cli(lambda: None) == 0
    with pytest.raises(KeyError):
        run_cli(bug)
