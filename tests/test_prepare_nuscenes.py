"""prepare_nuscenes on a native nuScenes fixture, read through the real nuscenes-devkit."""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip(
    "nuscenes.nuscenes",
    reason="nuscenes-devkit not installed: run `make nuscenes` (pip install --no-deps nuscenes-devkit==1.2.0 "
    "plus pyquaternion, cachetools, scikit-learn)",
)

from fixtures_native import (  # noqa: E402
    CAM_T,
    EGO_YAW_DEG,
    SceneSpec,
    make_nuscenes,
    release_scenes,
)
from stages.config import ConfigError, build  # noqa: E402
from stages.datasets import nuscenes as nk  # noqa: E402
from stages.datasets.schema import DatasetReader, SchemaError  # noqa: E402
from stages.dag.prepare_nuscenes import PrepareNuScenesConfig, run  # noqa: E402

DAY_TEST = "n015-2018-07-24-11-13-19+0800__CAM_FRONT__1532402328112460"
NIGHT_TEST = "n015-2018-11-14-19-09-14+0800__CAM_FRONT__1542194195912460"


def cfg(**kw) -> PrepareNuScenesConfig:
    base = {"version": "v1.0-mini", "allow_missing": True, "night_val_count": 1}
    base.update(kw)
    return build(PrepareNuScenesConfig, base, "prepare_nuscenes")


def small_lists(folder: Path, day=("0be1ff07a8f148ca9535fb7f0deaf828",), night=("scene-1071", "scene-1086"),
                tokens=("0dae482684ce4cd69a7258f55bc98d73", "1b5ef5ecb2084b89aa0314d65f25d9e1"),
                day_test=(DAY_TEST,), night_test=(NIGHT_TEST,)) -> Path:
    """Split lists in the release formats naming exactly the fixture's scenes and images."""
    base = folder / "nuscenes"
    base.mkdir(parents=True, exist_ok=True)
    for name, items in (("day_train_split", day), ("night_train_split", night), ("night_train_split_token", tokens),
                        ("day_test_split", day_test), ("night_test_split", night_test)):
        (base / f"{name}.txt").write_text("\n".join(items) + "\n")
    return folder


@pytest.fixture(scope="module")
def native(tmp_path_factory) -> Path:
    return make_nuscenes(tmp_path_factory.mktemp("nus_src"), release_scenes())


@pytest.fixture(scope="module")
def prepared(native, tmp_path_factory):
    out = tmp_path_factory.mktemp("nus_out") / "nuscenes"
    summary = run(cfg(), str(native), str(out))
    return DatasetReader(out), summary


def hand_K() -> np.ndarray:
    """1600x900 -> 768x432 (s = 0.48, pixel centres kept), then 48 rows off the top."""
    s = 768 / 1600
    fx = 1266.417203 * s
    cx = (816.267019 + 0.5) * s - 0.5
    cy = (491.507066 + 0.5) * s - 0.5 - 48
    return np.array([[fx, 0, cx], [0, fx, cy], [0, 0, 1]])


# ----------------------------------------------------------------------------- layout

def test_sizes_cap_and_layers(prepared):
    ds, summary = prepared
    assert (ds.info.width, ds.info.height, ds.info.depth_cap_m) == (768, 384, 60.0)
    # 3 training, 2 + 2 test images, and scene-1059 (official validation) for the md4all splits
    assert summary["sequences"] == 8
    for seq in ds.sequences():
        meta = ds.meta(seq)
        for frame in meta.frames:
            assert ds.rgb(seq, frame).shape == (384, 768, 3)
        is_eval = meta.extra["role"] in ("val", "test", "md4all")
        assert ds.has(seq, "lidar") == is_eval
        if is_eval:
            assert ds.lidar(seq, meta.frames[0]).shape == (384, 768)


def test_intrinsics_after_resize_and_crop(prepared):
    ds, _ = prepared
    expected = hand_K()
    # 1266.417203 * 0.48, (816.267019 + 0.5) * 0.48 - 0.5, (491.507066 + 0.5) * 0.48 - 0.5 - 48
    np.testing.assert_allclose(expected[[0, 0, 1], [0, 2, 2]], [607.88025744, 391.54816912, 187.66339168], atol=1e-6)
    for seq in ds.sequences():
        np.testing.assert_allclose(ds.meta(seq).K_array, expected, atol=1e-9)


