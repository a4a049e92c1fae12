"""Geometry: back-projection, projection, warping (with an analytically rendered plane scene),
rigid-pose helpers."""
import math

import pytest
import torch

from stages.depth.geometry import (
    backproject,
    compose,
    invert,
    pixel_grid,
    pixels_to_grid,
    pose_from_axis_angle,
    project,
    stride_grid_downsample,
    stride_grid_factor,
    stride_grid_intrinsics,
    warp,
)
from stages.depth.losses import photometric_error


def _K(batch=1, fx=50.0, fy=48.0, cx=31.5, cy=23.5, dtype=torch.float32):
    K = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(batch, 3, 3).clone()


def test_backproject_known_values():
    K = _K()
    depth = torch.full((1, 1, 48, 64), 4.0)
    pts = backproject(depth, torch.linalg.inv(K))
    assert pts.shape == (1, 3, 48, 64)
    # pixel (u=0, v=0): x = (0 - cx) z / fx, y = (0 - cy) z / fy
    assert torch.allclose(pts[0, :, 0, 0], torch.tensor([-31.5 * 4 / 50, -23.5 * 4 / 48, 4.0]))
    # z channel is the depth itself
    assert torch.equal(pts[:, 2:], depth)


def test_backproject_project_round_trip():
    K = _K(batch=2)
    depth = torch.rand(2, 1, 6, 9) * 10 + 0.5
    pts = backproject(depth, torch.linalg.inv(K))
    uv, z = project(pts, K, return_depth=True)
    assert uv.shape == (2, 6, 9, 2)
    assert torch.allclose(uv, pixel_grid(6, 9).expand(2, -1, -1, -1), atol=1e-4)
    assert torch.allclose(z, depth, atol=1e-5)


def test_project_moves_points_by_T():
    K = _K()
    pts = torch.tensor([1.0, -0.5, 5.0]).view(1, 3, 1, 1)
    T = torch.eye(4)[None].clone()
    T[0, :3, 3] = torch.tensor([0.0, 0.0, 5.0])  # push 5 m forward: z becomes 10
    uv, z = project(pts, K, T, return_depth=True)
    assert torch.allclose(z.flatten(), torch.tensor([10.0]))
    assert torch.allclose(uv.flatten(), torch.tensor([50 * 1 / 10 + 31.5, 48 * -0.5 / 10 + 23.5]))


def test_pixels_to_grid_pixel_centres():
    # align_corners=False: the centre of pixel 0 is at -1 + 1/W, of pixel W-1 at 1 - 1/W
    uv = torch.tensor([[[[0.0, 0.0], [3.0, 1.0]]]])
    g = pixels_to_grid(uv, height=2, width=4)
    assert torch.allclose(g, torch.tensor([[[[-0.75, -0.5], [0.75, 0.5]]]]))


def test_shape_errors_name_the_argument():
    with pytest.raises(ValueError, match="depth must be"):
        backproject(torch.ones(1, 2, 4, 4), torch.eye(3))
    with pytest.raises(ValueError, match="inv_K"):
        backproject(torch.ones(1, 1, 4, 4), torch.eye(4))
    with pytest.raises(ValueError, match="K has batch 3"):
        project(torch.ones(2, 3, 4, 4), torch.eye(3).expand(3, 3, 3))
    with pytest.raises(ValueError, match="padding"):
        warp(torch.ones(1, 3, 4, 4), torch.ones(1, 1, 4, 4), torch.eye(4)[None], _K(), padding="wrap")


def test_warp_identity_and_integer_shift():
    src = torch.rand(1, 3, 8, 12)
    depth = torch.full((1, 1, 8, 12), 2.0)
    K = _K(fx=10.0, fy=10.0, cx=5.5, cy=3.5)
    warped, valid = warp(src, depth, torch.eye(4)[None], K)
    assert torch.allclose(warped, src, atol=1e-5)
    assert bool(valid.all())
    # translating the camera by -z/fx * 1 px along x shifts the sampled column by one pixel
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = 2.0 / 10.0  # p_src.x = p_tgt.x + 0.2 -> u_src = u_tgt + 1
    warped, valid = warp(src, depth, T, K)
    assert torch.allclose(warped[..., :-1], src[..., 1:], atol=1e-5)
    assert torch.equal(valid[..., -1], torch.zeros_like(valid[..., -1]))  # last column leaves the image
    assert bool(valid[..., :-1].all())


def test_warp_marks_points_behind_the_camera_invalid():
    src = torch.rand(1, 1, 4, 4)
    depth = torch.full((1, 1, 4, 4), 1.0)
    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = -2.0  # everything ends up at z = -1
    _, valid = warp(src, depth, T, _K(fx=4.0, fy=4.0, cx=1.5, cy=1.5))
    assert float(valid.sum()) == 0.0


# --- an analytically rendered scene: a textured, tilted plane seen from two cameras ----------

PLANE_N = torch.tensor([0.0, -0.3, 1.0], dtype=torch.float64)  # n . p = d in the target frame
PLANE_D = 5.0


