"""Pipeline mechanics: notebooks committed clean and in sync with their specification,
profiles render, every stage's params section validates, dvc.yaml names what exists."""
import json
import subprocess
from pathlib import Path

import pytest
import yaml

from stages.tooling import notebooks, pipeline, profiles
from stages.config import ConfigError

ROOT = Path(__file__).resolve().parent.parent


def _tracked_notebooks():
    out = subprocess.run(["git", "ls-files", "*.ipynb"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    return [ROOT / p for p in out] or sorted(ROOT.glob("notebooks/*.ipynb"))


def test_notebooks_have_no_outputs():
    files = _tracked_notebooks()
    assert files, "no notebooks found"
    for path in files:
        nb = json.loads(path.read_text())
        for cell in nb["cells"]:
            assert not cell.get("outputs"), f"{path} has outputs: strip them"
            assert not cell.get("execution_count"), f"{path} has execution counts: strip them"


def test_stage_notebooks_match_their_specification():
    assert notebooks.stale() == [], "run `make notebooks` and commit the result"


def test_stage_notebooks_have_a_parameters_cell():
    for spec in notebooks.SPECS:
        nb = json.loads(notebooks.render(spec))
        tagged = [c for c in nb["cells"] if "parameters" in c.get("metadata", {}).get("tags", [])]
        assert len(tagged) == 1, spec.stage


def test_params_yaml_is_the_default_profile():
    rendered = profiles.render("default")
    on_disk = yaml.safe_load((ROOT / "params.yaml").read_text())
    assert on_disk == rendered, "params.yaml differs from profiles/default.yaml: run `make profile NAME=default`"


@pytest.mark.parametrize("name", profiles.available())
def test_every_profile_validates_every_stage(name):
    params = profiles.render(name)
    for stage in pipeline.STAGES:
        variants = params["night_methods"] if stage == "train_night" else [None]
        for variant in variants:
            cfg = pipeline.load_stage_config(stage, params, variant=variant)
            assert cfg is not None


def test_default_profile_sets_every_key_every_stage_reads():
    # profiles/default.yaml calls itself complete: no DAG run may take a value from a dataclass
    # default that the profile does not show (the engine's lr 1e-4 against the profile's 2e-4)
    params = profiles.render("default")
    for stage in pipeline.STAGES:
        variants = list(params["train_night"]) if stage == "train_night" else [None]
        for variant in variants:
            assert pipeline.unset_stage_keys(stage, params, variant) == [], (stage, variant)


def test_unset_keys_names_nested_fields():
    params = profiles.render("default")
    del params["train_common"]["engine"]["lr"]
    del params["train_common"]["sie"]
    missing = pipeline.unset_stage_keys("train_night", params, "steps")
    assert "engine.lr" in missing and "sie.lr" in missing and "sie.init_offset" in missing
    assert "engine.max_steps" not in missing


def test_profile_errors_are_clear(tmp_path):
    with pytest.raises(ConfigError, match="unknown profile 'nope'"):
        profiles.render("nope")
    (tmp_path / "default.yaml").write_text("a: {x: 1}\n")
    (tmp_path / "bad.yaml").write_text("b: {x: 2}\n")
    with pytest.raises(ConfigError, match=r"sections \['b'\] are not in profiles/default.yaml"):
        profiles.render("bad", tmp_path)


def test_bad_override_names_section_key_and_value():
    with pytest.raises(ConfigError, match=r"generate\.\w+|unknown key"):
        pipeline.load_stage_config("generate", ROOT / "params.yaml", {"no_such_key": 1})
    with pytest.raises(ConfigError, match="needs a variant"):
        pipeline.load_stage_config("train_night", ROOT / "params.yaml")


def test_trained_checkpoints_follow_night_methods_and_seeds(tmp_path):
    params = profiles.render("default")
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    ckpts = pipeline.trained_checkpoints(path, "artifacts")
    assert list(ckpts) == [(m, s) for m in params["night_methods"] for s in params["seeds"]]
    seed = params["seeds"][0]
    assert ckpts[("steps", seed)] == f"artifacts/train_night/steps/seed{seed}/checkpoints/best.pt"
    params["night_methods"] = ["nope"]
    path.write_text(yaml.safe_dump(params))
    with pytest.raises(ConfigError, match=r"night_methods \['nope'\] have no section"):
        pipeline.trained_checkpoints(path)


@pytest.mark.parametrize("seeds, error", [
    ([], "seeds must be a non-empty list of integers"), ("1", "seeds must be a non-empty list"),
    ([1, 1], r"seeds \[1, 1\] lists a seed more than once"), ([1, True], "seeds must be"),
])
def test_bad_seeds_are_named(seeds, error):
    params = {**profiles.render("default"), "seeds": seeds}
    with pytest.raises(ConfigError, match=error):
        pipeline.trained_checkpoints(params)


def test_seed_replaces_engine_seed():
    params = profiles.render("smoke")
    cfg = pipeline.load_stage_config("train_night", params, {"engine": {"seed": 5}}, variant="md2", seed=7)
    assert cfg.engine.seed == 7
    with pytest.raises(ConfigError, match="stage 'evaluate' trains nothing"):
        pipeline.load_stage_config("evaluate", params, seed=7)


def test_unknown_top_level_section_is_named(tmp_path):
    params = profiles.render("smoke")
    params["evalute"] = {"max_images": 1}
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    with pytest.raises(ConfigError, match=r"unknown top-level section\(s\) 'evalute' \(did you mean 'evaluate'\?\)"):
        pipeline.load_stage_config("generate", path)


def test_yaml_exponent_without_dot_is_a_float(tmp_path):
    params = profiles.render("smoke")
    params["train_night"]["md2"]["engine"]["lr"] = "1e-3"  # what PyYAML makes of `lr: 1e-3`
    assert yaml.safe_load("lr: 1e-3")["lr"] == "1e-3"
    assert pipeline.load_stage_config("train_night", params, variant="md2").engine.lr == 1e-3


def _checkpoints_or_error(tmp_path, params, error):
    """trained_checkpoints of ``params`` written to a file; None after checking ``error``."""
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    if error is None:
        return pipeline.trained_checkpoints(path, "artifacts")
    with pytest.raises(ConfigError, match=error):
        pipeline.trained_checkpoints(path)
    return None


@pytest.mark.parametrize("plain, denoised, error", [
    (["md2", "steps"], ["steps_denoise"], None),
    (["md2", "steps_denoise"], [], r"night_methods lists 'steps_denoise', whose train_night.steps_denoise.denoise is "
                                   r"true: list it under denoised_night_methods"),
    (["md2"], ["steps"], r"denoised_night_methods lists 'steps'.*denoise is false: list it under night_methods"),
    (["md2", "md2"], [], r"\['md2'\] listed more than once"),
])
def test_denoised_variants_have_their_own_list(tmp_path, plain, denoised, error):
    params = profiles.render("default")
    params["night_methods"], params["denoised_night_methods"] = plain, denoised
    ckpts = _checkpoints_or_error(tmp_path, params, error)
    if ckpts is not None:
        assert list(ckpts) == [(m, s) for m in [*plain, *denoised] for s in params["seeds"]]
        assert ckpts[("steps_denoise", 1024)] == "artifacts/train_night/steps_denoise/seed1024/checkpoints/best.pt"


@pytest.mark.parametrize("name, views, error", [
    ("oracle_md2", "day_matched", None),
    ("oracle_md2", "frames", r"night_methods lists 'oracle_md2', whose train_night.oracle_md2.data.train_views is "
                             r"frames: .*must be named oracle_<name>"),
    ("md2_days", "day_matched", r"night_methods lists 'md2_days', whose .*train_views is day_matched"),
])
def test_variants_trained_on_day_views_are_named_oracle(tmp_path, name, views, error):
    params = profiles.render("default")
    params["train_night"] = {**params["train_night"], name: {"method": "md2", "data": {"train_views": views}}}
    params["night_methods"] = ["md2", name]
    ckpts = _checkpoints_or_error(tmp_path, params, error)
    assert ckpts is None or (name, 1024) in ckpts


@pytest.mark.parametrize("pipeline_file", ["dvc.yaml", "prepare/dvc.yaml"])
def test_dvc_yaml_stage_notebooks_exist(pipeline_file):
    dvc = yaml.safe_load((ROOT / pipeline_file).read_text())
    for name, stage in dvc["stages"].items():
        body = stage.get("do", stage)
        words = body["cmd"].split()
        nb = words[words.index("bin/run-notebook") + 1]  # bin/run-notebook <notebook> <output> ...
        assert (ROOT / nb).is_file(), f"{pipeline_file} stage {name}: {nb} missing"
        for dep in body.get("deps", []):
            if "${" not in dep and not dep.startswith("artifacts/"):
                assert (ROOT / dep).exists(), f"{pipeline_file} stage {name}: dependency {dep} missing"


def test_stage_cli_validates_and_runs(tmp_path, capsys):
    from fixtures_tiny import make_tiny_dataset

    data = make_tiny_dataset(tmp_path / "tiny")
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(profiles.render("smoke")))
    with pytest.raises(SystemExit) as info:
        pipeline.main(["baselines", "--params", str(params), "--set", "clahe_grid=0",
                       "--path", f"data_dir={data}", "--path", f"out_dir={tmp_path / 'b'}"])
    assert info.value.code == 2
    assert "baselines.clahe_grid: 0 is below the minimum 1" in capsys.readouterr().err
    assert pipeline.main(["baselines", "--params", str(params), "--set", "max_images=2",
                          "--path", f"data_dir={data}", "--path", f"out_dir={tmp_path / 'b'}"]) == 0
    assert (tmp_path / "b" / "enhancement.json").is_file()


def test_stage_cli_names_a_path_the_stage_does_not_take(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        pipeline.main(["evaluate", "--path", "checkpoints_root=artifacts"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "stage evaluate takes no --path checkpoints_root; it takes: data_dir, metrics_dir" in err


def test_stage_cli_names_the_paths_a_stage_needs(tmp_path, capsys):
    # generate's run() has no default for figures_dir: the CLI names it instead of a TypeError
    with pytest.raises(SystemExit) as info:
        pipeline.main(["generate", "--path", f"out_dir={tmp_path / 'data'}"])
    assert info.value.code == 2
    assert "stage generate needs --path figures_dir=VALUE" in capsys.readouterr().err
    assert not (tmp_path / "data").exists()


def test_stage_cli_gives_score_its_variant_and_seed_and_a_training_stage_its_engine_seed(tmp_path, monkeypatch):
    # score names the scored run by run() arguments (dvc.yaml's -p method / -p seed), a training
    # stage takes --seed as engine.seed: the same two flags serve both
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(profiles.render("smoke")))
    calls = []
    monkeypatch.setattr(pipeline, "run_stage", lambda stage, cfg, **paths: calls.append((stage, cfg, paths)) or {})
    common = ["--params", str(params), "--path", "data_dir=d", "--path", "out_dir=o"]
    assert pipeline.main(["score", "--variant", "rnw", "--seed", "7", "--path", "checkpoint=c", *common]) == 0
    assert calls[-1][2] == {"data_dir": "d", "out_dir": "o", "checkpoint": "c", "params_path": str(params),
                            "method": "rnw", "seed": 7}
    assert pipeline.main(["score", "--variant", "rnw", "--seed", "7", "--path", "method=steps", "--path", "seed=3",
                          "--path", "checkpoint=c", *common]) == 0
    assert (calls[-1][2]["method"], calls[-1][2]["seed"]) == ("steps", "3")  # an explicit --path wins
    assert pipeline.main(["train_night", "--variant", "rnw", "--seed", "7", *common]) == 0
    stage, cfg, paths = calls[-1]
    assert cfg.method == "rnw" and cfg.engine.seed == 7 and "seed" not in paths and "method" not in paths


def test_refused_checkpoint_is_one_line(tmp_path):
    import torch

    from stages.training import CheckpointError, load_checkpoint

    hostile = tmp_path / "hostile.pt"
    torch.save({"format": "x", "payload": ConfigError("a pickled object")}, hostile)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(hostile)
    message = str(info.value)
    assert message == (f"{hostile}: refused for safety: it holds the pickled Python object stages.config.ConfigError, "
                       "beyond tensors and plain data, which could run code when loaded")
    assert "weights_only=False" not in message and "\n" not in message
