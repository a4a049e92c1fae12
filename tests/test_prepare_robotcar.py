"""prepare_robotcar on a tiny native RobotCar fixture (the SDK's exported images and GT)."""
from __future__ import annotations

import numpy as np
import pytest

from fixtures_native import make_robotcar, write_robotcar_lists
from stages.config import ConfigError, build
from stages.datasets import robotcar as rc
from stages.datasets import splits
from stages.datasets.schema import DatasetReader
from stages.dag.prepare_robotcar import PrepareRobotCarConfig, run

DAY, NIGHT = splits.ROBOTCAR_SESSIONS
LIMITS = {"max_chunks": 2, "max_frames_per_chunk": 4, "max_test_images": 3, "night_val_count": 1}


def cfg(**kw) -> PrepareRobotCarConfig:
    return build(PrepareRobotCarConfig, {**LIMITS, **kw}, "prepare_robotcar")


def listed(session: str, frames: int = 4, tests: int = 3) -> tuple[list[str], list[str]]:
    """Timestamps the limits select from the packaged release lists: (train, test)."""
    chunks = splits.read_chunks(splits.split_file("robotcar", session, "train_split.txt"))
    train = [ts for chunk in chunks[:2] for ts in chunk[:frames]]
    test = splits.read_list(splits.split_file("robotcar", session, "test_split.txt"))[:tests]
    return train, test


def make(root, gt_format="npy", val_gt=False, frames=4, tests=3, **kw):
    for session in (DAY, NIGHT):
        train, test = listed(session, frames, tests)
        gt = list(test) + (train[frames:] if session == NIGHT and val_gt else [])
        make_robotcar(root, session, train + test, gt=gt, gt_format=gt_format, **kw)
    return root


SMALL = {"max_frames_per_chunk": 3, "max_test_images": 1}


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    return make(tmp_path_factory.mktemp("rc_src"))


@pytest.fixture(scope="module")
def prepared(native, tmp_path_factory):
    out = tmp_path_factory.mktemp("rc_out") / "robotcar"
    summary = run(cfg(), str(native), str(out))
    return DatasetReader(out), summary


def test_sizes_cap_and_intrinsics(prepared):
    ds, summary = prepared
    assert (ds.info.width, ds.info.height, ds.info.depth_cap_m) == (576, 320, 60.0)
    # centre crop 1152x640 at (64, 160), then 0.5x with pixel centres kept
    fx = 983.044006 * 0.5
    cx = (643.646973 - 64 + 0.5) * 0.5 - 0.5
    cy = (493.378998 - 160 + 0.5) * 0.5 - 0.5
    np.testing.assert_allclose([fx, cx, cy], [491.522003, 289.5734865, 166.439499], atol=1e-7)
    for seq in ds.sequences():
        np.testing.assert_allclose(ds.meta(seq).K_array, [[fx, 0, cx], [0, fx, cy], [0, 0, 1]], atol=1e-9)
        for frame in ds.meta(seq).frames:
            assert ds.rgb(seq, frame).shape == (320, 576, 3)
    assert summary["frames"] == 22


def test_red_stays_red_and_blue_stays_blue(prepared):
    """The fixture's pure-red block is centred on native (640, 480), the blue one on (200, 200):
    after the crop at (64, 160) and the 0.5x resize they sit at (288, 160) and (68, 20)."""
    ds, _ = prepared
    seq, frame = ds.split("night_test")[0]
    rgb = ds.rgb(seq, frame)
    assert tuple(rgb[160, 288]) == (255, 0, 0)
    assert tuple(rgb[20, 68]) == (0, 0, 255)


