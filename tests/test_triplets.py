"""TripletDataset: shapes, dtypes, intrinsics per scale, poses, GT layers at native size,
deterministic augmentation consistent across the triplet, day frames, and errors that name
the file."""
import json
import shutil

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from stages.dag import generate
from stages.config import build
from stages.datasets import schema
from stages.datasets.triplets import TripletDataset

TINY = dict(day_train_sequences=1, night_train_sequences=2, night_val_sequences=1, night_test_sequences=1,
            day_test_sequences=1, train_frames=5, eval_frames=3)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("triplets") / "data"
    cfg = build(generate.GenerateConfig, {**generate.SMOKE, **TINY}, "generate")
    generate.run(cfg, root, root.parent / "figures")
    return root


@pytest.fixture
def copy(dataset, tmp_path):
    dst = tmp_path / "data"
    shutil.copytree(dataset, dst)
    return dst


def test_item_shapes_and_dtypes(dataset):
    ds = TripletDataset(dataset, "night_train", height=32, width=96, num_scales=3, with_gt=True,
                        day_split="day_train")
    assert len(ds) == 2 * 3  # frames 1..3 of two 5-frame sequences
    item = ds[0]
    assert item["color"].shape == (3, 3, 32, 96) and item["color"].dtype == torch.float32
    assert 0 <= item["color"].min() and item["color"].max() <= 1
    assert item["gray"].shape == (3, 1, 32, 96)
    assert item["K"].shape == (3, 3, 3) and item["K"].dtype == torch.float32
    assert item["pose_gt"].shape == (3, 4, 4)
    # GT stays at the stored size
    assert item["depth_gt"].shape == (1, 48, 160) and item["depth_gt"].dtype == torch.float32
    assert item["lidar_gt"].shape == (1, 48, 160)
    assert item["regions"].shape == (1, 48, 160) and item["regions"].dtype == torch.int64
    assert item["moving"].shape == (1, 48, 160) and item["moving"].dtype == torch.bool
    assert item["day_color"].shape == (3, 32, 96)
    assert isinstance(item["seq"], str) and isinstance(item["frame"], str)
    batch = next(iter(DataLoader(ds, batch_size=2)))
    assert batch["color"].shape == (2, 3, 3, 32, 96) and batch["K"].shape == (2, 3, 3, 3)
    assert batch["pose_gt"].shape == (2, 3, 4, 4) and len(batch["seq"]) == 2


def test_gray_is_rec601_luma_of_color(dataset):
    item = TripletDataset(dataset, "night_train")[1]
    w = torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    torch.testing.assert_close(item["gray"], (item["color"] * w).sum(1, keepdim=True))


def test_frames_are_target_then_neighbours(dataset):
    ds = TripletDataset(dataset, "night_train")
    seq, frame = ds.entries[1]
    item = ds[1]
    reader = schema.DatasetReader(dataset)
    for k, off in enumerate((0, -1, 1)):
        name = reader.neighbour(seq, frame, off)
        expect = torch.from_numpy(reader.rgb(seq, name)).permute(2, 0, 1).float() / 255
        torch.testing.assert_close(item["color"][k], expect)
    # the pose of frame 0 is the identity; the others are target -> source
    torch.testing.assert_close(item["pose_gt"][0], torch.eye(4))
    poses = reader.poses(seq)
    i = reader.meta(seq).frames.index(frame)
    expect = np.linalg.inv(poses[i - 1]) @ poses[i]
    torch.testing.assert_close(item["pose_gt"][1], torch.from_numpy(expect).float())


def test_intrinsics_follow_the_scales(dataset):
    ds = TripletDataset(dataset, "day_train", height=32, width=96, num_scales=4)
    K0 = schema.DatasetReader(dataset).meta(ds.entries[0][0]).K_array
    K = ds[0]["K"].double()
    for s in range(4):
        h, w = 32 >> s, 96 >> s
        sx, sy = w / 160, h / 48
        assert K[s, 0, 0].item() == pytest.approx(K0[0, 0] * sx, rel=1e-6)
        assert K[s, 1, 1].item() == pytest.approx(K0[1, 1] * sy, rel=1e-6)
        assert K[s, 0, 2].item() == pytest.approx((K0[0, 2] + 0.5) * sx - 0.5, rel=1e-6)
        assert K[s, 1, 2].item() == pytest.approx((K0[1, 2] + 0.5) * sy - 0.5, rel=1e-6)
    # native size, scale 0: the stored K; the principal point stays at the image centre
    Kn = TripletDataset(dataset, "day_train", num_scales=2)[0]["K"].double()
    torch.testing.assert_close(Kn[0], torch.from_numpy(K0))
    assert Kn[1, 0, 2].item() == pytest.approx((80 - 1) / 2)


