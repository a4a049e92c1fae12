"""The DAG through DVC and papermill (the static checks of the pipeline files:
tests/test_dvc_static.py).

End to end on the smoke profile, in a copy of the repository with a PATH that lacks .venv/bin
(the stage commands must not depend on PATH): `make repro`'s driver (stages/tooling/repro.py,
two stages at once) produces the report, metrics and plots and a second `dvc repro report` does
nothing; then the documented experiment commands (`make sweep`'s driver with one value,
`dvc exp show --md`, `dvc plots diff`) and the ablation notebook on the same run.
"""
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stages.tooling import notebooks, profiles, repro

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


# ---------------------------------------------------------------- end to end on the smoke profile

def _files_of_repo() -> list[str]:
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout.split("\n")
    # metrics/ and the curves under artifacts/ are the local run's, not the repository's
    return [f for f in out if f and (ROOT / f).is_file() and not f.startswith(("artifacts/", "metrics/"))]


def _env() -> dict:
    """The user's environment without the venv on PATH: stage commands must not need it."""
    path = os.pathsep.join(p for p in os.environ.get("PATH", "").split(os.pathsep)
                           if p and Path(p).resolve() != BIN.resolve())
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "NIGHTSTEPS_PYTHON")}
    return {**env, "PATH": path or "/usr/bin:/bin", "DVC_NO_ANALYTICS": "1"}


def _run(cmd: list[str], cwd: Path, check: bool = True) -> str:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=_env())
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-6000:]}\n{proc.stderr[-6000:]}")
    return proc.stdout + proc.stderr


def _git(repo: Path, *args: str) -> str:
    return _run(["git", "-c", "user.email=t@t", "-c", "user.name=t", *args], repo)


@pytest.fixture(scope="module")
def smoke_repo(tmp_path_factory):
    """A git copy of the repository on the smoke profile with its own .venv (a link to this
    interpreter's environment, as `make venv` would make), after `make repro`'s driver ran
    `report` two stages at a time. The output holds the driver's lines and every stage log."""
    repo = tmp_path_factory.mktemp("dag") / "repo"
    for rel in _files_of_repo():
        if rel == "dvc.lock":  # the committed lock belongs to the default profile
            continue
        dst = repo / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, dst)
    (repo / ".venv").symlink_to(BIN.parent, target_is_directory=True)
    profiles.write("smoke", repo / "params.yaml", profiles_dir=repo / "profiles")
    _git(repo, "init", "-q")
    _git(repo, "add", "-A")
    _git(repo, "commit", "-qm", "smoke")
    t0 = time.time()
    out = _run([str(BIN / "python"), "-m", "stages.tooling.repro", "report", "--jobs", "2", "--threads", "1"], repo)
    logs = "".join(p.read_text() for p in sorted((repo / repro.LOG_DIR).glob("*.log")))
    return repo, out + logs, time.time() - t0