def test_red_stays_red(prepared):
    ds, _ = prepared
    seq, frame = ds.split("day_test")[0]
    # the fixture's red block is centred on native (800, 450) -> stored (384, 216 - 48)
    r, g, b = ds.rgb(seq, frame)[168, 384].astype(int)
    assert r > 200 and g < 60 and b < 60


def test_lidar_lands_where_the_hand_computed_chain_says(prepared):
    """Five LiDAR points, followed by hand through lidar -> ego(t_lidar) -> global ->
    ego(t_cam) -> camera (see fixtures_native.default_points): camera (2, 1, 20) and
    (1, 0.5, 10) share a pixel, so the z-buffer keeps 10 m; (0, 0, -5) is behind the camera,
    (0, 0, 0.5) nearer than min_depth_m = 1; (-3, -1, 15) lands alone."""
    ds, _ = prepared
    K = hand_K()
    fx, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    col_a, row_a = math.floor(fx * 2 / 20 + cx + 0.5), math.floor(fx * 1 / 20 + cy + 0.5)
    col_c, row_c = math.floor(fx * -3 / 15 + cx + 0.5), math.floor(fx * -1 / 15 + cy + 0.5)
    assert (col_a, row_a, col_c, row_c) == (452, 218, 270, 147)
    for split in ("night_test", "day_test", "night_val"):
        for seq, frame in ds.split(split):
            lidar = ds.lidar(seq, frame)
            assert lidar.dtype == np.float32
            assert lidar[row_a, col_a] == pytest.approx(10.0, abs=1e-4)
            assert lidar[row_c, col_c] == pytest.approx(15.0, abs=1e-4)
            assert np.count_nonzero(lidar) == 2


def test_poses_are_camera_to_global(prepared, native):
    ds, _ = prepared
    seq = ds.split("day_test")[0][0]
    pose = ds.poses(seq)[0]
    yaw = math.radians(EGO_YAW_DEG)
    R_ego = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    R_cam = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # camera axes in ego coordinates
    np.testing.assert_allclose(pose[:3, :3], R_ego @ R_cam, atol=1e-6)
    # scene index 3 of release_scenes, first camera frame: ego at (10 + 150, 20, 0) + heading * EGO_STEP_M
    ego = np.array([160.0, 20.0, 0.0]) + np.array([math.cos(yaw), math.sin(yaw), 0.0]) * 1.0
    np.testing.assert_allclose(pose[:3, 3], ego + R_ego @ np.array(CAM_T), atol=1e-6)


def test_splits(prepared):
    ds, summary = prepared
    train = {s for s, _ in ds.split("night_train")}
    val = {s for s, _ in ds.split("night_val")}
    assert train == {"scene-1071"} and val == {"scene-1086"} == set(summary["night_val_scenes"])
    assert {s for s, _ in ds.split("day_train")} == {"scene-0100"}
    # train entries: interior frames only (both neighbours exist); the fixture scene has 4 frames
    assert [f for _, f in ds.split("night_train")] == list(ds.meta("scene-1071").frames[1:-1])
    # val: the key frames of the held-out scene
    assert [f for _, f in ds.split("night_val")] == ds.meta("scene-1086").extra["key_frames"]
    # tests: the fixture holds two key frames of each test scene, both in the release lists
    assert ds.split("night_test")[0] == ("scene-1059_1542194195912460", "1542194195912460")
    assert ds.split("day_test")[0] == ("scene-0200_1532402328112460", "1532402328112460")
    assert summary["splits"]["night_test"] == 2 and summary["test_images_in_train_scenes"] == 0
    assert ds.meta("scene-1071").condition == "night" and ds.meta("scene-0100").condition == "day"
    assert ds.meta("scene-1071").fps == pytest.approx(6.0)  # fixture: 3 frames per 0.5 s
    assert not (Path(ds.root) / ".building").exists()


