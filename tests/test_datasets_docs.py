"""Every command of docs/datasets.md's command blocks, run as written on fixtures in each
dataset's own format. The overrides: the dataset paths point at the fixtures, params.yaml and the
notebook output at temporary files, and the rendered profile is limited to the fixture's frames
(the `max_*` / `splits_dir` quick-look parameters the page names). `make nuscenes` is run by
`make test`, `make repro`'s driver by tests/test_dvc_pipeline.py; every other command runs here."""
from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from stages.datasets import splits
from stages.datasets.schema import DatasetReader

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "datasets.md"
NOT_RUN_HERE = {"make nuscenes", "make repro"}


def blocks() -> dict[str, list[str]]:
    """The bash blocks of the Commands section, by the dataset their prepare command names."""
    text = DOC.read_text().split("## Commands", 1)[1].split("\n## ", 1)[0]
    out = {}
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        commands = [c.strip() for c in block.replace("\\\n", " ").splitlines() if c.strip()]
        dataset = next(re.search(r"notebooks/prepare_(\w+)\.ipynb", c).group(1) for c in commands if "bin/run-notebook" in c)
        out[dataset] = commands
    return out


def test_the_page_has_one_block_per_dataset_and_nothing_untested():
    found = blocks()
    assert sorted(found) == ["carla_epe", "nuscenes", "robotcar"]
    for dataset, commands in found.items():
        kinds = [c for c in commands if c not in NOT_RUN_HERE]
        assert kinds[0] == f".venv/bin/python -m stages.tooling.profiles paper_{dataset}"
        assert kinds[1].startswith(f"bin/run-notebook notebooks/prepare_{dataset}.ipynb") and len(kinds) == 2
        assert commands[-1] == "make repro"


def robotcar_fixture(src: Path) -> dict:
    import fixtures_robotcar_raw as fxr

    fxr.make_models(src / "robotcar-dataset-sdk" / "models")
    fxr.make_extrinsics(src / "robotcar-dataset-sdk" / "extrinsics")
    for session in splits.ROBOTCAR_SESSIONS:
        chunks = splits.read_chunks(splits.split_file("robotcar", session, "train_split.txt"))
        test = splits.read_list(splits.split_file("robotcar", session, "test_split.txt"))[:2]
        fxr.make_session(src, session, [t for c in chunks[:2] for t in c[:3]] + test, span_s=1.2, beams=61,
                         yaw_rate=0.0)
    return {"prepare_robotcar": {"max_chunks": 2, "max_frames_per_chunk": 3, "max_test_images": 2}}


def nuscenes_fixture(src: Path) -> dict:
    pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit not installed: run `make nuscenes`")
    from fixtures_native import make_nuscenes, release_scenes

    scenes = release_scenes()
    make_nuscenes(src, scenes)
    lists = src / "lists" / "nuscenes"
    lists.mkdir(parents=True)
    for name, items in (("day_train_split", [scenes[0].token]), ("night_train_split", [scenes[1].name, scenes[2].name]),
                        ("night_train_split_token", [scenes[1].token, scenes[2].token]),
                        ("day_test_split", [f"{scenes[3].log}__CAM_FRONT__{scenes[3].t0}"]),
                        ("night_test_split", [f"{scenes[4].log}__CAM_FRONT__{scenes[4].t0}"])):
        (lists / f"{name}.txt").write_text("\n".join(items) + "\n")
    return {"prepare_nuscenes": {"version": "v1.0-mini", "splits_dir": str(src / "lists"), "night_val_count": 1,
                                 "allow_missing": True}}


def carla_fixture(src: Path) -> dict:
    from fixtures_native import make_carla_epe

    make_carla_epe(src, {"seq_a": 5, "seq_b": 5, "seq_c": 5, "seq_d": 5})
    return {"prepare_carla_epe": {"test_sequences": ["seq_a"], "val_sequences": ["seq_b"]}}


FIXTURES = {"robotcar": robotcar_fixture, "nuscenes": nuscenes_fixture, "carla_epe": carla_fixture}


@pytest.mark.parametrize("dataset", ["robotcar", "nuscenes", "carla_epe"])
def test_block_runs_on_fixtures(dataset, tmp_path):
    src = tmp_path / "download"
    limits = FIXTURES[dataset](src)
    params = tmp_path / "params.yaml"
    out = tmp_path / dataset
    for command in blocks()[dataset]:
        if command in NOT_RUN_HERE:
            continue
        argv = shlex.split(command)
        if argv[:3] == [".venv/bin/python", "-m", "stages.tooling.profiles"]:
            argv = [sys.executable, *argv[1:], "--out", str(params)]
            subprocess.run(argv, cwd=ROOT, check=True, capture_output=True)
            rendered = yaml.safe_load(params.read_text())
            for section, values in limits.items():
                rendered[section].update(values)
            params.write_text(yaml.safe_dump(rendered, sort_keys=False))
            continue
        swap = {"params.yaml": str(params), f"/datasets/{dataset}": str(src), f"data/{dataset}": str(out),
                f"artifacts/notebooks/prepare_{dataset}.ipynb": str(tmp_path / "run.ipynb")}
        argv = [swap.get(a, a) for a in argv]
        done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr[-3000:]
    ds = DatasetReader(out)
    assert ds.split("night_test")
    if dataset == "robotcar":
        assert ds.split("md4all_night_test") == ds.split("night_test")
        assert "source raw" in ds.info.notes and ds.info.depth_cap_m == 60.0
    if dataset == "nuscenes":
        assert ds.split("md4all_night_val")