def test_gt_cropped_and_resampled(prepared):
    """Fixture GT: every 4th native row and column, depth 5 + u / 100. A stored pixel (r, c)
    covers native columns 2c + 64, 2c + 65 and rows 2r + 160, 2r + 161, so it holds a return
    exactly when r and c are even, with depth 5 + (2c + 64) / 100."""
    ds, _ = prepared
    for split in ("day_test", "night_test"):
        for seq, frame in ds.split(split):
            lidar = ds.lidar(seq, frame)
            assert lidar[0, 0] == pytest.approx(5.64)
            assert lidar[2, 10] == pytest.approx(5.84)
            assert lidar[0, 1] == 0 and lidar[1, 0] == 0
            assert np.count_nonzero(lidar) == 160 * 288


def test_splits_and_sequences(prepared):
    ds, summary = prepared
    day_train, day_test = listed(DAY)
    night_train, night_test = listed(NIGHT)
    assert ds.meta(f"{DAY}_00").frames == tuple(day_train[:4])
    assert ds.split("day_train") == [(f"{DAY}_00", t) for t in day_train[1:3]] + [(f"{DAY}_01", t) for t in day_train[5:7]]
    # two night chunks, one held out (pick_evenly(2 chunks, 1) -> index 1)
    assert summary["night_val_chunks"] == [1]
    assert ds.split("night_train") == [(f"{NIGHT}_00", t) for t in night_train[1:3]]
    assert ds.split("night_val") == [(f"{NIGHT}_01", night_train[4])]  # every 5th frame of 4
    assert not ds.has(f"{NIGHT}_01", "lidar") and summary["night_val_has_gt"] is False
    # day test: 1418134537822910, ...885400 then a 14.6 s gap -> two sequences
    assert [s for s, _ in ds.split("day_test")] == [f"{DAY}_test_00", f"{DAY}_test_00", f"{DAY}_test_01"]
    assert [f for _, f in ds.split("night_test")] == night_test
    assert ds.meta(f"{NIGHT}_00").condition == "night" and ds.meta(f"{DAY}_00").condition == "day"


def test_val_gt_and_release_depth_names(tmp_path):
    src = make(tmp_path / "src", gt_format="npy_release", val_gt=True, frames=3, tests=1)
    summary = run(cfg(**SMALL), str(src), str(tmp_path / "out"))
    ds = DatasetReader(tmp_path / "out")
    assert summary["night_val_has_gt"] is True and ds.has(f"{NIGHT}_01", "lidar")
    seq, frame = ds.split("night_val")[0]
    assert ds.lidar(seq, frame)[0, 0] == pytest.approx(5.64)


def test_png16_depth(tmp_path):
    src = make(tmp_path / "src", gt_format="png16", frames=3, tests=1)
    run(cfg(depth_format="png16", **SMALL), str(src), str(tmp_path / "out"))
    ds = DatasetReader(tmp_path / "out")
    seq, frame = ds.split("day_test")[0]
    assert ds.lidar(seq, frame)[2, 10] == pytest.approx(5.84, abs=1 / 512)


def test_resample_sparse_depth_keeps_nearest():
    depth = np.zeros((4, 4), np.float32)
    depth[0, 0], depth[1, 1], depth[3, 2] = 7.0, 3.0, 9.0
    out = rc.resample_sparse_depth(depth, 2, 2)
    np.testing.assert_array_equal(out, [[3.0, 0.0], [0.0, 9.0]])


def test_intrinsics_file(native, tmp_path):
    (native / "stereo_narrow_left.txt").write_text("1000 1000 640 480\n0 0 0 0\n")
    summary = run(cfg(intrinsics_file="stereo_narrow_left.txt", **SMALL), str(native), str(tmp_path / "out"))
    np.testing.assert_allclose(np.array(summary["K"])[0], [500.0, 0.0, (640 - 64 + 0.5) * 0.5 - 0.5])


# ----------------------------------------------------------------------------- errors

def test_millimetre_gt_is_rejected(tmp_path):
    src = make(tmp_path / "src", gt_scale=1000.0, frames=3, tests=1)
    with pytest.raises(rc.RobotCarError, match=r"depth/1418134537822910.npy: max depth 17760 > 1000: probably millimetres"):
        run(cfg(**SMALL), str(src), str(tmp_path / "out"))