def _corr(a, b):
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


def test_augmentation_is_deterministic_and_consistent(dataset):
    plain = TripletDataset(dataset, "night_train")
    aug = TripletDataset(dataset, "night_train", augment=True, seed=3)
    M = torch.diag(torch.tensor([-1.0, 1, 1, 1]))
    flips = []
    for i in range(len(aug)):
        a, b, p = aug[i], aug[i], plain[i]
        torch.testing.assert_close(a["color"], b["color"])  # same (seed, epoch, index): same draw
        # a frame is flipped if it correlates better with the mirrored plain frame; colour
        # jitter is monotone per pixel, so the correlation stays high either way
        per_frame = [_corr(a["gray"][k].flip(-1), p["gray"][k]) > _corr(a["gray"][k], p["gray"][k])
                     for k in range(3)]
        assert len(set(per_frame)) == 1, "all frames of an item are flipped alike"
        best = max(_corr(a["gray"][k].flip(-1), p["gray"][k]) if per_frame[0] else _corr(a["gray"][k], p["gray"][k])
                   for k in range(3))
        assert best > 0.9
        flips.append(per_frame[0])
        torch.testing.assert_close(a["pose_gt"], M @ p["pose_gt"] @ M if per_frame[0] else p["pose_gt"])
        assert not torch.equal(a["color"], p["color"])  # jittered
    assert any(flips) and not all(flips)
    aug.set_epoch(1)
    again = TripletDataset(dataset, "night_train", augment=True, seed=3)
    assert any(not torch.equal(aug[i]["color"], again[i]["color"]) for i in range(len(aug)))


def test_flip_mirrors_the_principal_point(dataset):
    ds = TripletDataset(dataset, "night_train", height=32, width=96, num_scales=3)
    seq = ds.entries[0][0]
    K, Kf = ds.intrinsics(seq), ds.intrinsics(seq, flip=True)
    for s in range(3):
        assert Kf[s, 0, 2].item() == pytest.approx((96 >> s) - 1 - K[s, 0, 2].item())
        torch.testing.assert_close(Kf[s, 1], K[s, 1])


def test_day_color_is_drawn_deterministically(dataset):
    a = TripletDataset(dataset, "night_train", day_split="day_train", seed=1)
    b = TripletDataset(dataset, "night_train", day_split="day_train", seed=1)
    torch.testing.assert_close(a[2]["day_color"], b[2]["day_color"])
    # the day frame comes from the day split
    reader = schema.DatasetReader(dataset)
    day = [torch.from_numpy(reader.rgb(s, f)).permute(2, 0, 1).float() / 255 for s, f in reader.split("day_train")]
    assert any(torch.equal(a[2]["day_color"], d) for d in day)


def test_evaluation_items_and_matched_day(dataset):
    ds = TripletDataset(dataset, "night_test", frame_ids=(0,), with_gt=True)
    assert len(ds) == 3  # eval splits list every frame
    item = ds[0]
    assert item["color"].shape == (1, 3, 48, 160)
    assert item["day_matched"].shape == (3, 48, 160)
    assert item["day_matched"].mean() > item["color"].mean()


def test_day_matched_views_replace_every_frame_and_keep_the_rest(dataset):
    frames = TripletDataset(dataset, "night_train", with_gt=True, day_split="day_train")
    days = TripletDataset(dataset, "night_train", with_gt=True, day_split="day_train", views="day_matched")
    a, b = frames[1], days[1]
    reader = schema.DatasetReader(dataset)
    seq, frame = a["seq"], a["frame"]
    names = [days._neighbour(seq, frame, off) for off in days.frame_ids]
    want = torch.stack([torch.from_numpy(reader.day_rgb(seq, n)).permute(2, 0, 1).float() / 255.0 for n in names])
    torch.testing.assert_close(b["color"], want)
    assert b["color"].mean() > 2 * a["color"].mean()  # daylight
    for key in ("K", "pose_gt", "depth_gt", "day_color"):  # geometry, GT and the unpaired day frame unchanged
        torch.testing.assert_close(a[key], b[key])