@pytest.mark.slow
def test_smoke_dag_end_to_end(smoke_repo):
    repo, out, _ = smoke_repo
    assert "Running stage 'generate'" in out and "Running stage 'report'" in out
    assert "prepare_" not in out  # real-data preparation is never reached by the main DAG
    assert "KeyboardInterrupt" not in out

    results = (repo / "artifacts/report/results.md").read_text()
    for row in ("sanity_constant", "sanity_ground_plane", "md2", "steps", "steps_denoise"):
        assert row in results, row
    # the smoke profile lists steps_denoise under denoised_night_methods: its frames went
    # through the train_denoiser model
    assert "Running stage 'train_denoiser'" in out and "Running stage 'train_night_denoised@steps_denoise-1024'" in out
    denoised = json.loads((repo / "artifacts/train_night/steps_denoise/seed1024/summary.json").read_text())
    assert denoised["method"] == "steps"
    metrics = json.loads((repo / "artifacts/metrics/synthnight/steps.json").read_text())
    assert metrics["night_test"]["dense"]["protocol"]["gt_kind"] == "dense" and metrics["seeds"] == [1024]
    per_image = json.loads((repo / "artifacts/scores/synthnight/steps/seed1024/per_image.json").read_text())
    rows = per_image["night_test"]["dense"]
    assert per_image["seed"] == 1024 and {"seq", "frame", "abs_rel"} <= set(rows[0])
    assert len(rows) == metrics["night_test"]["dense"]["protocol"]["n_images"]
    headline = json.loads((repo / "metrics/synthnight.json").read_text())
    assert set(headline["night_test"]["dense"]) == {"day", "day_night_bn", "oracle_day_views", "oracle_md2", "md2",
                                                    "rnw", "steps", "steps_denoise"}
    # every split carries the chain statistic of the pairs; one seed chain has no sigma, so no MDE
    differences = headline["night_test"]["differences"]
    assert {"steps-rnw", "rnw-md2", "steps-md2", "md2-oracle_md2", "steps_denoise-steps"} <= set(differences)
    assert differences["steps-md2"]["n"] == 1 and differences["steps-md2"]["mde"] is None
    assert "differences" in headline["day_test"] and "one chain: no interval" in results
    # the no-training floor: the day prior with the night frames' BatchNorm statistics
    night_bn = json.loads((repo / "artifacts/metrics/synthnight/day_night_bn.json").read_text())
    assert night_bn["kind"] == "prior" and night_bn["seeds"] == [1024]
    assert headline["night_test"]["dense"]["day_night_bn"] != headline["night_test"]["dense"]["day"]
    # the same-budget oracle: md2's night run on the matched day views, scored on the day views
    oracle = json.loads((repo / "artifacts/metrics/synthnight/oracle_md2.json").read_text())
    assert oracle["kind"] == "oracle" and oracle["seeds"] == [1024]
    oracle_run = json.loads((repo / "artifacts/train_night/oracle_md2/seed1024/summary.json").read_text())
    assert "train_day/seed1024/" in json.dumps(oracle_run)
    assert "Night penalty: md2" in results and "against oracle_md2" in results
    assert "| oracle_md2 | 1024 | val/abs_rel |" in results  # its learning curve
    # a seeded chain: one day prior per seed, scored per seed as the day and oracle rows
    assert (repo / "artifacts/train_day/seed1024/dvclive/plots/metrics").is_dir()
    assert "Running stage 'train_day@1024'" in out and "Running stage 'score_day@oracle_day_views-1024'" in out
    day = json.loads((repo / "artifacts/metrics/synthnight/day.json").read_text())
    assert day["kind"] == "prior" and day["seeds"] == [1024]
    steps_run = json.loads((repo / "artifacts/train_night/steps/seed1024/summary.json").read_text())
    assert "train_day/seed1024/" in json.dumps(steps_run), "the night run of seed 1024 starts from day prior 1024"
    assert "Running stage 'pretrain_sie@1024'" in out  # and from the SIE of its seed
    assert steps_run["sie_checkpoint"].endswith("pretrain_sie/seed1024/checkpoints/best.pt"), steps_run
    # every night method's saved predictions reach the report's figures
    index = json.loads((repo / "artifacts/predictions/synthnight/index.json").read_text())
    for method in ("md2", "steps", "steps_denoise"):
        assert method in index["methods"], method
        assert list((repo / "artifacts/predictions/synthnight" / method).glob("*.npy")), method
        assert (repo / f"artifacts/report/figures/{method}.png").is_file(), method
    assert "no predictions to draw" not in results
    # the learning curves of the day prior, the SIE and every night run, with the flattening table
    assert "## Learning curves" in results and "| steps | 1024 | val/abs_rel |" in results and "| day | 1024 |" in results
    for name in ("day", "sie", "night"):
        assert (repo / f"artifacts/report/figures/curves_{name}.png").is_file(), name
    for stage in ("generate", "baselines", "train_day_seed1024", "pretrain_sie_seed1024", "train_night_steps_seed1024", "train_denoiser",
                  "train_night_steps_denoise_seed1024", "score_steps_seed1024", "score_day_seed1024", "score_oracle_day_views_seed1024",
                  "score_day_night_bn_seed1024", "evaluate", "report"):
        assert (repo / f"artifacts/notebooks/{stage}.ipynb").is_file(), stage
    # git tracks the headline metrics and the curves, not the rest of artifacts/
    status = _git(repo, "status", "--porcelain", "--untracked-files=all")
    assert "metrics/synthnight.json" in status and "dvclive/plots/metrics" in status
    assert "metrics/enhancement_synthnight.json" in status
    assert "checkpoints" not in status and "summary.json" not in status

    shown = _run([str(BIN / "dvc"), "metrics", "show", "--json"], repo)
    assert "abs_rel" in shown and "dark_lift" in shown

    again = _run([str(BIN / "dvc"), "repro", "report"], repo)
    assert "Running stage" not in again
    assert "didn't change" in again or "up to date" in again