def test_bayer_images_are_rejected(tmp_path):
    src = make(tmp_path / "src", bayer=True, frames=3, tests=1)
    with pytest.raises(rc.RobotCarError, match=r"left/\d+\.png: single-channel image: this looks like a raw Bayer frame"):
        run(cfg(**SMALL), str(src), str(tmp_path / "out"))


def test_wrong_image_size(tmp_path):
    src = make(tmp_path / "src", size=(640, 480), frames=3, tests=1)
    with pytest.raises(rc.RobotCarError, match=r"left/\d+\.png: image is 640x480, expected 1280x960"):
        run(cfg(**SMALL), str(src), str(tmp_path / "out"))


def test_missing_test_gt_and_images(tmp_path):
    lists = write_robotcar_lists(tmp_path / "lists", DAY, [["100", "200", "300"]], ["1000", "1062"])
    write_robotcar_lists(lists, NIGHT, [["100", "200", "300"], ["400", "500", "600"]], ["2000"])
    make_robotcar(tmp_path / "src", DAY, ["100", "200", "300", "1000", "1062"], gt=["1000"])
    make_robotcar(tmp_path / "src", NIGHT, ["100", "200", "300", "400", "500", "2000"], gt=["2000"])
    c = build(PrepareRobotCarConfig, {"splits_dir": str(lists), "night_val_count": 1}, "prepare_robotcar")
    with pytest.raises(rc.RobotCarError, match=r"missing GT for test frame 1062: none of .*2014-12-09-13-21-02/depth/1062.npy"):
        run(c, str(tmp_path / "src"), str(tmp_path / "out"))
    make_robotcar(tmp_path / "src", DAY, [], gt=["1062"])
    with pytest.raises(rc.RobotCarError, match=r"missing image: .*2014-12-16-18-44-24/stereo/left/600.png"):
        run(c, str(tmp_path / "src"), str(tmp_path / "out"))
    summary = run(build(PrepareRobotCarConfig, {"splits_dir": str(lists), "night_val_count": 1, "allow_missing": True},
                        "prepare_robotcar"), str(tmp_path / "src"), str(tmp_path / "out"))
    assert summary["skipped"] == [f"{NIGHT}_01 600: image missing"]
    assert summary["splits"]["day_test"] == 2


def test_config_errors():
    with pytest.raises(ConfigError, match=r"prepare_robotcar.crop_width/crop_height: 1300x640 exceeds the native 1280x960"):
        cfg(crop_width=1300)
    with pytest.raises(ConfigError, match=r"prepare_robotcar.height: 330 must be a multiple of 32"):
        cfg(height=330)
    with pytest.raises(ConfigError, match=r"prepare_robotcar.depth_format: 'mm' is not one of"):
        cfg(depth_format="mm")


# ----------------------------------------------------------------------------- split lists

def test_read_chunks_format(tmp_path):
    path = tmp_path / "train_split.txt"
    path.write_text("# header\n1 1\n2 1\n------------\n# 3 1\n4 2\n\n5 2\n------\n------\n6 3\n")
    assert splits.read_chunks(path) == [["1", "2"], ["4", "5"], ["6"]]
    path.write_text("1 1\n------\n1 2\n")
    with pytest.raises(splits.SplitError, match=r"train_split.txt:3: timestamp 1 listed twice"):
        splits.read_chunks(path)


def test_packaged_lists():
    day = splits.read_chunks(splits.split_file("robotcar", DAY, "train_split.txt"))
    night = splits.read_chunks(splits.split_file("robotcar", NIGHT, "train_split.txt"))
    # 21 and 17 separator lines in the release files
    assert (len(day), len(night)) == (22, 18)
    assert sum(map(len, day)) == 21302 and sum(map(len, night)) == 19636
    assert len(splits.read_list(splits.split_file("robotcar", NIGHT, "test_split.txt"))) == 411
    assert len(splits.read_list(splits.split_file("nuscenes", "night_test_split.txt"))) == 500
    assert splits.pick_evenly(list(range(10)), 3) == [1, 5, 8]