def test_day_matched_views_need_the_layer(dataset):
    with pytest.raises(schema.SchemaError, match=r"views day_matched: sequences \['day_train_000'\] of split day_train"):
        TripletDataset(dataset, "day_train", views="day_matched")
    with pytest.raises(ValueError, match="views must be one of"):
        TripletDataset(dataset, "night_train", views="night")


def test_error_deleted_frame_names_the_file(copy):
    ds = TripletDataset(copy, "night_train")
    seq, frame = ds.entries[0]
    path = copy / "sequences" / seq / "rgb" / f"{frame}.png"
    path.unlink()
    with pytest.raises(FileNotFoundError, match=str(path)):
        ds[0]


def test_error_corrupt_png_names_the_file(copy):
    ds = TripletDataset(copy, "night_train")
    seq, frame = ds.entries[0]
    prev = schema.DatasetReader(copy).neighbour(seq, frame, -1)
    path = copy / "sequences" / seq / "rgb" / f"{prev}.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    with pytest.raises(ValueError, match=str(path)):
        ds[0]


def test_error_wrong_K_shape_names_meta_json(copy):
    seq = "night_train_000"
    path = copy / "sequences" / seq / "meta.json"
    meta = json.loads(path.read_text())
    meta["K"] = [[1.0, 0.0], [0.0, 1.0]]
    path.write_text(json.dumps(meta))
    with pytest.raises(schema.SchemaError, match=str(path)):
        TripletDataset(copy, "night_train")


def test_error_empty_or_missing_split_names_the_file(copy):
    (copy / "splits" / "night_val.txt").write_text("")
    with pytest.raises(schema.SchemaError, match=f"split night_val of {copy} is empty"):
        TripletDataset(copy, "night_val")
    with pytest.raises(schema.SchemaError, match=str(copy / "splits" / "nope.txt")):
        TripletDataset(copy, "nope")
    with pytest.raises(schema.SchemaError, match="is empty"):
        TripletDataset(copy, "night_train", day_split="night_val")


def test_error_missing_neighbour_names_the_split_file(copy):
    # night_test lists the first frame of a sequence, which has no frame -1
    with pytest.raises(schema.SchemaError, match=r"night_test.txt: frame night_test_000 000000 has no neighbour at offset -1"):
        TripletDataset(copy, "night_test", frame_ids=(0, -1, 1))


def test_bad_arguments(dataset):
    with pytest.raises(ValueError, match="frame_ids must start with 0"):
        TripletDataset(dataset, "night_train", frame_ids=(-1, 0, 1))
    with pytest.raises(ValueError, match="both height and width"):
        TripletDataset(dataset, "night_train", height=32)
    with pytest.raises(IndexError, match="out of range"):
        TripletDataset(dataset, "night_train")[100]


def test_frame_cache_gives_the_same_items_and_keeps_to_its_size(dataset):
    kw = dict(height=32, width=96, day_split="day_train", augment=True)
    cached = TripletDataset(dataset, "night_train", **kw)
    plain = TripletDataset(dataset, "night_train", cache_bytes=0, **kw)
    for epoch in (0, 1):  # the second epoch reads every frame from the cache
        cached.set_epoch(epoch)
        plain.set_epoch(epoch)
        for i in range(len(plain)):
            a, b = cached[i], plain[i]
            for key in ("color", "gray", "K", "day_color"):
                assert torch.equal(a[key], b[key]), (epoch, i, key)
            a["color"].mul_(0)  # an item is the caller's to change: the cache must not see it
            a["day_color"].mul_(0)
    assert cached._rgb_cache and not plain._rgb_cache
    frame_bytes = 32 * 96 * 3
    small = TripletDataset(dataset, "night_train", height=32, width=96, cache_bytes=2 * frame_bytes)
    small[0]  # three frames, room for two
    assert len(small._rgb_cache) == 2 and small._rgb_cache_used == 2 * frame_bytes
    assert torch.equal(small[0]["color"], TripletDataset(dataset, "night_train", height=32, width=96)[0]["color"])
    with pytest.raises(ValueError, match="cache_bytes"):
        TripletDataset(dataset, "night_train", cache_bytes=-1)