def test_scene_frames_and_nearest_lidar(native):
    nusc = nk.load(native, "v1.0-mini")
    scene = nk.scene_lookup(nusc)["scene-1071"]
    assert len(nk.scene_frames(nusc, scene, keyframes_only=True)) == 2
    frames = nk.scene_frames(nusc, scene)
    assert len(frames) == 4 and [f["is_key_frame"] for f in frames] == [True, False, False, True]
    assert all(a["timestamp"] < b["timestamp"] for a, b in zip(frames, frames[1:]))
    for sd in frames:
        assert nk.nearest_lidar(nusc, sd)["timestamp"] == sd["timestamp"] - 1000


# ----------------------------------------------------------------------------- the devkit's own projection

def test_matches_devkit_map_pointcloud_to_image(tmp_path):
    """A random cloud projected by the devkit's NuScenesExplorer.map_pointcloud_to_image
    (native pixels), moved into the stored grid by hand, gives the same lidar layer."""
    rng = np.random.default_rng(3)
    cam = np.stack([rng.uniform(-8, 8, 400), rng.uniform(-2, 2, 400), rng.uniform(4, 50, 400)], 1)
    # camera -> ego(t_cam) -> ego(t_lidar) -> lidar, the inverse of the fixture's chain
    ego_c = cam @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]]).T + np.array(CAM_T)
    ego_l = ego_c + np.array([1.0, 0, 0])
    lid = ego_l - np.array([0.5, 0, 2.0])
    points = np.stack([lid[:, 1], -lid[:, 0], lid[:, 2]], 1)
    spec = SceneSpec("scene-1059", "nighttest000000000000000000000000", "Night", "n015-2018-11-14-19-09-14+0800",
                     1542194195912460, n_samples=1, sweeps=0)
    root = make_nuscenes(tmp_path / "src", [spec], points_lidar=points)
    lists = small_lists(tmp_path / "lists", day=(), night=(), tokens=(), day_test=(), night_test=(NIGHT_TEST,))
    nusc = nk.load(root, "v1.0-mini")
    sd = nk.camera_index(nusc)[NIGHT_TEST]
    lidar_sd = nk.nearest_lidar(nusc, sd)
    pts, depth, _ = nusc.explorer.map_pointcloud_to_image(lidar_sd["token"], sd["token"], min_dist=1.0)
    c = cfg(splits_dir=str(lists))
    K = hand_K()
    u = (pts[0] + 0.5) * 0.48 - 0.5 - c.crop_left
    v = (pts[1] + 0.5) * 0.48 - 0.5 - c.crop_top
    expected = np.zeros((384, 768))
    for uu, vv, z in sorted(zip(u, v, depth), key=lambda t: -t[2]):
        col, row = math.floor(uu + 0.5), math.floor(vv + 0.5)
        if 0 <= col < 768 and 0 <= row < 384:
            expected[row, col] = z
    ours = nk.project_lidar(nk.lidar_in_camera(nusc, lidar_sd, sd), K, 384, 768, 1.0)
    assert np.count_nonzero(expected) > 200
    np.testing.assert_array_equal(ours > 0, expected > 0)
    np.testing.assert_allclose(ours, expected, atol=1e-3)


# ----------------------------------------------------------------------------- errors

def test_missing_scenes_are_an_error_unless_allowed(native, tmp_path):
    with pytest.raises(nk.NuScenesError, match=r"day_train_split.txt: 51 of 52 scenes are not in nuScenes v1.0-mini"):
        run(cfg(allow_missing=False), str(native), str(tmp_path / "out"))


def test_wrong_version_folder(native, tmp_path):
    with pytest.raises(nk.NuScenesError, match=r"nuScenes tables not found: .*v1.0-trainval"):
        run(cfg(version="v1.0-trainval"), str(native), str(tmp_path / "out"))


def test_name_and_token_lists_must_agree(native, tmp_path):
    lists = small_lists(tmp_path / "lists", tokens=("0dae482684ce4cd69a7258f55bc98d73",))
    with pytest.raises(nk.NuScenesError, match=r"disagree: only in the names list \['scene-1086'\]"):
        run(cfg(splits_dir=str(lists), allow_missing=False), str(native), str(tmp_path / "out"))


def test_wrong_image_size(tmp_path):
    scenes = release_scenes()
    scenes[0] = replace(scenes[0], image_size=(800, 450), sweeps=0)
    root = make_nuscenes(tmp_path / "src", scenes)
    with pytest.raises(nk.NuScenesError, match=r"image is 800x450 but sample_data says 1600x900"):
        run(cfg(splits_dir=str(small_lists(tmp_path / "lists")), allow_missing=False), str(root), str(tmp_path / "out"))