def _texture(p):
    """Smooth 3-channel texture in [0, 1] of a point's (x, y) on the plane (target frame)."""
    x, y = p[..., 0], p[..., 1]
    return torch.stack([
        0.5 + 0.25 * torch.sin(3.1 * x) * torch.cos(2.3 * y) + 0.2 * torch.sin(1.3 * x + 0.7),
        0.5 + 0.3 * torch.cos(2.7 * x + 1.9 * y),
        0.5 + 0.2 * torch.sin(4.1 * y) + 0.2 * torch.cos(1.7 * x - 0.3 * y),
    ], dim=0).clamp(0, 1)


def _render(K, T_target_to_cam, h, w):
    """Image (3, h, w) and depth (1, h, w) of the plane seen by a camera with pose
    T_target_to_cam (p_cam = R p_tgt + t)."""
    K = K.to(torch.float64)
    R, t = T_target_to_cam[:3, :3].to(torch.float64), T_target_to_cam[:3, 3].to(torch.float64)
    uv = pixel_grid(h, w, dtype=torch.float64)[0]
    rays = torch.cat([uv, torch.ones(h, w, 1, dtype=torch.float64)], -1) @ torch.linalg.inv(K).T  # z = 1
    # p_tgt = R^T (s r - t); n . p_tgt = d  ->  s = (d + n . R^T t) / (n . R^T r)
    nR = PLANE_N @ R.T
    s = (PLANE_D + PLANE_N @ (R.T @ t)) / (rays @ nR)
    p_cam = rays * s[..., None]
    p_tgt = (p_cam - t) @ R
    return _texture(p_tgt).float(), s[None].float()  # depth = z = s since r_z = 1


def test_warp_plane_scene_true_pose_beats_wrong_pose():
    h, w = 48, 64
    K = _K()
    T_true = pose_from_axis_angle(torch.tensor([[0.0, 0.03, 0.0]]), torch.tensor([[0.25, 0.0, -0.3]]))
    tgt, depth = _render(K[0], torch.eye(4), h, w)
    src, _ = _render(K[0], T_true[0], h, w)
    tgt, depth, src = tgt[None], depth[None], src[None]

    def err(T):
        warped, valid = warp(src, depth, T, K)
        pe = photometric_error(warped, tgt)
        return float((pe * valid).sum() / valid.sum()), float(valid.mean())

    e_true, v_true = err(T_true)
    e_wrong_t, _ = err(pose_from_axis_angle(torch.tensor([[0.0, 0.03, 0.0]]), torch.tensor([[0.0, 0.0, -0.3]])))
    e_wrong_r, _ = err(pose_from_axis_angle(torch.tensor([[0.0, -0.02, 0.0]]), torch.tensor([[0.25, 0.0, -0.3]])))
    e_ident = photometric_error(src, tgt).mean().item()
    assert v_true > 0.8
    assert e_true < 0.01  # bilinear interpolation error of a smooth texture only
    assert e_wrong_t > 5 * e_true and e_wrong_r > 5 * e_true and e_ident > 5 * e_true


def test_geometry_runs_in_float32_under_bf16_autocast():
    # autocast would run the matmuls of back-projection and projection in bfloat16: pixel
    # coordinates near u = 300 on a 2-pixel grid (with them, engine.amp trained nothing)
    torch.manual_seed(0)
    b, h, w = 2, 96, 320
    K = _K(b, fx=200.0, fy=200.0, cx=159.5, cy=47.5)
    depth = torch.rand(b, 1, h, w) * 30 + 2
    src = torch.rand(b, 3, h, w)
    T = pose_from_axis_angle(torch.tensor([[0.01, -0.02, 0.005]] * b), torch.tensor([[0.1, 0.0, 0.8]] * b))
    uv = project(backproject(depth, torch.linalg.inv(K)), K, T)
    warped, valid = warp(src, depth, T, K)
    pose_args = (torch.tensor([[0.01, -0.02, 0.005]] * b), torch.tensor([[0.1, 0.0, 0.8]] * b))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        uv_amp = project(backproject(depth, torch.linalg.inv(K)), K, T)
        warped_amp, valid_amp = warp(src, depth, T, K)
        T_amp = pose_from_axis_angle(*pose_args)
        T_half = pose_from_axis_angle(*(a.bfloat16() for a in pose_args))  # a bf16 pose net's output
        composed = compose(T_amp, invert(T_amp))
        depth16 = depth.bfloat16().requires_grad_(True)  # a bf16 depth net's output
        warped16, _ = warp(src, depth16, T, K)
    assert uv_amp.dtype == torch.float32 and torch.allclose(uv_amp, uv, atol=1e-3)
    assert torch.allclose(warped_amp, warped, atol=1e-5) and torch.equal(valid_amp, valid)
    assert T_amp.dtype == T_half.dtype == torch.float32 and torch.allclose(T_amp, T, atol=1e-6)
    assert torch.allclose(composed, torch.eye(4).expand(b, 4, 4), atol=1e-6)
    # the depth's own bf16 rounding (0.4%) stays; the geometry adds none, and the gradient reaches it
    assert warped16.dtype == torch.float32
    warped16.sum().backward()
    assert depth16.grad.dtype == torch.bfloat16 and depth16.grad.abs().sum() > 0


