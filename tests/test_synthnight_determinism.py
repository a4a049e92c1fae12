"""SynthNight renders the same bytes whatever SIMD the CPU offers: the render processes pin
numpy, libm, OpenBLAS, torch and OpenCV to their x86-64 baseline, and generate checks a
manifest of hashes (stages/datasets/synthnight/determinism.py)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import pytest

from stages.dag.generate import run as generate, smoke_config
from stages.datasets.synthnight import determinism as det

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(day_train_sequences=1, night_train_sequences=1, night_val_sequences=1, night_test_sequences=1,
            day_test_sequences=1, train_frames=3, eval_frames=2, height=32, width=64)
RENDER = """
import json, sys
from stages.dag.generate import run, smoke_config
from stages.datasets.synthnight.determinism import file_hashes
run(smoke_config(**json.loads(sys.argv[1])), sys.argv[2] + "/data", sys.argv[2] + "/fig")
print(json.dumps(file_hashes(sys.argv[2] + "/data")))
"""


def render_in_subprocess(out: Path, env: dict[str, str]) -> dict[str, str]:
    done = subprocess.run([sys.executable, "-c", RENDER, json.dumps(TINY), str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_the_parents_simd_dispatch_does_not_reach_the_rendered_bytes(tmp_path):
    base = {k: v for k, v in os.environ.items() if k not in det.baseline_environment()}
    base["PYTHONPATH"] = str(ROOT)
    default = render_in_subprocess(tmp_path / "default", base)
    # the parent process limited to numpy's baseline and OpenCV without its dispatched paths
    limited = render_in_subprocess(tmp_path / "limited", {
        **base, "NPY_DISABLE_CPU_FEATURES": " ".join(det.numpy_dispatch_targets()),
        "OPENCV_CPU_DISABLE": "SSE4_1,SSE4_2,POPCNT,AVX,FP16,AVX2,FMA3,AVX_512F,AVX512_SKX",
        "OPENBLAS_CORETYPE": "Prescott"})
    assert len(default) > 20 and default == limited


def test_render_processes_run_the_baseline_code():
    with det.baseline_spawn_environment(), ProcessPoolExecutor(
            1, mp_context=get_context("spawn"), initializer=det.pin_render_process) as pool:
        state = pool.submit(det.dispatch_state).result()
    assert state == {"numpy": [], "opencv_optimized": False}
    assert "NPY_DISABLE_CPU_FEATURES" not in os.environ or os.environ["NPY_DISABLE_CPU_FEATURES"] != \
        det.baseline_environment()["NPY_DISABLE_CPU_FEATURES"]  # restored after the spawn


def test_generate_checks_the_manifest_of_its_params(tmp_path, capsys):
    import dataclasses

    cfg = smoke_config(**TINY)
    data = tmp_path / "data"
    generate(cfg, data, tmp_path / "fig")
    manifest = tmp_path / "manifest.json"
    det.write_manifest(data, dataclasses.asdict(cfg), manifest)
    assert det.check_manifest(data, dataclasses.asdict(cfg), manifest).startswith("generate: all ")
    # workers and the figures' params do not change the bytes: still checked
    assert "match" in det.check_manifest(data, {**dataclasses.asdict(cfg), "workers": 3}, manifest)
    note = det.check_manifest(data, {**dataclasses.asdict(cfg), "seed": 1}, manifest)
    assert "['seed']" in note and "not checked" in note
    frame = next(data.glob("sequences/night_test_000/rgb/*.png"))
    frame.write_bytes(frame.read_bytes() + b"\0")
    with pytest.raises(det.RenderMismatch, match=rf"{frame.name} has sha256 .*\(1 of \d+ files differ"):
        det.check_manifest(data, dataclasses.asdict(cfg), manifest)
    assert "no manifest" in det.check_manifest(data, dataclasses.asdict(cfg), tmp_path / "none.json")


def test_the_committed_manifest_is_for_the_default_profile():
    from stages.tooling import profiles

    manifest = json.loads(det.MANIFEST.read_text())
    assert manifest["generate"] == det.byte_params(profiles.render("default")["generate"])
    assert any(k.endswith(".png") for k in manifest["files"]) and "dataset.json" in manifest["files"]
