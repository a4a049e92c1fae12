"""Every shell command in a fenced ```bash / ```sh / ```console block of README.md and docs/*.md
is run by a test: verbatim, through the stage CLI or DVC's override parser, or by the named
existing test that runs it on a fixture or with one documented smoke override.

To document a new command, add its exact text (comments dropped, continuation lines joined,
runs of spaces collapsed: what ``documented_commands`` prints) to ``COMMANDS`` with one of:

- ``Verbatim()``: fast and self-contained; run as written from the repository root;
- ``StageCli()``: ``python -m stages.tooling.pipeline ...`` (also under ``torchrun``); parsed and
  validated by the CLI itself (arguments, ``--path`` names, the params file with every ``--set``),
  with the stage's ``run()`` replaced by a recorder;
- ``Experiment()``: ``dvc exp run -S ...``, ``make sweep SET=...`` and ``make ablations``; every
  ``-S`` is applied to a copy of params.yaml by DVC's own override parser (a missing key needs
  ``+``, an existing key refuses it), then every stage's config is validated;
- ``Covered("tests/test_x.py::test_name", how)``: an existing test runs it, on a fixture or with
  the override ``how`` names; the test must exist.
"""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from stages.tooling import pipeline

ROOT = Path(__file__).resolve().parent.parent
SHELL_BLOCKS = ("bash", "sh", "shell", "console")


@dataclass(frozen=True)
class Verbatim:
    timeout_s: int = 120


@dataclass(frozen=True)
class StageCli:
    pass


@dataclass(frozen=True)
class Experiment:
    pass


@dataclass(frozen=True)
class Covered:
    test: str
    how: str


SMOKE_DAG = "tests/test_dvc_pipeline.py::test_smoke_dag_end_to_end"
PREDICT = "tests/test_predict.py::test_cli_runs_via_main"

