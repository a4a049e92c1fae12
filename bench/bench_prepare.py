"""Time and disk space of the prepare stages on full-size fixtures in each dataset's own format.

``--dataset robotcar`` (default): ``prepare_robotcar`` with ``source: raw``.

Builds two recordings in the download's formats (tests/fixtures_robotcar_raw.py): 1280x960 gbrg
Bayer PNGs at 16 Hz, the SDK's LUT of the real shape (float64 [2, 1280*960]), front-LiDAR scans
of 541 returns at 50 Hz and INS / VO poses at 50 Hz around every frame; lists half the frames of
each recording as one training chunk (images only) and half as test frames (image + GT from the
default window, -4 / +4 s: 400 scans a frame), runs the stage, and prints:

* seconds per 1,000 frames for the whole stage (CPU time, and wall time on the host's load),
  and the CPU time of its two parts measured apart (a frame's image: read, demosaic, undistort,
  crop, resize; a frame's GT: accumulate, project, resample);
* bytes per 1,000 frames of the raw input (by kind, at the recording's rates: 50 Hz scans and
  INS rows, 16 Hz frames and VO rows) and of the prepared output;
* the host: CPU model, cores, and a float32 matmul figure (GFLOP/s) to scale the times by.

The PNG sizes are those of the synthetic scene (smooth gradients compress far better than real
footage): the LiDAR, pose and output-depth sizes carry over, the image sizes do not.

``--dataset nuscenes``: ``prepare_nuscenes`` on a release-shaped fixture (tests/fixtures_native.py:
the five scenes of the release lists, 8 key frames and 5 sweeps between each, 1600x900 JPEGs,
LIDAR_TOP sweeps of 34,720 points); ``--dataset carla_epe``: ``prepare_carla_epe`` on sequences
of 1920x1080 PNGs with float metres depth (a size of ours: the download's is not known here).
Both print CPU and wall seconds and output bytes per 1,000 frames.

    .venv/bin/python bench/bench_prepare.py --frames 40
    .venv/bin/python bench/bench_prepare.py --dataset nuscenes
    .venv/bin/python bench/bench_prepare.py --dataset carla_epe --frames 40
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import fixtures_robotcar_raw as fxr  # noqa: E402
from fixtures_native import write_robotcar_lists  # noqa: E402
from stages.config import build  # noqa: E402
from stages.dag.prepare_robotcar import PrepareRobotCarConfig, open_source, output_depth, output_image, run  # noqa: E402
from stages.datasets import splits  # noqa: E402

FRAME_STEP_US = 62_500  # 16 Hz


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def matmul_gflops(n: int = 1024, repeats: int = 5) -> float:
    a = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)
    b = np.random.default_rng(1).standard_normal((n, n), dtype=np.float32)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def folder_bytes(path: Path, pattern: str = "**/*") -> int:
    return sum(p.stat().st_size for p in path.glob(pattern) if p.is_file())


def host_lines() -> None:
    print(f"host: {cpu_model()}, {os.cpu_count()} logical cores, numpy {np.__version__}, "
          f"float32 1024^3 matmul {matmul_gflops():.1f} GFLOP/s")
    print(f"date: {time.strftime('%Y-%m-%d', time.gmtime())}")


def timed(fn, *args):
    """(result, wall seconds, CPU seconds of this process) of ``fn(*args)``."""
    t, cpu = time.perf_counter(), time.process_time()
    result = fn(*args)
    return result, time.perf_counter() - t, time.process_time() - cpu


def output_lines(name: str, out: Path, summary: dict, wall: float, cpu: float) -> None:
    frames = summary["frames"]
    print(f"{name}: {frames} frames, splits {summary['splits']}")
    print(f"stage: {wall:.1f} s wall, {cpu:.1f} s CPU = {cpu / frames * 1e3:.0f} CPU s per 1,000 frames "
          f"(wall {wall / frames * 1e3:.0f} s on this host's load)")
    layers = {layer: folder_bytes(out, f"sequences/*/{layer}/*") for layer in ("rgb", "lidar", "depth")}
    print("prepared output per 1,000 frames: " + ", ".join(
        f"{layer} {b / frames * 1e3 / 1e6:.0f} MB" for layer, b in layers.items() if b))


def bench_nuscenes(work: Path, samples: int = 8) -> None:
    from dataclasses import replace as dc_replace

    from fixtures_native import make_nuscenes, release_scenes
    from stages.dag import prepare_nuscenes as pn

    src, out = work / "src", work / "out"
    scenes = [dc_replace(spec, n_samples=samples, sweeps=5) for spec in release_scenes()]
    points = np.random.default_rng(0).uniform([-40, -40, -2], [40, 40, 4], (34_720, 3))
    _, build_s, _ = timed(make_nuscenes, src, scenes, "v1.0-mini", points)
    day_test = f"{scenes[3].log}__CAM_FRONT__{scenes[3].t0}"
    night_test = f"{scenes[4].log}__CAM_FRONT__{scenes[4].t0}"
    lists = src / "lists" / "nuscenes"
    lists.mkdir(parents=True)
    for name, items in (("day_train_split", [scenes[0].token]), ("night_train_split", [scenes[1].name, scenes[2].name]),
                        ("night_train_split_token", [scenes[1].token, scenes[2].token]),
                        ("day_test_split", [day_test]), ("night_test_split", [night_test])):
        (lists / f"{name}.txt").write_text("\n".join(items) + "\n")
    cfg = build(pn.PrepareNuScenesConfig, {"version": "v1.0-mini", "splits_dir": str(src / "lists"),
                                           "night_val_count": 1}, "prepare_nuscenes")
    summary, wall, cpu = timed(pn.run, cfg, str(src), str(out))
    host_lines()
    print(f"fixtures: 5 scenes x ({samples} key frames + 5 sweeps between each), 1600x900 JPEGs, 34,720-point sweeps; "
          f"built in {build_s:.1f} s")
    jpg = folder_bytes(src, "s*/CAM_FRONT/*.jpg") / len(list(src.glob("s*/CAM_FRONT/*.jpg")))
    pcd = folder_bytes(src, "s*/LIDAR_TOP/*.pcd.bin") / len(list(src.glob("s*/LIDAR_TOP/*.pcd.bin")))
    print(f"raw input per 1,000 frames: CAM_FRONT JPEGs {jpg * 1e3 / 1e6:.0f} MB (synthetic scene), "
          f"LIDAR_TOP {pcd * 1e3 / 1e6:.0f} MB at one sweep per frame")
    output_lines("prepare_nuscenes", out, summary, wall, cpu)


def bench_carla_epe(work: Path, frames: int) -> None:
    from fixtures_native import make_carla_epe
    from stages.dag import prepare_carla_epe as pc

    src, out = work / "src", work / "out"
    per = max(frames // 4, 2)
    _, build_s, _ = timed(make_carla_epe, src, {f"seq_{k}": per for k in range(4)}, (1920, 1080))
    cfg = build(pc.PrepareCarlaEpeConfig, {"test_sequences": ["seq_0"], "val_sequences": ["seq_1"]},
                "prepare_carla_epe")
    summary, wall, cpu = timed(pc.run, cfg, str(src), str(out))
    host_lines()
    print(f"fixtures: 4 sequences x {per} frames, 1920x1080 PNGs, float32 metres depth; built in {build_s:.1f} s")
    n = len(list(src.glob("*/rgb/*.png")))
    print(f"raw input per 1,000 frames: PNGs {folder_bytes(src, '*/rgb/*.png') / n * 1e3 / 1e6:.0f} MB "
          f"(synthetic scene), depth {folder_bytes(src, '*/depth/*') / n * 1e3 / 1e6:.0f} MB")
    output_lines("prepare_carla_epe", out, summary, wall, cpu)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", choices=("robotcar", "nuscenes", "carla_epe"), default="robotcar")
    parser.add_argument("--frames", type=int, default=40, help="frames in all (robotcar: half per recording, half of "
                                                               "those test; carla_epe: over 4 sequences)")
    parser.add_argument("--samples", type=int, default=8, help="nuscenes: key frames per scene (at least 2)")
    parser.add_argument("--keep", default="", help="keep the fixtures and output in this folder")
    args = parser.parse_args(argv)
    if args.frames < 8:
        parser.error("--frames: at least 8 (each recording needs 2 training and 2 test frames)")
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_prepare_"))
    work.mkdir(parents=True, exist_ok=True)
    if args.dataset != "robotcar":
        if args.samples < 2:
            parser.error("--samples: at least 2 (a test image and a frame after it)")
        (bench_nuscenes(work, args.samples) if args.dataset == "nuscenes" else bench_carla_epe(work, args.frames))
        if not args.keep:
            shutil.rmtree(work)
        return 0
    src, out = work / "src", work / "out"
    per_session = args.frames // 2
    t_build = time.perf_counter()
    fxr.make_models(src / "sdk" / "models")
    fxr.make_extrinsics(src / "sdk" / "extrinsics")
    for k, session in enumerate(splits.ROBOTCAR_SESSIONS):
        t0 = fxr.T_START + k * 10**9
        stamps = [str(t0 + i * FRAME_STEP_US) for i in range(per_session)]
        n_train = per_session // 2
        write_robotcar_lists(src / "lists", session, [stamps[:n_train]], stamps[n_train:])
        fxr.make_session(src, session, stamps, span_s=4.0, scan_hz=50.0, pose_hz=50.0, beams=541, yaw_rate=0.0)
    build_s = time.perf_counter() - t_build
    cfg = build(PrepareRobotCarConfig, {
        "source": "raw", "sdk_models_dir": "sdk/models", "sdk_extrinsics_dir": "sdk/extrinsics",
        "splits_dir": str(src / "lists"), "night_val_count": 0}, "prepare_robotcar")
    if out.exists():
        shutil.rmtree(out)
    summary, stage_s, stage_cpu = timed(run, cfg, str(src), str(out))
    frames = summary["frames"]
    n_test = summary["splits"]["day_test"] + summary["splits"]["night_test"]

    # the two parts apart, on the first recording's test frames
    source = open_source(cfg, src)
    session = splits.ROBOTCAR_SESSIONS[0]
    tests = splits.read_list(src / "lists" / "robotcar" / session / "test_split.txt")
    t = time.process_time()
    for ts in tests:
        output_image(cfg, source.image(session, ts))
    image_s = (time.process_time() - t) / len(tests)
    t = time.process_time()
    for ts in tests:
        output_depth(cfg, source.gt(session, ts))
    gt_s = (time.process_time() - t) / len(tests)

    kilo = 1000.0
    # raw input at the recording's rates (50 Hz scans and INS rows, 16 Hz frames and VO rows):
    # the fixture holds only the windows around its frames, so its totals are not per frame
    scans = sorted(src.glob("*/lms_front/*.bin"))
    scan_bytes = folder_bytes(src, "*/lms_front/*.bin") / len(scans)
    ins_rows = sum(len(p.read_text().splitlines()) - 1 for p in src.glob("*/gps/ins.csv"))
    ins_row_bytes = folder_bytes(src, "*/gps/ins.csv") / ins_rows
    vo_rows = sum(len(p.read_text().splitlines()) - 1 for p in src.glob("*/vo/vo.csv"))
    vo_row_bytes = folder_bytes(src, "*/vo/vo.csv") / vo_rows
    per_frame = 50.0 / 16.0
    raw_images = folder_bytes(src, "*/stereo/left/*.png") / frames
    out_rgb = folder_bytes(out, "sequences/*/rgb/*") / frames
    out_lidar = folder_bytes(out, "sequences/*/lidar/*") / max(n_test, 1)
    host_lines()
    print(f"fixtures: {frames} frames ({n_test} with GT), 1280x960 Bayer, 541-return scans at 50 Hz, "
          f"GT window -{cfg.gt_window_before_s:g}/+{cfg.gt_window_after_s:g} s; built in {build_s:.1f} s")
    print(f"stage: {stage_s:.1f} s wall, {stage_cpu:.1f} s CPU = {stage_cpu / frames * kilo:.0f} CPU s per 1,000 "
          f"frames at this mix ({n_test / frames:.0%} with GT; wall {stage_s / frames * kilo:.0f} s on this host's load)")
    print(f"  CPU s per 1,000 frames: a frame's image {image_s * kilo:.0f}, a frame's GT {gt_s * kilo:.0f}; "
          f"a test set (all with GT) {(image_s + gt_s) * kilo:.0f}, training frames (images only) {image_s * kilo:.0f}")
    print(f"raw input per 1,000 frames: Bayer PNGs {raw_images * kilo / 1e6:.0f} MB (synthetic scene), "
          f"LiDAR {scan_bytes * per_frame * kilo / 1e6:.0f} MB ({scan_bytes / 1e3:.1f} kB a scan, "
          f"{per_frame * kilo:.0f} scans), INS {ins_row_bytes * per_frame * kilo / 1e6:.1f} MB, "
          f"VO {vo_row_bytes * kilo / 1e6:.2f} MB")
    print(f"prepared output per 1,000 frames: images {out_rgb * kilo / 1e6:.0f} MB (synthetic scene), "
          f"GT {out_lidar * kilo / 1e6:.0f} MB (frames with GT only)")
    if not args.keep:
        shutil.rmtree(work)
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))
