"""SynthNight renderer: geometry ground truth is consistent with the images (a day triplet
warps into its target with the GT depth and pose), moving objects move, textures stay glued
to the world, the LiDAR agrees with the dense depth, rendering is deterministic."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from kornia.geometry.camera import project_points, unproject_points
from kornia.geometry.linalg import transform_points

from stages.datasets.synthnight import camera, looks, raycast, world
from stages.datasets.synthnight.lidar import LidarSpec
from stages.datasets.synthnight.sequence import SequenceJob, build_renderer
from stages.datasets.synthnight.textures import fbm, hash01, stripe_coverage, value_noise

H, W = 48, 160


def _job(condition="day", look="", index=0, frames=12, height=H, width=W, seed=0):
    return SequenceJob(name="t", split="day_train", split_code=1, index=index, seed=seed, condition=condition,
                       look=look, frames=frames, height=height, width=width, fps=10.0, speed_mps=(6.0, 11.0),
                       curvature_max=1 / 150, with_day=False, max_depth_m=250.0, lidar_beams=32,
                       lidar_azimuth_step_deg=0.3)


def _frame(renderer, i, condition="day", look=None, seed=0):
    return renderer.render(i, condition, look, looks.DAY, np.random.default_rng([seed, i]))


def _warp(src, depth_t, T, K):
    """Warp source image (1, 3, H, W) into the target with target depth (1, 1, H, W) and
    T_target_to_source (4, 4), K (3, 3): returns warped image, source pixel coords, z in source."""
    h, w = depth_t.shape[-2:]
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    uv = torch.stack([u, v], -1).reshape(1, -1, 2)
    pts = unproject_points(uv, depth_t.reshape(1, -1, 1), K[None])
    pts_s = transform_points(T[None], pts)
    uv_s = project_points(pts_s, K[None])
    grid = torch.stack([(2 * uv_s[..., 0] + 1) / w - 1, (2 * uv_s[..., 1] + 1) / h - 1], -1).reshape(1, h, w, 2)
    warped = F.grid_sample(src, grid.to(src.dtype), mode="bilinear", padding_mode="border", align_corners=False)
    return warped, uv_s.reshape(h, w, 2), pts_s[..., 2].reshape(h, w)


def _photometric_errors():
    """Mean abs error of warping frames t-1 and t+1 into t with the GT geometry and with
    wrong geometry, over static, visible, non-occluded pixels. Each wrong hypothesis is
    compared with the GT on the pixels where the two predict correspondences at least one
    pixel apart (elsewhere both are equally right: far facades carry no parallax)."""
    renderer = build_renderer(_job())
    K = torch.from_numpy(renderer.K)
    t = 6
    frames = {i: _frame(renderer, i) for i in (t - 1, t, t + 1)}
    tgt = torch.from_numpy(frames[t].rgb.astype(np.float64) / 255).permute(2, 0, 1)[None]
    depth = torch.from_numpy(frames[t].depth.astype(np.float64))[None, None]
    out = {"gt": [], "zero_translation": [], "reversed": [], "constant_depth": []}
    for s in (t - 1, t + 1):
        src = torch.from_numpy(frames[s].rgb.astype(np.float64) / 255).permute(2, 0, 1)[None]
        T = torch.from_numpy(np.linalg.inv(frames[s].pose) @ frames[t].pose)
        d = depth.clamp(min=1e-3)
        warped, uv_s, z_s = _warp(src, d, T, K)
        # static, valid depth, in view of the source, not occluded there
        src_depth = torch.from_numpy(frames[s].depth.astype(np.float64))
        col = uv_s[..., 0].round().long().clamp(0, W - 1)
        row = uv_s[..., 1].round().long().clamp(0, H - 1)
        inside = (uv_s[..., 0] > 0) & (uv_s[..., 0] < W - 1) & (uv_s[..., 1] > 0) & (uv_s[..., 1] < H - 1)
        d_src = src_depth[row, col]
        visible = (d_src > 0) & ((z_s - d_src).abs() < 0.03 * d_src + 0.1)
        # bilinear sampling next to a depth edge of the source mixes two surfaces: such
        # pixels are half occluded, leave them out too
        pad = F.pad(src_depth[None, None], (1, 1, 1, 1), mode="replicate")
        lo = -F.max_pool2d(-pad, 3, 1)[0, 0]
        hi = F.max_pool2d(pad, 3, 1)[0, 0]
        visible &= ((hi - lo) < 0.1 * lo)[row, col] & (lo[row, col] > 0)
        static = torch.from_numpy((frames[t].moving == 0) & (frames[s].moving[row.numpy(), col.numpy()] == 0))
        mask = (depth[0, 0] > 0) & inside & visible & static
        assert mask.float().mean() > 0.3, "too few pixels to judge"
        err_gt = (warped - tgt).abs().mean(1)[0]
        out["gt"].append(float(err_gt[mask].mean()))
        T0 = T.clone()
        T0[:3, 3] = 0
        wrong = {"zero_translation": (T0, d), "reversed": (torch.linalg.inv(T), d),
                 "constant_depth": (T, torch.full_like(d, float(d[depth > 0].mean())))}
        for name, (Tw, dw) in wrong.items():
            w_, uv_w, _ = _warp(src, dw, Tw, K)
            differs = mask & ((uv_w - uv_s).norm(dim=-1) >= 1.0)
            assert differs.float().mean() > 0.05, name
            err_w = (w_ - tgt).abs().mean(1)[0]
            out[name].append((float(err_gt[differs].mean()), float(err_w[differs].mean())))
    res = {"gt": float(np.mean(out["gt"]))}
    for name in ("zero_translation", "reversed", "constant_depth"):
        res[name] = tuple(float(np.mean([p[i] for p in out[name]])) for i in (0, 1))
    return res


def test_day_triplet_warps_into_target_with_gt_geometry():
    e = _photometric_errors()
    assert e["gt"] < 0.03, e
    for wrong in ("zero_translation", "reversed", "constant_depth"):
        gt_err, wrong_err = e[wrong]
        assert gt_err < 0.5 * wrong_err, (wrong, e)


def test_frame_shapes_dtypes_and_depth_semantics():
    renderer = build_renderer(_job())
    f = _frame(renderer, 3)
    assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (H, W) and f.depth.dtype == np.float32
    assert f.regions.dtype == np.uint8 and set(np.unique(f.regions)) <= {0, 1, 2}
    assert f.moving.dtype == np.uint8 and set(np.unique(f.moving)) <= {0, 1}
    assert f.lidar.shape == (H, W) and f.lidar.dtype == np.float32
    # depth is 0 exactly where rays meet nothing (sky); the bottom row sees the road in front
    gb = renderer.geometry(3)
    assert np.array_equal(f.depth == 0, ~gb.hit | (gb.t > renderer.max_depth_m))
    cam_h = world.CAMERA_HEIGHT_M
    # bottom-row centre pixel hits the road (z = 0) at depth ~ h * fy / (v - cy), up to pitch wobble
    v = H - 1
    expected = cam_h * renderer.K[1, 1] / (v - renderer.K[1, 2])
    assert abs(f.depth[v, W // 2] - expected) < 0.08 * expected
    # the pose is a rigid camera-to-world with the camera 1.5 m above the road, looking level
    R = f.pose[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert abs(np.linalg.det(R) - 1) < 1e-9
    assert abs(f.pose[2, 3] - cam_h) < 1e-9
    assert abs(R[2, 2]) < 0.02  # optical axis nearly horizontal (world z up)


def test_ray_parameter_is_depth_for_camera_rays():
    K = camera.intrinsics(H, W)
    rays = camera.pixel_rays(K, H, W)
    np.testing.assert_allclose(rays[..., 2], 1.0)
    # projecting the ray back gives its pixel centre
    u = K[0, 0] * rays[..., 0] / rays[..., 2] + K[0, 2]
    v = K[1, 1] * rays[..., 1] / rays[..., 2] + K[1, 2]
    np.testing.assert_allclose(u, np.arange(W)[None].repeat(H, 0), atol=1e-9)
    np.testing.assert_allclose(v, np.arange(H)[:, None].repeat(W, 1), atol=1e-9)


def test_box_intersection_known_values():
    # a 2 x 2 x 2 box centred 10 m ahead (world y), camera ray straight along +y at its height
    geom = {"centre": np.array([[0.0, 10.0, 1.0]]), "yaw": np.zeros(1), "half": np.ones((1, 3)),
            "kind": np.array([world.BOX])}
    dirs = tuple(np.array([[c]], dtype=np.float32) for c in (0.0, 1.0, 0.0))
    t, idx = raycast.cast_primitives(np.array([0.0, 0.0, 1.0]), dirs, geom, np.array([0]), np.eye(4),
                                     lambda c: np.array([[0, 1, 0, 1]]), np.full((1, 1), np.inf, np.float32),
                                     occlusion_cull=False)
    assert idx[0, 0] == 0 and t[0, 0] == pytest.approx(9.0)
    # rotated by 45 degrees the nearest point is the edge at 10 - sqrt(2)
    geom["yaw"] = np.array([np.pi / 4])
    t, _ = raycast.cast_primitives(np.array([0.0, 0.0, 1.0]), dirs, geom, np.array([0]), np.eye(4),
                                   lambda c: np.array([[0, 1, 0, 1]]), np.full((1, 1), np.inf, np.float32),
                                   occlusion_cull=False)
    assert t[0, 0] == pytest.approx(10 - np.sqrt(2), abs=1e-4)


def test_road_coordinates_round_trip_on_a_curve():
    road = world.Road(curvature=1 / 120, lane_width=3.3, lanes=1, parking=2.2, sidewalk=3.0)
    s = np.array([0.0, 10.0, 55.0, 140.0])
    l = np.array([0.0, -4.0, 2.5, 7.0])
    x, y = road.to_world(s, l)
    s2, l2 = road.to_road(x, y)
    np.testing.assert_allclose(s2, s, atol=1e-9)
    np.testing.assert_allclose(l2, l, atol=1e-9)
    # distance between two centre-line points equals the chord of the arc
    x0, y0 = road.to_world(0.0, 0.0)
    x1, y1 = road.to_world(60.0, 0.0)
    assert np.hypot(x1 - x0, y1 - y0) == pytest.approx(2 * 120 * np.sin(60 / 240), rel=1e-9)


def test_moving_objects_move():
    # find a sequence with moving cars in view (most have some), check the mask moves
    for index in range(6):
        renderer = build_renderer(_job(index=index, frames=20))
        masks = [renderer.geometry(i).moving_map for i in (2, 8)]
        if masks[0].sum() > 20 and masks[1].sum() > 20:
            break
    else:
        pytest.fail("no sequence with moving cars in view")
    inter = (masks[0] & masks[1]).sum()
    union = (masks[0] | masks[1]).sum()
    assert inter / union < 0.7, "moving-object mask should change between frames"
    # and the moving mask covers car materials only
    gb = renderer.geometry(8)
    mat = gb.material.reshape(H, W)
    assert set(np.unique(mat[gb.moving_map])) <= {world.CAR, world.CABIN}


def test_static_texture_is_attached_to_the_world():
    # the same world point seen from two frames has the same day albedo
    renderer = build_renderer(_job())
    from stages.datasets.synthnight import shading

    gb0, gb1 = renderer.geometry(4), renderer.geometry(5)
    s0, s1 = shading.surfaces(gb0, renderer.world), shading.surfaces(gb1, renderer.world)
    # a road pixel of frame 5 and the pixel of frame 4 that sees the same point
    road = np.flatnonzero((gb1.material == world.ROAD) & ~gb1.moving_map.ravel())
    p = gb1.point[:, road].T.astype(np.float64)
    w2c = np.linalg.inv(gb0.pose)
    pc = p @ w2c[:3, :3].T + w2c[:3, 3]
    u = renderer.K[0, 0] * pc[:, 0] / pc[:, 2] + renderer.K[0, 2]
    v = renderer.K[1, 1] * pc[:, 1] / pc[:, 2] + renderer.K[1, 2]
    col, row = np.rint(u).astype(int), np.rint(v).astype(int)
    ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    # keep points that land almost exactly on a pixel centre of frame 4
    ok &= (np.abs(u - np.rint(u)) < 0.1) & (np.abs(v - np.rint(v)) < 0.1)
    j = row[ok] * W + col[ok]
    same = gb0.material[j] == world.ROAD
    a0 = s0.albedo[j[same]]
    a1 = s1.albedo[road[ok][same]]
    assert len(a0) > 20
    assert np.median(np.abs(a0 - a1)) < 0.02
    # whereas shuffled pixels differ clearly
    assert np.median(np.abs(a0 - np.roll(a1, 7, axis=0))) > 1.5 * np.median(np.abs(a0 - a1))


def test_lidar_agrees_with_dense_depth_and_is_sparse():
    renderer = build_renderer(_job(height=96, width=320))
    f = _frame(renderer, 3)
    hit = f.lidar > 0
    assert 0.03 < hit.mean() < 0.4
    rel = np.abs(f.lidar[hit] - f.depth[hit]) / f.depth[hit]
    assert np.median(rel) < 0.02
    assert f.lidar.max() <= LidarSpec().max_range_m + 1.0
    # scan lines: returns come in rows; most image rows near the horizon get some
    rows = hit.any(axis=1)
    assert rows.sum() >= 15


def test_rendering_is_deterministic():
    a = _frame(build_renderer(_job(condition="night", look="robotcar")), 2, "night", looks.ROBOTCAR)
    b = _frame(build_renderer(_job(condition="night", look="robotcar")), 2, "night", looks.ROBOTCAR)
    for name in ("rgb", "depth", "regions", "moving", "lidar"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    c = _frame(build_renderer(_job(condition="night", look="robotcar", seed=1)), 2, "night", looks.ROBOTCAR)
    assert not np.array_equal(a.depth, c.depth)


def test_texture_functions_known_values_and_band_limit():
    x = np.linspace(0, 40, 2000)
    # values in range and deterministic
    n = value_noise(x, x * 0.5, 3)
    assert n.min() >= 0 and n.max() <= 1 and np.array_equal(n, value_noise(x, x * 0.5, 3))
    assert not np.array_equal(n, value_noise(x, x * 0.5, 4))
    h = hash01(np.arange(1000), 0, 1)
    assert 0.45 < h.mean() < 0.55 and h.min() >= 0 and h.max() < 1
    # a pixel wider than the finest octaves sees a smoother pattern, not an aliased one
    fine = fbm(x, 0 * x, np.full_like(x, 0.01, dtype=np.float32), 1, 4.0, 4)
    coarse = fbm(x, 0 * x, np.full_like(x, 1.0, dtype=np.float32), 1, 4.0, 4)
    assert np.abs(np.diff(coarse)).mean() < 0.3 * np.abs(np.diff(fine)).mean()
    # stripe coverage is exact for a fully resolved stripe and averages under a wide pixel
    assert stripe_coverage(np.array([0.0, 0.2]), 0.1, np.array([1e-3, 1e-3])).tolist() == [1.0, 0.0]
    assert stripe_coverage(np.array([0.0]), 0.1, np.array([1.0]))[0] == pytest.approx(0.2)
    assert stripe_coverage(np.array([0.5]), 0.1, np.array([0.4]))[0] == pytest.approx(0.0)
    assert stripe_coverage(np.array([0.15]), 0.1, np.array([0.2]))[0] == pytest.approx(0.25)