COMMANDS: dict[str, Verbatim | StageCli | Experiment | Covered] = {
    # README.md
    "make repro": Covered(SMOKE_DAG, "the smoke profile (profiles/smoke.yaml) instead of the default: the same DAG, "
                                     "driver and stages on a tiny SynthNight"),
    "make test": Covered("tests/test_doc_commands.py::test_every_documented_command_is_registered",
                         "it is the suite this test belongs to"),
    "make ablations": Experiment(),
    ".venv/bin/dvc exp run -S 'train_night.steps.mask=mh'": Experiment(),
    ".venv/bin/python -m stages.tooling.profiles paper_nuscenes": Covered(
        "tests/test_pipeline.py::test_every_profile_validates_every_stage", "renders each profile in memory"),
    ".venv/bin/dvc repro prepare/dvc.yaml:prepare_nuscenes": Covered(
        "tests/test_prepare_nuscenes.py::test_sizes_cap_and_layers", "the stage's run() on a native-format fixture"),
    ".venv/bin/dvc exp run -S 'train_common.engine.device=cuda'": Experiment(),
    ".venv/bin/torchrun --standalone --nproc_per_node 8 -m stages.tooling.pipeline train_day --seed 1024 "
    "--path data_dir=data/nuscenes --path out_dir=artifacts/train_day/seed1024": StageCli(),
    ".venv/bin/nightsteps-predict --help": Verbatim(),
    ".venv/bin/python -m stages.tooling.architecture": Verbatim(),
    # docs/results.md
    ".venv/bin/python -m stages.tooling.results_doc": Covered(
        "tests/test_docs.py::test_results_doc_and_readme_are_rendered_from_the_metrics_files",
        "compares what it would write with the committed files"),
    # docs/findings.md
    ".venv/bin/python -m stages.tooling.pipeline train_day --seed 1024 --set method=md2_gt_depth "
    "--set model.init_depth=13.6 --path data_dir=data/synthnight --path out_dir=/tmp/bound/seed1024": StageCli(),
    ".venv/bin/python scripts/diagnose_depth.py errors /tmp/bound/seed1024 data/synthnight --split day_train "
    "--stride 4": Covered("tests/test_diagnose_depth.py::test_regions_partition_the_pixels_at_any_cap",
                          "the breakdown on synthetic depth maps"),
    ".venv/bin/python scripts/diagnose_depth.py objective /tmp/bound/seed1024 data/synthnight "
    "artifacts/train_day/seed1024 --stride 5": Covered(
        "tests/test_diagnose_depth.py::test_features_shows_what_the_feature_net_learned",
        "the objective subcommand on a tiny run and dataset"),
    ".venv/bin/python -m stages.tooling.pipeline train_day --seed 1024 --set loss.mask_out_of_view=true "
    "--path data_dir=data/synthnight --path out_dir=/tmp/lever/seed1024": StageCli(),
    ".venv/bin/python scripts/compare_day_priors.py data/synthnight /tmp/cmp --candidate /tmp/lever/seed1024 "
    "/tmp/lever/seed1 /tmp/lever/seed2 --baseline artifacts/train_day/seed1024 artifacts/train_day/seed1 "
    "artifacts/train_day/seed2": Covered(
        "tests/test_compare_day_priors.py::test_a_better_arm_gets_a_negative_interval_from_written_scores",
        "two arms of written scores on a fixture"),
    ".venv/bin/python -m stages.tooling.pipeline pretrain_sie --seed 1024 --set engine.max_steps=250 "
    "--set engine.ckpt_every=250 --set sie.illumination_channels=1 --path data_dir=data/synthnight "
    "--path out_dir=/tmp/sie/c1_s1024": StageCli(),
    ".venv/bin/python scripts/diagnose_sie.py /tmp/sie/c1_s1024 data/synthnight --checkpoint last": Covered(
        "tests/test_diagnose_sie.py::test_reports_the_open_share_of_a_pretrained_and_a_joint_sie",
        "a pretrained and a joint SIE on a fixture"),
    ".venv/bin/python scripts/diagnose_depth.py masks artifacts/train_night/steps/seed1024 data/synthnight "
    "--split night_test --out docs/figures/steps_masks.png": Covered(
        "tests/test_diagnose_depth.py::test_night_statistics_scores_a_day_prior_with_its_own_and_with_night_statistics",
        "the script's checkpoint and dataset loading on a tiny run"),
    ".venv/bin/python scripts/diagnose_depth.py night_statistics artifacts/train_day/seed1024 data/synthnight "
    "artifacts/train_day/seed1 artifacts/train_day/seed2 --split night_test --compare "
    "artifacts/scores/synthnight/md2/seed1024 artifacts/scores/synthnight/md2/seed1 "
    "artifacts/scores/synthnight/md2/seed2": Covered(
        "tests/test_diagnose_depth.py::test_night_statistics_scores_a_day_prior_with_its_own_and_with_night_statistics",
        "day priors and md2 scores of a tiny run"),
    ".venv/bin/python scripts/seed_interval_coverage.py artifacts/metrics/synthnight steps rnw": Covered(
        "tests/test_seed_interval_coverage.py::test_seed_effects_make_the_bootstrap_cover_less_than_the_t_interval",
        "per-image scores of two methods on a fixture"),
    "git diff --stat dvc.lock metrics/": Verbatim(),
    # docs/performance.md
    "make bench": Covered("tests/test_bench_scripts.py::test_before_times_the_pre_batching_objective_beside_the_batched_one",
                          "the bench scripts' main() with a few steps at tiny sizes"),
    ".venv/bin/python bench/bench_train.py --threads 2 --variants md2,steps --steps 8 --warmup 2": Covered(
        "tests/test_bench_scripts.py::test_amp_pair_times_each_variant_again_in_bf16_autocast",
        "bench_train's main() with one step at a tiny size"),
    ".venv/bin/python bench/bench_depth_latency.py --only r50 --sizes 96x320 --repeats 40 --threads 2 --bf16": Covered(
        "tests/test_predict.py::test_cli_precision_bf16", "the bf16 depth net the bench times, on a fixture checkpoint"),
    # docs/paper.md
    "make venv": Covered(SMOKE_DAG, "the smoke DAG test runs in the .venv this target builds"),
    ".venv/bin/dvc repro report": Covered(SMOKE_DAG, "the smoke profile's DAG up to report"),
    "cat artifacts/report/results.md": Covered(SMOKE_DAG, "asserts the smoke run's report exists"),
    ".venv/bin/torchrun --standalone --nproc_per_node 8 -m stages.tooling.pipeline pretrain_sie --seed 1024 "
    "--path data_dir=data/nuscenes --path out_dir=artifacts/pretrain_sie/seed1024": StageCli(),
    ".venv/bin/torchrun --standalone --nproc_per_node 8 -m stages.tooling.pipeline train_night --variant steps "
    "--seed 1024 --path data_dir=data/nuscenes --path out_dir=artifacts/train_night/steps/seed1024 "
    "--path day_checkpoint=artifacts/train_day/seed1024/checkpoints/best.pt "
    "--path sie_checkpoint=artifacts/pretrain_sie/seed1024/checkpoints/best.pt": StageCli(),
    ".venv/bin/dvc commit -f train_day pretrain_sie train_night": Covered(
        "tests/test_training_distributed.py::test_two_gloo_processes_agree_resume_and_match_one_process",
        "the torchrun training these stages record"),
    # docs/predict.md
    ".venv/bin/nightsteps-predict artifacts/train_night/steps/seed1024/checkpoints/best.pt night.png my_frames/ "
    "drive.mp4 --out predictions/steps": Covered(
        "tests/test_predict.py::test_steps_folder_and_video_write_every_file_at_the_original_size",
        "a STEPS fixture checkpoint on a folder and a video"),
    ".venv/bin/nightsteps-predict artifacts/train_night/steps/seed1024 my_frames/ --out pred --median-depth 12": Covered(
        "tests/test_predict.py::test_scale_multiplies_depth_and_median_sets_it", "a fixture checkpoint"),
    ".venv/bin/python -m stages.apps.predict artifacts/train_night/md2/seed1024 my_frames/ --out predictions/md2": Covered(
        "tests/test_predict.py::test_md2_writes_no_enhanced_or_mask_and_says_so", "an md2 fixture run folder"),
    # docs/datasets.md: tests/test_datasets_docs.py reads these blocks from the page and runs them
    "make nuscenes": Covered(
        "tests/test_prepare_nuscenes.py::test_matches_devkit_map_pointcloud_to_image",
        "imports the devkit that `make nuscenes` installs (the same recipe as `make venv`)"),
    "bin/run-notebook notebooks/prepare_nuscenes.ipynb artifacts/notebooks/prepare_nuscenes.ipynb -p params_path params.yaml "
    "-p src_dir /datasets/nuscenes -p out_dir data/nuscenes": Covered(
        "tests/test_datasets_docs.py::test_block_runs_on_fixtures", "verbatim, the paths swapped for a native-format fixture"),
    ".venv/bin/python -m stages.tooling.profiles paper_robotcar": Covered(
        "tests/test_datasets_docs.py::test_block_runs_on_fixtures", "the page's block, written to a temporary params file"),
    "bin/run-notebook notebooks/prepare_robotcar.ipynb artifacts/notebooks/prepare_robotcar.ipynb -p params_path params.yaml "
    "-p src_dir /datasets/robotcar -p out_dir data/robotcar": Covered(
        "tests/test_datasets_docs.py::test_block_runs_on_fixtures", "verbatim, the paths swapped for a native-format fixture"),
    ".venv/bin/python -m stages.tooling.profiles paper_carla_epe": Covered(
        "tests/test_datasets_docs.py::test_block_runs_on_fixtures", "the page's block, written to a temporary params file"),
    "bin/run-notebook notebooks/prepare_carla_epe.ipynb artifacts/notebooks/prepare_carla_epe.ipynb -p params_path params.yaml "
    "-p src_dir /datasets/carla_epe -p out_dir data/carla_epe": Covered(
        "tests/test_datasets_docs.py::test_block_runs_on_fixtures", "verbatim, the paths swapped for a native-format fixture"),
}