def test_warp_gradcheck():
    torch.manual_seed(1)
    K = _K(fx=6.0, fy=6.0, cx=2.5, cy=2.0, dtype=torch.float64)
    src = torch.rand(1, 2, 5, 6, dtype=torch.float64, requires_grad=True)
    depth = (torch.rand(1, 1, 5, 6, dtype=torch.float64) + 3.0).requires_grad_(True)
    T = pose_from_axis_angle(torch.tensor([[0.01, 0.02, -0.01]], dtype=torch.float64),
                             torch.tensor([[0.113, -0.071, 0.05]], dtype=torch.float64))

    def f(s, d):
        return warp(s, d, T, K)[0]

    assert torch.autograd.gradcheck(f, (src, depth), eps=1e-6, atol=1e-4)


# --- rigid poses ---------------------------------------------------------------------------

def test_pose_from_axis_angle_known_rotation():
    T = pose_from_axis_angle(torch.tensor([[0.0, 0.0, math.pi / 2]]), torch.tensor([[1.0, 2.0, 3.0]]))
    p = T[0] @ torch.tensor([1.0, 0.0, 0.0, 1.0])  # x axis rotates onto y, then translates
    assert torch.allclose(p, torch.tensor([1.0, 3.0, 3.0, 1.0]), atol=1e-6)
    assert torch.allclose(pose_from_axis_angle(torch.zeros(2, 3), torch.zeros(2, 3)), torch.eye(4).expand(2, 4, 4))


def test_pose_invert_and_compose():
    aa, t = torch.tensor([[0.1, -0.2, 0.3]]), torch.tensor([[0.5, 0.1, -1.0]])
    T = pose_from_axis_angle(aa, t)
    Ti = pose_from_axis_angle(aa, t, invert_pose=True)
    assert torch.allclose(Ti, invert(T), atol=1e-6)
    assert torch.allclose(compose(T, Ti), torch.eye(4)[None], atol=1e-6)
    assert torch.allclose(compose(Ti, T), torch.eye(4)[None], atol=1e-6)
    with pytest.raises(ValueError, match="one 3-vector"):
        pose_from_axis_angle(torch.zeros(1, 4), torch.zeros(1, 4))


def test_pose_from_axis_angle_gradcheck_at_zero_and_away():
    for aa in (torch.zeros(1, 3), torch.tensor([[0.2, -0.1, 0.4]])):
        aa = aa.double().requires_grad_(True)
        t = torch.tensor([[0.3, 0.2, -0.1]], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(pose_from_axis_angle, (aa, t))


@pytest.mark.parametrize("factor", [2, 4, 8])
def test_stride_grid_downsample_puts_coarse_pixel_u_over_full_pixel_factor_u(factor):
    # a linear ramp: a box centred on full pixel (factor v, factor u) averages to its value there
    ys, xs = torch.meshgrid(torch.arange(32.0), torch.arange(48.0), indexing="ij")
    ramp = (3.0 * xs + 7.0 * ys)[None, None]
    box = stride_grid_downsample(ramp, factor)
    assert box.shape == (1, 1, 32 // factor, 48 // factor)
    # interior pixels (the border windows are cut by the image edge)
    assert torch.allclose(box[..., 1:, 1:], ramp[..., factor::factor, factor::factor])
    assert torch.equal(stride_grid_downsample(ramp, factor, "nearest"), ramp[..., ::factor, ::factor])
    assert stride_grid_downsample(ramp, 1) is ramp
    with pytest.raises(ValueError, match="not a multiple of"):
        stride_grid_downsample(ramp[..., :30, :], factor if 30 % factor else 4)
    with pytest.raises(ValueError, match="mode"):
        stride_grid_downsample(ramp, factor, "area")


def test_stride_grid_intrinsics_project_to_the_grid_pixel():
    # a point that projects to full pixel (factor u, factor v) projects to coarse pixel (u, v)
    K = torch.tensor([[[40.0, 0.0, 23.5], [0.0, 38.0, 15.5], [0.0, 0.0, 1.0]]])
    factor = 4
    Kc = stride_grid_intrinsics(K, factor)
    points = backproject(torch.full((1, 1, 32, 48), 7.0), torch.linalg.inv(K))
    full = project(points, K)[0, ::factor, ::factor]
    coarse = project(points, Kc)[0, ::factor, ::factor]
    assert torch.allclose(coarse * factor, full, atol=1e-4)
    assert torch.equal(K, stride_grid_intrinsics(K, 1))
    assert stride_grid_factor((32, 48), (8, 12)) == 4
    with pytest.raises(ValueError, match="integer multiple"):
        stride_grid_factor((32, 48), (8, 13))