def test_splat_depth_pixel_centres_and_zbuffer():
    from stages.datasets.schema import splat_depth
    # integer coordinates are pixel centres: a point belongs to pixel floor(u + 0.5)
    u = np.array([0.49, 0.5, -0.5, -0.51, 2.0, 2.2, 1.0])
    v = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 0.8, 1.0])
    z = np.array([4.0, 2.0, 3.0, 1.0, 6.0, 5.0, -1.0])
    out = splat_depth(u, v, z, 2, 3)
    # pixel (0, 0): 4 m and 3 m land there, 3 m wins; u = -0.51 is outside; z = -1 is dropped
    np.testing.assert_array_equal(out, [[3.0, 2.0, 0.0], [0.0, 0.0, 5.0]])
    assert out.dtype == np.float32


# ----------------------------------------------------------------------------- source: raw

RAW = {"source": "raw", "sdk_models_dir": "sdk/models", "sdk_extrinsics_dir": "sdk/extrinsics",
       "gt_window_before_s": 1.0, "gt_window_after_s": 1.0}


def make_raw(root, frames=4, tests=3):
    """Raw recordings (Bayer frames, scans, INS and VO poses) for the frames the limits select,
    with the SDK's models and extrinsics under <root>/sdk."""
    import fixtures_robotcar_raw as fxr

    fxr.make_models(root / "sdk" / "models")
    fxr.make_extrinsics(root / "sdk" / "extrinsics")
    sessions = {}
    for session in (DAY, NIGHT):
        train, test = listed(session, frames, tests)
        sessions[session] = fxr.make_session(root, session, train + test, span_s=1.2, beams=61, yaw_rate=0.0)
    return root, sessions


@pytest.fixture(scope="module")
def raw_native(tmp_path_factory):
    return make_raw(tmp_path_factory.mktemp("rc_raw"))


@pytest.mark.parametrize("pose_source", ["ins", "vo"])
def test_raw_source_gt_and_images(raw_native, tmp_path, pose_source):
    """From the download: K from the model file, red and blue where they belong after
    demosaicing, undistortion, crop and resize; the GT of every test and val frame equal to the
    scene's (tests/fixtures_robotcar_raw.py expected_gt) cropped and resampled like the image."""
    import fixtures_robotcar_raw as fxr
    from stages.dag.prepare_robotcar import output_depth

    src, sessions = raw_native
    c = cfg(gt_pose_source=pose_source, **RAW)
    summary = run(c, str(src), str(tmp_path / "out"))
    ds = DatasetReader(tmp_path / "out")
    assert summary["source"] == "raw" and summary["night_val_has_gt"] is True
    np.testing.assert_allclose(np.array(summary["K"])[0], [983.044006 * 0.5, 0.0, (643.646973 - 64 + 0.5) * 0.5 - 0.5])
    seq, frame = ds.split("night_test")[0]
    rgb = ds.rgb(seq, frame)
    assert tuple(rgb[160, 288]) == (255, 0, 0) and tuple(rgb[20, 68]) == (0, 0, 255)
    checked = 0
    for split in ("day_test", "night_test", "night_val"):
        for seq, frame in ds.split(split):
            session = ds.meta(seq).extra["session"]
            expected = output_depth(c, fxr.expected_gt(sessions[session], int(frame), 1.0, 1.0))
            lidar = ds.lidar(seq, frame)
            assert np.count_nonzero(lidar) > 200
            np.testing.assert_array_equal(lidar > 0, expected > 0)
            np.testing.assert_allclose(lidar, expected, rtol=1e-6)
            checked += 1
    assert checked == 3 + 3 + 1
    # the md4all protocol's splits hold the same test frames
    assert ds.split("md4all_night_test") == ds.split("night_test")
    assert ds.split("md4all_day_test") == ds.split("day_test")