# --- collecting the documented commands -------------------------------------------------------


def _strip_comment(line: str) -> str:
    """``line`` without a trailing ``# comment`` (a ``#`` outside quotes after a blank)."""
    quote = None
    for i, char in enumerate(line):
        if quote:
            quote = None if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def _complete(command: str) -> bool:
    """Whether ``command`` is a whole shell command: quotes closed, every ``for``/``while`` done,
    no trailing backslash, no open heredoc."""
    if command.endswith("\\"):
        return False
    heredoc = re.search(r"<<-?\s*'?(\w+)'?", command)
    if heredoc and not re.search(rf"\n{heredoc[1]}$", command):
        return False
    try:
        words = shlex.split(command, comments=False)
    except ValueError:
        return False
    opened = sum(w in ("do",) for w in words)
    closed = sum(w in ("done", "done;") for w in words)
    return opened <= closed


def _normalise(command: str) -> str:
    command = re.sub(r"\\\n\s*", " ", command)
    return re.sub(r"[ \t]+", " ", command).strip()


def commands_of(text: str) -> list[tuple[int, str]]:
    """(line number, command) of every command in the shell blocks of a markdown text."""
    found, pending, start, language = [], "", 0, None
    for number, line in enumerate(text.splitlines(), 1):
        if language is None:
            match = re.match(r"```(\w*)", line)
            if match:
                language = match[1] or "text"
            continue
        if line.startswith("```"):
            if pending:
                found.append((start, _normalise(pending)))
            pending, language = "", None
            continue
        if language not in SHELL_BLOCKS:
            continue
        if language == "console" and not pending:
            if not line.startswith("$ "):
                continue  # output of the command above
            line = line[2:]
        heredoc_open = pending and re.search(r"<<-?\s*'?\w+'?", pending) and not _complete(pending)
        piece = line if heredoc_open else _strip_comment(line)
        if not pending:
            if not piece.strip():
                continue
            start = number
            pending = piece
        else:
            pending += "\n" + piece
        if _complete(pending):
            found.append((start, _normalise(pending)))
            pending = ""
    return found