def test_missing_files(tmp_path):
    scenes = [replace(s, sweeps=0) for s in release_scenes()]
    scenes[1] = replace(scenes[1], skip_files=("camera",))
    scenes[4] = replace(scenes[4], skip_files=("lidar",))
    root = make_nuscenes(tmp_path / "src", scenes)
    lists = small_lists(tmp_path / "lists")
    with pytest.raises(nk.NuScenesError, match=r"scene-1071: 2 files missing \(of 2 frames\), first .*samples/CAM_FRONT/"):
        run(cfg(splits_dir=str(lists), allow_missing=False), str(root), str(tmp_path / "out"))
    # with the camera files back, the test scene's missing LiDAR sweep is named
    scenes[1] = replace(scenes[1], skip_files=())
    root = make_nuscenes(tmp_path / "src2", scenes)
    with pytest.raises(nk.NuScenesError, match=r"scene-1059_1542194195912460: 1 files missing .*LIDAR_TOP__1542194195911460.pcd.bin"):
        run(cfg(splits_dir=str(lists), allow_missing=False), str(root), str(tmp_path / "out2"))
    assert not (tmp_path / "out2").exists()  # found before anything is written


def test_refuses_to_overwrite_a_foreign_folder(native, tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    with pytest.raises(SchemaError, match=r"refusing to overwrite .*out: it is not empty and holds no dataset.json"):
        run(cfg(), str(native), str(tmp_path / "out"))
    assert (tmp_path / "out" / "notes.txt").read_text() == "mine"


def test_config_errors():
    with pytest.raises(ConfigError, match=r"prepare_nuscenes.crop_top \+ height = 436 exceeds resize_height 432"):
        cfg(crop_top=52)
    with pytest.raises(ConfigError, match=r"prepare_nuscenes.width: 700 must be a multiple of 32"):
        cfg(width=700, resize_width=700)
    with pytest.raises(ConfigError, match=r"prepare_nuscenes.frames: 'sweeps' is not one of \['all', 'keyframes'\]"):
        cfg(frames="sweeps")


def test_night_val_never_touches_test_images(native, tmp_path):
    with pytest.raises(ConfigError, match=r"night_val_scenes: \['scene-1059'\] are not night training scenes"):
        run(cfg(night_val_scenes=["scene-1059"]), str(native), str(tmp_path / "out"))


def test_description_selection_for_mini(native, tmp_path):
    out = tmp_path / "out"
    summary = run(cfg(selection="description", frames="keyframes", allow_missing=False), str(native), str(out))
    ds = DatasetReader(out)
    assert summary["protocol"] == "scene descriptions (not the paper's protocol)"
    # night scenes by name: scene-1059, scene-1071, scene-1086 -> the last is the test scene
    assert {s.split("_")[0] for s, _ in ds.split("night_test")} == {"scene-1086"}
    assert {s.split("_")[0] for s, _ in ds.split("day_test")} == {"scene-0200"}
    val = {s for s, _ in ds.split("night_val")}
    assert len(val) == 1 and val <= {"scene-1059", "scene-1071"}


def test_limits_context_and_lidar_everywhere(native, tmp_path):
    out = tmp_path / "out"
    summary = run(cfg(test_context=1, lidar_for="all", max_test_images=1, max_frames_per_scene=3), str(native), str(out))
    ds = DatasetReader(out)
    assert summary["splits"]["night_test"] == 1 and summary["splits"]["day_test"] == 1
    # the first key frame of a scene has no earlier frame: context = the frame after it
    seq, frame = ds.split("night_test")[0]
    assert ds.meta(seq).frames[0] == frame and len(ds.meta(seq).frames) == 2
    assert ds.neighbour(seq, frame, 1) == ds.meta(seq).frames[1] and ds.neighbour(seq, frame, -1) is None
    assert len(ds.meta("scene-0100").frames) == 3
    assert all(ds.has(s, "lidar") for s in ds.sequences())
    # every frame's nearest sweep is 1 ms away, so every frame sees the same two points
    assert all(np.count_nonzero(ds.lidar(s, f)) == 2 for s in ds.sequences() for f in ds.meta(s).frames)


# ----------------------------------------------------------------------------- md4all protocol

def test_md4all_splits_and_overlap(prepared):
    """The official validation scenes of the fixture: scene-0100 and scene-1071 (training scenes:
    left out by default) and scene-1059 ("Night, test scene"): its key frames with LiDAR GT."""
    ds, summary = prepared
    assert summary["md4all_overlap"] == {"scenes": ["scene-0100", "scene-1071"], "resolved": "drop_from_md4all"}
    assert summary["md4all_scenes"] == {"md4all_day_val": [], "md4all_rain_val": [], "md4all_night_val": ["scene-1059"]}
    keys = ds.meta("scene-1059_md4all").extra["key_frames"]
    assert ds.split("md4all_night_val") == [("scene-1059_md4all", f) for f in keys] and len(keys) == 2
    assert ds.split("md4all_day_val") == [] and ds.split("md4all_rain_val") == []
    assert ds.has("scene-1059_md4all", "lidar") and ds.meta("scene-1059_md4all").condition == "night"
    # the same key frame as the STEPS test image, through the same chain
    np.testing.assert_array_equal(ds.lidar("scene-1059_md4all", "1542194195912460"),
                                  ds.lidar("scene-1059_1542194195912460", "1542194195912460"))
    assert {"scene-0100", "scene-1071"} <= set(ds.sequences())


def test_md4all_overlap_drop_from_train_or_error(native, tmp_path):
    with pytest.raises(nk.NuScenesError, match=r"training scenes \['scene-0100', 'scene-1071'\] are official nuScenes "
                                               r"validation scenes .*prepare_nuscenes.md4all_overlap"):
        run(cfg(md4all_overlap="error"), str(native), str(tmp_path / "e"))
    # dropping scene-0100 leaves no day training scene in this fixture
    with pytest.raises(nk.NuScenesError, match="no day training scene"):
        run(cfg(md4all_overlap="drop_from_train"), str(native), str(tmp_path / "t"))
    summary = run(cfg(md4all_splits=False), str(native), str(tmp_path / "off"))
    assert summary["md4all_scenes"] == {} and summary["splits"]["md4all_night_val"] == 0


def test_md4all_conditions_and_the_devkit_list():
    assert nk.md4all_condition("Night, rain, parked cars") == "night"
    assert nk.md4all_condition("Rain, ped crossing") == "rain"
    assert nk.md4all_condition("Day, nature") == "day"
    val = nk.official_val_scenes()
    assert len(val) == 150 and val[0] == "scene-0003"
    # the release's night training list holds four official validation scenes
    from stages.datasets import splits
    night = set(splits.read_list(splits.split_file("nuscenes", "night_train_split.txt")))
    assert sorted(night & set(val)) == ["scene-1060", "scene-1069", "scene-1071", "scene-1072"]


def test_md4all_scene_choice_drop_from_train_and_limit():
    """On a stand-in scene table: official validation scenes sorted by name, the first
    md4all_max_scenes of each condition, training scenes among them removed from training."""
    from types import SimpleNamespace

    from stages.dag.prepare_nuscenes import _md4all_scenes

    def scene(name, description):
        return {"name": name, "token": f"t-{name}", "description": description}

    val = [scene("scene-0014", "Day, rain"), scene("scene-0003", "Day, cars"), scene("scene-1059", "Night"),
           scene("scene-0012", "Day, trucks"), scene("scene-1060", "Night, rain")]
    train = [scene("scene-0001", "Day"), scene("scene-1060", "Night, rain")]
    nusc = SimpleNamespace(scene=val + [train[0]])
    day, night, chosen, overlap = _md4all_scenes(
        cfg(md4all_overlap="drop_from_train", md4all_max_scenes=1), nusc, [train[0]], [train[1]])
    assert overlap == ["scene-1060"] and day == [train[0]] and night == []
    assert [s["name"] for s in chosen] == ["scene-0003", "scene-0014", "scene-1059"]
    _, night, chosen, _ = _md4all_scenes(cfg(), nusc, [train[0]], [train[1]])
    assert night == [train[1]] and "scene-1060" not in [s["name"] for s in chosen] and len(chosen) == 4
