"""bench/bench_prepare.py (the figures of docs/datasets.md's size and time table) runs for each
dataset and prints the lines the page quotes (nuScenes with 2 key frames a scene instead of 8);
the figures themselves are never asserted."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))

import bench_prepare  # noqa: E402


def test_carla_epe(capsys):
    assert bench_prepare.main(["--dataset", "carla_epe", "--frames", "8"]) == 0
    out = capsys.readouterr().out
    assert "CPU s per 1,000 frames" in out and "prepared output per 1,000 frames: rgb" in out and "host: " in out


@pytest.mark.slow
def test_robotcar(capsys):
    assert bench_prepare.main(["--frames", "8"]) == 0
    out = capsys.readouterr().out
    assert "a frame's image" in out and "a frame's GT" in out and "LiDAR 40 MB" in out


def test_nuscenes_with_fewer_key_frames(capsys):
    pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit not installed: run `make nuscenes`")
    assert bench_prepare.main(["--dataset", "nuscenes", "--samples", "2"]) == 0
    assert "prepare_nuscenes: 25 frames" in capsys.readouterr().out