def documented_commands() -> dict[str, list[str]]:
    """Every documented command and where it stands (``file:line``)."""
    where: dict[str, list[str]] = {}
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for line, command in commands_of(path.read_text()):
            where.setdefault(command, []).append(f"{path.relative_to(ROOT)}:{line}")
    return where


def test_commands_are_cut_at_comments_continuations_quotes_and_loops():
    text = ("```bash\n# a comment line\nmake repro   # with a comment\n.venv/bin/python -c \"\nprint('#1')\"\n"
            "a --x \\\n    --y 'z # not a comment'\nfor s in 1 2; do\n  echo $s\ndone\n```\n"
            "```python\nnot_a_command()\n```\n```console\n$ make test\n713 passed\n```\n")
    assert [c for _, c in commands_of(text)] == [
        "make repro", ".venv/bin/python -c \"\nprint('#1')\"", "a --x --y 'z # not a comment'",
        "for s in 1 2; do\n echo $s\ndone", "make test"]


def test_every_documented_command_is_registered():
    missing = [f"{places[0]}: {command!r}" for command, places in documented_commands().items()
               if command not in COMMANDS]
    assert missing == [], ("documented commands no test runs; register each in COMMANDS of "
                           "tests/test_doc_commands.py:\n" + "\n".join(missing))


