"""The whole DAG on the smoke profile through DVC and papermill, in a copy of the repo:
`dvc repro report` produces the report, metrics and plots, and a second run does nothing."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from stages import profiles

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


def _files_of_repo() -> list[str]:
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout.split("\n")
    return [f for f in out if f and (ROOT / f).is_file()]


def _run(cmd: list[str], cwd: Path) -> str:
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "DVC_NO_ANALYTICS": "1"}
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc.stdout + proc.stderr


@pytest.mark.slow
def test_smoke_dag_end_to_end(tmp_path):
    repo = tmp_path / "repo"
    for rel in _files_of_repo():
        if rel == "dvc.lock":  # the committed lock belongs to the default profile
            continue
        dst = repo / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, dst)
    profiles.write("smoke", repo / "params.yaml", profiles_dir=repo / "profiles")
    _run(["git", "init", "-q"], repo)
    _run(["git", "-c", "user.email=t@t", "-c", "user.name=t", "add", "-A"], repo)
    _run(["git", "-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "smoke"], repo)

    out = _run([str(BIN / "dvc"), "repro", "report"], repo)
    assert "Running stage 'generate'" in out and "Running stage 'report'" in out

    results = (repo / "artifacts/report/results.md").read_text()
    for row in ("sanity_constant", "sanity_ground_plane", "md2", "steps", "steps_denoise"):
        assert row in results, row
    # the smoke profile lists steps_denoise under denoised_night_methods: its frames went
    # through the train_denoiser model
    assert "Running stage 'train_denoiser'" in out and "Running stage 'train_night_denoised@steps_denoise'" in out
    denoised = json.loads((repo / "artifacts/train_night/steps_denoise/summary.json").read_text())
    assert denoised["method"] == "steps"
    metrics = json.loads((repo / "artifacts/metrics/synthnight/steps.json").read_text())
    assert metrics["night_test"]["dense"]["protocol"]["gt_kind"] == "dense"
    assert (repo / "artifacts/train_day/dvclive/plots/metrics").is_dir()
    for stage in ("generate", "baselines", "train_day", "train_night_steps", "train_denoiser",
                  "train_night_steps_denoise", "evaluate", "report"):
        assert (repo / f"artifacts/notebooks/{stage}.ipynb").is_file(), stage

    shown = _run([str(BIN / "dvc"), "metrics", "show", "--json"], repo)
    assert "abs_rel" in shown

    again = _run([str(BIN / "dvc"), "repro", "report"], repo)
    assert "Running stage" not in again
    assert "didn't change" in again or "up to date" in again