def test_raw_source_sdk_interpolation_changes_the_gt(raw_native, tmp_path):
    src, _ = raw_native
    run(cfg(gt_sdk_interpolation=True, **RAW, **SMALL), str(src), str(tmp_path / "sdk"))
    run(cfg(**RAW, **SMALL), str(src), str(tmp_path / "ours"))
    a, b = DatasetReader(tmp_path / "sdk"), DatasetReader(tmp_path / "ours")
    seq, frame = a.split("night_test")[0]
    assert not np.array_equal(a.lidar(seq, frame) > 0, b.lidar(seq, frame) > 0)
    assert "SDK's interpolation" in a.info.notes


def test_raw_source_errors(tmp_path):
    import shutil

    import fixtures_robotcar_raw as fxr

    src, sessions = make_raw(tmp_path / "src", frames=3, tests=1)
    night = sessions[NIGHT].dir
    out = str(tmp_path / "out")
    test_ts = listed(NIGHT, 3, 1)[1][0]
    # a colour image where a Bayer frame is expected
    image = night / "stereo" / "left" / f"{test_ts}.png"
    bayer = image.read_bytes()
    fxr.cv2.imwrite(str(image), fxr.scene_rgb())
    with pytest.raises(rc.RobotCarError, match=rf"left/{test_ts}\.png: a 3-channel image where a raw single-channel Bayer"):
        run(cfg(**RAW, **SMALL), str(src), out)
    image.write_bytes(bayer)
    # a truncated scan in a test frame's window
    scan = night / "lms_front" / f"{sessions[NIGHT].scans[sessions[NIGHT].scans > int(test_ts)][0]}.bin"
    data = scan.read_bytes()
    scan.write_bytes(data[:-8])
    with pytest.raises(rc.RobotCarError, match=rf"{scan.name}: \d+ bytes is not a multiple of 24"):
        run(cfg(**RAW, **SMALL), str(src), out)
    scan.write_bytes(data)
    # a test frame outside the pose range
    ins = night / "gps" / "ins.csv"
    rows = ins.read_text().splitlines()
    kept = [rows[0]] + [r for r in rows[1:] if abs(int(r.split(",")[0]) - int(test_ts)) > 2_000_000]
    ins.write_text("\n".join(kept) + "\n")
    with pytest.raises(rc.RobotCarError, match=rf"gps/ins\.csv: frame {test_ts} outside the pose range"):
        run(cfg(**RAW, **SMALL), str(src), out)
    # the scan folder missing
    shutil.rmtree(night / "lms_front")
    with pytest.raises(rc.RobotCarError, match=r"missing LiDAR scan folder: .*2014-12-16-18-44-24/lms_front"):
        run(cfg(**RAW, **SMALL), str(src), out)
    assert not (tmp_path / "out").exists()


def test_raw_config_errors():
    with pytest.raises(ConfigError, match=r"prepare_robotcar.sdk_models_dir: required with source: raw"):
        cfg(source="raw", sdk_extrinsics_dir="x")
    with pytest.raises(ConfigError, match=r"prepare_robotcar.gt_min_depth_m: 5.0 must be below gt_max_depth_m"):
        cfg(**{**RAW, "gt_min_depth_m": 5.0, "gt_max_depth_m": 5.0})
    with pytest.raises(ConfigError, match=r"prepare_robotcar.image_dir: 'mono_left' has no SDK camera model"):
        cfg(**{**RAW, "image_dir": "mono_left"})
    with pytest.raises(ConfigError, match=r"prepare_robotcar.gt_pose_source: 'rtk' is not one of"):
        cfg(**{**RAW, "gt_pose_source": "rtk"})