def test_every_registered_command_is_documented():
    stale = sorted(set(COMMANDS) - set(documented_commands()))
    assert stale == [], f"registered but no longer in README.md or docs/: {stale}"


# --- running them -----------------------------------------------------------------------------


def _of_kind(kind: type) -> list[str]:
    return [command for command, entry in COMMANDS.items() if isinstance(entry, kind)]


@pytest.mark.parametrize("command", _of_kind(Covered))
def test_covered_commands_name_an_existing_test(command):
    entry = COMMANDS[command]
    file, _, name = entry.test.partition("::")
    assert (ROOT / file).is_file(), f"{command!r}: {file} does not exist"
    assert re.search(rf"^def {re.escape(name)}\(", (ROOT / file).read_text(), re.M), (
        f"{command!r}: {entry.test} does not exist")
    assert entry.how, command


@pytest.mark.parametrize("command", _of_kind(Verbatim))
def test_verbatim_commands_run(command):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    done = subprocess.run(["bash", "-c", command], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=COMMANDS[command].timeout_s)
    assert done.returncode == 0, f"{command!r} failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"


@pytest.mark.parametrize("command", _of_kind(StageCli))
def test_stage_cli_commands_validate(command, monkeypatch):
    words = shlex.split(command)
    argv = words[words.index("stages.tooling.pipeline") + 1:]
    ran = []
    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(pipeline, "run_stage", lambda stage, cfg, **paths: ran.append((stage, paths)) or {})
    assert pipeline.main(argv) == 0
    assert [stage for stage, _ in ran] == [argv[0]]


def _set_values(command: str) -> list[str]:
    """The ``-S`` overrides a documented experiment command applies."""
    words = shlex.split(command)
    if words[:2] == ["make", "ablations"]:
        makefile = (ROOT / "Makefile").read_text()
        methods = re.search(r"^ABLATION_METHODS \?= (.+)$", makefile, re.M)[1]
        denoised = re.search(r"^ABLATION_DENOISED \?= (.+)$", makefile, re.M)[1]
        return [f"night_methods={methods}", f"denoised_night_methods={denoised}"]
    if words[:2] == ["make", "sweep"]:
        return [w.partition("=")[2] for w in words[2:] if w.startswith("SET=")]
    return [words[i + 1] for i, w in enumerate(words) if w in ("-S", "--set-param")]


@pytest.mark.parametrize("command", _of_kind(Experiment))
def test_experiment_commands_apply_and_validate(command, tmp_path):
    from dvc.utils.hydra import apply_overrides

    from stages.tooling.sweep import expand

    values = _set_values(command)
    assert values, f"{command!r} sets nothing"
    for point in expand(values):  # a sweep's comma values are one experiment each
        params = tmp_path / "params.yaml"
        params.write_text((ROOT / "params.yaml").read_text())
        apply_overrides(str(params), point)  # refuses a missing key without '+' and '+' on an existing one
        rendered = yaml.safe_load(params.read_text())
        pipeline.trained_checkpoints(rendered)
        for stage in pipeline.STAGES:  # as tests/test_pipeline.py validates every profile
            for variant in rendered["night_methods"] if stage == "train_night" else [None]:
                pipeline.load_stage_config(stage, rendered, variant=variant)


def test_experiment_check_refuses_a_stale_override(tmp_path):
    from dvc.exceptions import InvalidArgumentError
    from dvc.utils.hydra import apply_overrides

    params = tmp_path / "params.yaml"
    params.write_text((ROOT / "params.yaml").read_text())
    with pytest.raises(InvalidArgumentError, match="--set-param"):
        apply_overrides(str(params), ["train_night.steps.sie.lr=1e-3"])  # params.yaml lacks it: needs '+'
    with pytest.raises(InvalidArgumentError, match="--set-param"):
        apply_overrides(str(params), ["+train_common.loss.mask_out_of_view=true"])  # it exists: '+' fails
