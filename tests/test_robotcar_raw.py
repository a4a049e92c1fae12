"""RobotCar from its raw download formats (stages/datasets/robotcar_raw.py) on synthesised
recordings (tests/fixtures_robotcar_raw.py): SE(3), camera model, demosaicing, undistortion,
poses, and the GT checked pixel by pixel against the scene."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import fixtures_robotcar_raw as fx
from stages.datasets import robotcar_raw as raw
from stages.datasets.robotcar import RobotCarError

T0 = fx.T_START + 10_000_000


@pytest.fixture(scope="module")
def sdk(tmp_path_factory):
    root = tmp_path_factory.mktemp("sdk")
    return fx.make_models(root / "models"), fx.make_extrinsics(root / "extrinsics")


@pytest.fixture(scope="module")
def camera(sdk):
    return raw.read_camera_model(sdk[0], "stereo_wide_left")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return fx.make_session(tmp_path_factory.mktemp("raw"), "2014-12-16-18-44-24", [T0], span_s=2.0)


SETTINGS = raw.GtSettings(window_before_s=1.5, window_after_s=1.5)


def test_se3_is_rz_ry_rx():
    xyzrpy = (1.7589, 0.2268, 1.0411, -0.0437, -1.4572, 0.0356)
    T = raw.se3_from_xyzrpy(*xyzrpy)
    R = Rotation.from_euler("ZYX", [xyzrpy[5], xyzrpy[4], xyzrpy[3]]).as_matrix()  # intrinsic: Rz Ry Rx
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], xyzrpy[:3])
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(raw.xyzrpy_from_se3(T), xyzrpy, atol=1e-12)
    # roll alone turns y into z
    np.testing.assert_allclose(raw.se3_from_xyzrpy(0, 0, 0, np.pi / 2, 0, 0)[:3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-12)


def test_extrinsics_chain_uses_the_real_files(sdk, camera):
    ins = raw.build_rig(sdk[1], camera, "ins")
    vo = raw.build_rig(sdk[1], camera, "vo")
    E_lms, E_ins = fx.extrinsic("lms_front"), fx.extrinsic("ins")
    np.testing.assert_allclose(ins.laser_to_posesource, np.linalg.inv(E_ins) @ E_lms, atol=1e-12)
    np.testing.assert_allclose(ins.posesource_to_camera, E_ins, atol=1e-12)
    np.testing.assert_allclose(vo.laser_to_posesource, E_lms, atol=1e-12)
    np.testing.assert_allclose(vo.posesource_to_camera, np.eye(4), atol=1e-12)


def test_camera_model_reads_intrinsics_g_and_lut(camera):
    np.testing.assert_allclose(camera.K, [[983.044006, 0, 643.646973], [0, 983.044006, 493.378998], [0, 0, 1]])
    np.testing.assert_allclose(camera.G_camera_image, fx.G_CAMERA_IMAGE)
    assert camera.lut.shape == (2, 960, 1280)
    assert (camera.lut[0, 10, 20], camera.lut[1, 10, 20]) == (20 + fx.SHIFT_U, 10 + fx.SHIFT_V)


def test_model_of_the_left_folder_is_wide_left():
    assert raw.model_name("stereo/left") == "stereo_wide_left"
    assert raw.model_name("stereo/centre/") == "stereo_narrow_left"
    with pytest.raises(RobotCarError, match="mono_left"):
        raw.model_name("mono_left")


def test_demosaicing_keeps_a_red_patch_red_and_blue_blue():
    rgb = fx.scene_rgb()
    out = raw.demosaic(fx.mosaic_gbrg(rgb))
    assert out.shape == (960, 1280, 3)
    assert tuple(out[480, 640]) == (255, 0, 0)
    assert tuple(out[200, 200]) == (0, 0, 255)
    # inside smooth areas the bilinear demosaicing is within a grey level of the scene
    assert np.abs(out[600:700, 900:1000].astype(int) - rgb[600:700, 900:1000]).max() <= 2


def test_undistortion_with_a_known_lut_reproduces_the_image(camera):
    rgb = fx.scene_rgb(3)
    out = raw.undistort(fx.distort(rgb), camera.lut)
    # the LUT pulls from (u + 3, v - 2): exact wherever that lies inside the distorted image
    np.testing.assert_array_equal(out[2:, :-3], rgb[2:, :-3])
    # a non-integer pull is bilinear
    lut = np.stack(np.meshgrid(np.arange(1280, dtype=np.float32) + 0.5, np.arange(960, dtype=np.float32)))
    img = np.tile((np.arange(1280) % 2 * 100).astype(np.uint8), (960, 1))
    np.testing.assert_array_equal(raw.undistort(img, lut)[:, :-1], 50)


def test_raw_frame_through_the_loader(session, camera):
    rgb = raw.load_left_image(session.dir / "stereo" / "left" / f"{T0}.png", camera)
    assert tuple(rgb[480, 640]) == (255, 0, 0)
    assert tuple(rgb[200, 200]) == (0, 0, 255)


@pytest.mark.parametrize("source", ["ins", "vo"])
def test_gt_matches_the_scene_pixel_by_pixel(session, sdk, camera, source):
    settings = raw.GtSettings(pose_source=source, window_before_s=1.5, window_after_s=1.5)
    rig = raw.build_rig(sdk[1], camera, source)
    gt = raw.gt_depth(raw.open_lidar(session.dir), raw.read_pose_track(session.dir, source), rig, T0, settings)
    expected = fx.expected_gt(session, T0, 1.5, 1.5)
    assert gt.shape == (960, 1280) and gt.dtype == np.float32
    assert (gt > 0).sum() > 3000
    np.testing.assert_array_equal(gt > 0, expected > 0)
    np.testing.assert_allclose(gt, expected, rtol=1e-6)
    # every return lies on the ground 1.5 m below the camera: at row r, depth 1.5 fy / (v - cy)
    # with v within half a pixel of r, so d / plane - 1 = (r - v) / (v - cy) is at most 0.5 / (r - 0.5 - cy)
    rows, cols = np.nonzero(gt)
    fy, cy = fx.INTRINSICS[1], fx.INTRINSICS[3]
    plane = fx.GROUND_Z * fy / (rows - cy)
    assert np.all(np.abs(gt[rows, cols] / plane - 1) <= 0.5 / (rows - 0.5 - cy) + 1e-6)


def test_sdk_interpolation_reproduces_its_pairing(session, sdk, camera):
    """Fraction 0 (the last pose at or before t) and scan i placed with scan i + 1's pose, the
    last scan of the window dropped."""
    settings = raw.GtSettings(pose_source="ins", window_before_s=1.5, window_after_s=1.5, sdk_interpolation=True)
    rig = raw.build_rig(sdk[1], camera, "ins")
    lidar, track = raw.open_lidar(session.dir), raw.read_pose_track(session.dir, "ins")
    gt = raw.gt_depth(lidar, track, rig, T0, settings)
    times = raw.window_scans(lidar, track, T0, settings)

    def floor_pose(t):
        return session.trajectory.pose(int(session.poses[session.poses <= t].max()))

    clouds = []
    for t_scan, t_pose in zip(times[:-1], times[1:]):
        pts = np.fromfile(session.dir / "lms_front" / f"{t_scan}.bin").reshape(-1, 3)
        hom = np.vstack([pts[:, 0], pts[:, 1], np.zeros(len(pts)), np.ones(len(pts))])
        clouds.append(np.linalg.solve(floor_pose(T0), floor_pose(t_pose) @ fx.extrinsic("lms_front") @ hom))
    X = np.hstack(clouds)
    f, _, cx, cy = fx.INTRINSICS
    keep = (X[0] > 0.1) & (X[0] < 100)
    expected = fx.schema.splat_depth(f * X[1, keep] / X[0, keep] + cx, f * X[2, keep] / X[0, keep] + cy,
                                     X[0, keep], 960, 1280)
    np.testing.assert_array_equal(gt > 0, expected > 0)
    np.testing.assert_allclose(gt, expected, rtol=1e-6)
    correct = fx.expected_gt(session, T0, 1.5, 1.5)
    # each scan placed 50 ms (0.25 m) off: on the ground a row keeps its depth, but the returns
    # land on other pixels than the scene's
    both = (gt > 0) & (correct > 0)
    assert both.sum() < 0.6 * (correct > 0).sum()


def test_interpolation_midpoint(tmp_path):
    path = tmp_path / "vo.csv"
    path.write_text(fx.VO_HEADER + "\n0,-1,0,0,0,0,0,0\n100,0,2,0,0,0,0,0.4\n")
    track = raw.read_vo_poses(path)
    mid = raw.pose_at(track, 50)
    np.testing.assert_allclose(mid[:3, 3], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(raw.xyzrpy_from_se3(mid)[5], 0.2, atol=1e-12)
    np.testing.assert_allclose(raw.pose_at(track, 50, sdk_interpolation=True), np.eye(4))
    with pytest.raises(RobotCarError, match=r"vo\.csv: timestamp 101 outside the pose range"):
        raw.pose_at(track, 101)


def test_malformed_inputs_are_refused_naming_the_file(tmp_path, session, sdk, camera):
    with pytest.raises(RobotCarError, match="missing LiDAR scan folder: .*nowhere/lms_front"):
        raw.open_lidar(tmp_path / "nowhere")
    short = tmp_path / "short.bin"
    short.write_bytes(np.zeros(7, np.float64).tobytes() + b"\0\0")
    with pytest.raises(RobotCarError, match="short.bin: 58 bytes is not a multiple of 24"):
        raw.read_scan(short)
    nan = tmp_path / "nan.bin"
    np.array([[1.0, np.nan, 0.0]]).tofile(nan)
    with pytest.raises(RobotCarError, match="nan.bin: non-finite"):
        raw.read_scan(nan)
    rig = raw.build_rig(sdk[1], camera, "ins")
    with pytest.raises(RobotCarError, match=r"ins\.csv: image timestamp 1 outside the pose range"):
        raw.accumulate(raw.open_lidar(session.dir), raw.read_pose_track(session.dir, "ins"), rig, 1, SETTINGS)
    bad_lut = tmp_path / "m"
    fx.make_models(bad_lut)
    (bad_lut / "stereo_wide_left_distortion_lut.bin").write_bytes(np.zeros(10).tobytes())
    with pytest.raises(RobotCarError, match="stereo_wide_left_distortion_lut.bin: 10 float64 values"):
        raw.read_camera_model(bad_lut, "stereo_wide_left")
    (tmp_path / "lms_front.txt").write_text("1 2 3\n")
    with pytest.raises(RobotCarError, match="lms_front.txt: expected 'x y z roll pitch yaw'"):
        raw.read_extrinsics(tmp_path / "lms_front.txt")
    (tmp_path / "ins.csv").write_text("timestamp,northing\n1,2\n3,4\n")
    with pytest.raises(RobotCarError, match=r"ins\.csv: header lacks columns"):
        raw.read_ins_poses(tmp_path / "ins.csv")


def test_bayer_header_check(tmp_path):
    grey = tmp_path / "grey.png"
    fx.cv2.imwrite(str(grey), fx.mosaic_gbrg(fx.scene_rgb()))
    raw.check_bayer_header(grey)
    small = tmp_path / "small.png"
    fx.cv2.imwrite(str(small), np.zeros((480, 640), np.uint8))
    with pytest.raises(RobotCarError, match="small.png: image is 640x480, expected 1280x960"):
        raw.check_bayer_header(small)
    colour = tmp_path / "colour.png"
    fx.cv2.imwrite(str(colour), fx.scene_rgb())
    for check in (raw.check_bayer_header, raw.read_bayer):  # from the header, and from the pixels
        with pytest.raises(RobotCarError, match="colour.png: a 3-channel image where a raw single-channel Bayer"):
            check(colour)
    deep = tmp_path / "deep.png"
    fx.cv2.imwrite(str(deep), np.zeros((960, 1280), np.uint16))
    with pytest.raises(RobotCarError, match="deep.png: expected an 8-bit Bayer frame, got 16 bits"):
        raw.check_bayer_header(deep)
    text = tmp_path / "text.png"
    text.write_text("not a png at all, long enough")
    with pytest.raises(RobotCarError, match="text.png \\(not a PNG\\)"):
        raw.check_bayer_header(text)


def test_scan_cache_gives_the_same_gt_and_forgets_old_scans(session, sdk, camera):
    rig = raw.build_rig(sdk[1], camera, "vo")
    lidar, track = raw.open_lidar(session.dir), raw.read_pose_track(session.dir, "vo")
    cache = raw.ScanCache(lidar)
    for t in (T0, T0 + 62_500, T0 + 300_000):
        np.testing.assert_array_equal(raw.gt_depth(lidar, track, rig, t, SETTINGS, cache),
                                      raw.gt_depth(lidar, track, rig, t, SETTINGS))
        assert sorted(cache.scans) == [int(s) for s in raw.window_scans(lidar, track, t, SETTINGS)]