@pytest.mark.slow
def test_documented_sweep_commands(smoke_repo):
    """README's sweep (`make sweep`'s driver, with one value where README sweeps two, which only
    doubles the time): each point a `dvc exp run --temp` in the foreground, then the comparison
    table and the curves. Thanks to the run-cache, the experiment re-runs only train_night
    steps and what follows it."""
    repo, _, _ = smoke_repo
    _git(repo, "add", "-A")
    _git(repo, "commit", "-qm", "baseline run")
    dvc = str(BIN / "dvc")
    log = _run([sys.executable, "-m", "stages.tooling.sweep", "-S", "train_night.steps.mask=mh"], repo)
    assert "[1/1] dvc exp run --temp -S train_night.steps.mask=mh" in log, log[-3000:]
    assert "Running stage 'train_night@steps-1024'" in log and "Running stage 'train_day" not in log, log[-3000:]
    # the driver ends with the table; `dvc exp show` gives the same
    table = _run([dvc, "exp", "show", "--md", "--only-changed", "--drop", ".*/"], repo)
    rows = [ln for ln in table.splitlines() if ln.startswith("|") and "---" not in ln]
    header, body = rows[0], rows[1:]
    assert header in log, log[-3000:]
    assert "train_night.steps.mask" in header and "steps.abs_rel" in header and "/" not in header, table
    column = header.split("|").index(next(c for c in header.split("|") if "train_night.steps.mask" in c))
    values = {ln.split("|")[column].strip() for ln in body}
    assert {"mh", "muc"} <= values, table
    exps = _run([dvc, "exp", "ls", "--name-only"], repo).split()
    assert len(exps) == 1, exps
    plots = _run([dvc, "plots", "diff", "HEAD", exps[0], "--json"], repo)
    assert "train_night/steps/seed1024/dvclive/plots/metrics" in plots, plots[:2000]
    assert not _git(repo, "status", "--porcelain", "params.yaml"), "the workspace's params.yaml is untouched"


def test_stage_commands_run_without_the_venv_on_path(tmp_path):
    """bin/run-notebook finds the checkout's .venv by itself (a queued experiment runs in
    .dvc/tmp/exps/<run>/, below it)."""
    repo = tmp_path / "repo"
    run_dir = repo / ".dvc" / "tmp" / "exps" / "run1"
    run_dir.mkdir(parents=True)
    (repo / ".venv").symlink_to(BIN.parent, target_is_directory=True)
    nb = notebooks.build_notebook(notebooks.SPECS[0])
    nb.cells = [nb.cells[1], notebooks.nbformat.v4.new_code_cell("import papermill, sys\nprint(sys.executable)")]
    (run_dir / "in.ipynb").write_text(notebooks.nbformat.writes(nb))
    out = _run([str(ROOT / "bin/run-notebook"), "in.ipynb", "out/done.ipynb", "-p", "out_dir", "x"], run_dir)
    done = json.loads((run_dir / "out/done.ipynb").read_text())
    printed = "".join("".join(o.get("text", "")) for c in done["cells"] for o in c.get("outputs", []))
    assert str(repo / ".venv") in printed or str(BIN.parent) in printed, printed
    assert "KeyboardInterrupt" not in out


@pytest.mark.slow
def test_ablation_notebook_draws_table_and_curves(smoke_repo):
    """README's ablation command on the smoke DAG's day prior and SIE: two variants, one seed."""
    repo, _, _ = smoke_repo
    _run(["bin/run-notebook", "notebooks/ablation.ipynb", "artifacts/notebooks/ablation.ipynb",
          "-y", "{variants: [md2, steps_mh], seeds: [1024], out_dir: artifacts/ablation_test}"], repo)
    table = (repo / "artifacts/ablation_test/table.md").read_text()
    assert "| md2 | 1 |" in table and "| steps_mh | 1 |" in table and "night_test, dense GT" in table
    assert (repo / "artifacts/ablation_test/curves.png").stat().st_size > 1000
    assert (repo / "artifacts/ablation_test/scores/steps_mh/seed1024/per_image.json").is_file()
