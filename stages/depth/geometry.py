"""Camera geometry for view synthesis: back-projection, projection, warping, rigid poses.

Conventions (the project's, used by every caller):

* Camera axes x right, y down, z forward (OpenCV). Depth is the camera-frame z of a pixel's
  point, in metres (not the ray length).
* Intrinsics K (B, 3, 3) (or (3, 3), broadcast over the batch) map camera coordinates to pixel
  coordinates whose *integer values are pixel centres*: pixel (u=0, v=0) is the centre of the
  top-left pixel, and the image covers u in [-0.5, W - 0.5].
* Poses are (B, 4, 4) rigid transforms ``T_target_to_source``: a point in the target camera
  frame maps to the source camera frame as ``p_src = T @ p_tgt`` (homogeneous).
* Sampling uses ``grid_sample(..., align_corners=False)``, whose normalised coordinate -1 is the
  *left edge* of the image, so a pixel coordinate u maps to ``u_norm = (2u + 1) / W - 1``.
  (The STEPS/RNW release divides by ``W - 1`` instead while sampling with
  ``align_corners=False``, a half-pixel-scale mismatch; we use the consistent mapping.)
* Under autocast (``engine.amp``) every function here computes in float32 with autocast off
  (:func:`float32_geometry`): autocast would run their matmuls in bfloat16, whose 8-bit mantissa
  puts a projected pixel coordinate near u = 300 on a grid of 2 pixels (up to 2.6 px of error at
  96x320, 0.17 px on average), and the photometric loss then trains nothing
  (docs/performance.md#against-the-authors-release). Half-precision tensor arguments are cast to float32 first.

Example (identity pose reproduces the source):
    >>> depth = torch.full((1, 1, 4, 6), 5.0)
    >>> K = torch.tensor([[[4.0, 0, 2.5], [0, 4.0, 1.5], [0, 0, 1]]])
    >>> src = torch.rand(1, 3, 4, 6)
    >>> warped, valid = warp(src, depth, torch.eye(4)[None], K)
    >>> bool(torch.allclose(warped, src, atol=1e-5)), bool(valid.all())
    (True, True)
"""
from __future__ import annotations

import functools
from typing import Callable, Literal, TypeVar

import torch
import torch.nn.functional as F
from kornia.geometry import create_meshgrid
from kornia.geometry.camera import project_points
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from kornia.geometry.linalg import compose_transformations, inverse_transformation, transform_points

# Points closer than this (metres, camera z) count as behind the camera.
MIN_Z = 1e-3

_HALF = (torch.float16, torch.bfloat16)
_F = TypeVar("_F", bound=Callable)


def float32_geometry(fn: _F) -> _F:
    """Run ``fn`` in float32 when autocast is on: autocast off inside, half-precision tensor
    arguments cast to float32 (outside autocast, ``fn`` is called as it is: float32 runs are
    unchanged bit for bit). Gradients flow back through the casts to the half-precision inputs."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        device = next((a.device.type for a in (*args, *kwargs.values()) if isinstance(a, torch.Tensor)), "cpu")
        if not torch.is_autocast_enabled(device):
            return fn(*args, **kwargs)

        def full(a):
            return a.float() if isinstance(a, torch.Tensor) and a.dtype in _HALF else a

        with torch.autocast(device_type=device, enabled=False):
            return fn(*map(full, args), **{k: full(v) for k, v in kwargs.items()})
    return wrapper  # type: ignore[return-value]


def batched_matrix(M: torch.Tensor, batch: int, shape: tuple[int, int], name: str) -> torch.Tensor:
    """Return M as (batch, *shape), broadcasting an unbatched or batch-1 matrix."""
    if M.dim() == 2:
        M = M.unsqueeze(0)
    if M.dim() != 3 or tuple(M.shape[-2:]) != shape:
        raise ValueError(f"{name} must be {shape} or (B, {shape[0]}, {shape[1]}), got {tuple(M.shape)}")
    if M.shape[0] not in (1, batch):
        raise ValueError(f"{name} has batch {M.shape[0]} but the images have batch {batch}")
    return M.expand(batch, *shape)


def full_size_intrinsics(K: torch.Tensor) -> torch.Tensor:
    """The intrinsics at the frame's own size: scale 0 of a dataset batch's per-scale K
    (B, S, 3, 3), or K itself when it is already (B, 3, 3) or (3, 3)."""
    return K[:, 0] if K.dim() == 4 else K


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Integer pixel-centre coordinates, (1, H, W, 2) holding (u, v) = (column, row)."""
    return create_meshgrid(height, width, normalized_coordinates=False, device=device, dtype=dtype)


@float32_geometry
def backproject(depth: torch.Tensor, inv_K: torch.Tensor) -> torch.Tensor:
    """Lift every pixel to a 3-D point in its camera frame.

    Args:
        depth: (B, 1, H, W) camera-frame z, metres.
        inv_K: (B, 3, 3) or (3, 3) inverse intrinsics (pixels -> normalised camera rays).

    Returns:
        (B, 3, H, W) points (x, y, z) in metres, with z equal to ``depth``.
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be (B, 1, H, W), got {tuple(depth.shape)}")
    b, _, h, w = depth.shape
    inv_K = batched_matrix(inv_K.to(depth.dtype), b, (3, 3), "inv_K")
    uv = pixel_grid(h, w, depth.device, depth.dtype).reshape(1, h * w, 2)
    uv1 = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)  # (1, N, 3)
    rays = torch.matmul(uv1, inv_K.transpose(1, 2))  # (B, N, 3): rows are inv_K @ [u, v, 1]
    points = rays.transpose(1, 2).reshape(b, 3, h, w)
    return points * depth


@float32_geometry
def project(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor | None = None,
            return_depth: bool = False):
    """Move points by T and project them with K.

    Args:
        points: (B, 3, H, W) points in the target camera frame, metres.
        K: (B, 3, 3) or (3, 3) intrinsics of the camera being projected into.
        T: (B, 4, 4) or (4, 4) ``T_target_to_source``; ``None`` means identity.
        return_depth: also return the camera-frame z after the move.

    Returns:
        (B, H, W, 2) pixel coordinates (u, v) in the source image (integer = pixel centre);
        with ``return_depth`` also (B, 1, H, W) z in the source frame (metres; <= 0 behind the
        camera, where the pixel coordinates are meaningless).
    """
    if points.dim() != 4 or points.shape[1] != 3:
        raise ValueError(f"points must be (B, 3, H, W), got {tuple(points.shape)}")
    b, _, h, w = points.shape
    K = batched_matrix(K.to(points.dtype), b, (3, 3), "K")
    pts = points.reshape(b, 3, h * w).transpose(1, 2)  # (B, N, 3)
    if T is not None:
        T = batched_matrix(T.to(points.dtype), b, (4, 4), "T")
        pts = transform_points(T, pts)
    uv = project_points(pts, K[:, None])  # (B, N, 2)
    uv = uv.reshape(b, h, w, 2)
    if return_depth:
        return uv, pts[..., 2].reshape(b, 1, h, w)
    return uv


def pixels_to_grid(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates (B, H', W', 2) of an image of size (height, width) to grid_sample's
    normalised coordinates for ``align_corners=False``: ``(2u + 1) / W - 1``."""
    scale = uv.new_tensor([2.0 / width, 2.0 / height])
    return (uv + 0.5) * scale - 1.0


@float32_geometry
def warp(src: torch.Tensor, depth_tgt: torch.Tensor, T_target_to_source: torch.Tensor,
         K: torch.Tensor, padding: Literal["border", "zeros", "reflection"] = "border",
         inv_K: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise the target view from a source image (inverse warping).

    Each target pixel is lifted with its depth, moved into the source camera and sampled
    there bilinearly.

    Args:
        src: (B, C, H, W) source image (any values, e.g. RGB in [0, 1]).
        depth_tgt: (B, 1, H, W) target depth, metres.
        T_target_to_source: (B, 4, 4) pose, ``p_src = T @ p_tgt``.
        K: (B, 3, 3) or (3, 3) intrinsics at this resolution (both views share them).
        padding: grid_sample padding for samples outside the source (the release: "border").
        inv_K: optional precomputed inverse of K.

    Returns:
        ``(warped, valid)``: (B, C, H, W) the source resampled into the target view, and
        (B, 1, H, W) float in {0, 1}: 1 where the point is in front of the source camera and
        projects inside the source image.
    """
    if src.dim() != 4 or depth_tgt.dim() != 4 or src.shape[-2:] != depth_tgt.shape[-2:]:
        raise ValueError(
            f"src (B, C, H, W) and depth_tgt (B, 1, H, W) must share H, W; got "
            f"{tuple(src.shape)} and {tuple(depth_tgt.shape)}"
        )
    if padding not in ("border", "zeros", "reflection"):
        raise ValueError(f"padding must be 'border', 'zeros' or 'reflection', got {padding!r}")
    h, w = src.shape[-2:]
    if inv_K is None:
        inv_K = torch.linalg.inv(K.to(depth_tgt.dtype))
    points = backproject(depth_tgt, inv_K)
    uv, z = project(points, K, T_target_to_source, return_depth=True)
    grid = pixels_to_grid(uv, h, w)
    warped = F.grid_sample(src, grid.to(src.dtype), mode="bilinear", padding_mode=padding,
                           align_corners=False)
    inside = (grid.abs() <= 1.0).all(dim=-1, keepdim=True).permute(0, 3, 1, 2)
    valid = (inside & (z > MIN_Z)).to(src.dtype)
    return warped, valid


def stride_grid_factor(full: tuple[int, int], coarse: tuple[int, int]) -> int:
    """The integer factor f with ``full == f * coarse`` in both dimensions (ValueError otherwise)."""
    f = full[0] // coarse[0]
    if f < 1 or full[0] != f * coarse[0] or full[1] != f * coarse[1]:
        raise ValueError(f"size {tuple(full)} is not an integer multiple of {tuple(coarse)}")
    return f


def stride_grid_downsample(x: torch.Tensor, factor: int, mode: Literal["box", "nearest"] = "box") -> torch.Tensor:
    """Downsample (B, C, H, W) by ``factor`` onto the *stride grid*: output pixel u sits over input
    pixel ``factor * u`` (not over ``factor * u + (factor - 1) / 2`` as area resizing puts it).

    This is where a stride-``factor`` conv (odd kernel, padding kernel // 2) of the depth net puts
    its outputs, so the frames, the intrinsics (:func:`stride_grid_intrinsics`) and the net's
    coarse disparity describe the same points. "box" averages the odd (factor + 1)^2 window
    centred there (borders average only the pixels inside); "nearest" picks that pixel (masks).

    Returns (B, C, H / factor, W / factor); H and W must be multiples of ``factor``.
    """
    if factor == 1:
        return x
    h, w = x.shape[-2:]
    if h % factor or w % factor:
        raise ValueError(f"stride_grid_downsample: size {(h, w)} is not a multiple of {factor}")
    if mode == "nearest":
        return x[..., ::factor, ::factor]
    if mode != "box":
        raise ValueError(f"stride_grid_downsample: mode must be 'box' or 'nearest', got {mode!r}")
    return F.avg_pool2d(x, kernel_size=factor + 1, stride=factor, padding=factor // 2, count_include_pad=False)


def stride_grid_intrinsics(K: torch.Tensor, factor: int) -> torch.Tensor:
    """Intrinsics (..., 3, 3) of the frames of :func:`stride_grid_downsample`: pixel u of the
    coarse grid is pixel ``factor * u`` of the full one, so the first two rows divide by
    ``factor`` (fx, skew, cx, fy, cy; no half-pixel shift)."""
    out = K.clone()
    out[..., :2, :] = out[..., :2, :] / factor
    return out


@float32_geometry
def compose(T_ab: torch.Tensor, T_bc: torch.Tensor) -> torch.Tensor:
    """Chain rigid transforms: (B, 4, 4) ``T_ab @ T_bc`` (first T_bc, then T_ab)."""
    return compose_transformations(T_ab, T_bc)


@float32_geometry
def invert(T: torch.Tensor) -> torch.Tensor:
    """Inverse of a rigid transform (B, 4, 4) or (4, 4): [R^T, -R^T t]."""
    return inverse_transformation(T)


@float32_geometry
def pose_from_axis_angle(axisangle: torch.Tensor, translation: torch.Tensor,
                         invert_pose: bool = False) -> torch.Tensor:
    """Rigid transform from an axis-angle rotation and a translation.

    Args:
        axisangle: (B, 3) (or any (B, ..., 3) with one vector per item) rotation vector,
            radians; rotation R = exp([axisangle]x) (kornia's Rodrigues).
        translation: (B, 3) (same layout) translation t, metres.
        invert_pose: return the inverse of [R | t].

    Returns:
        (B, 4, 4) ``[R | t]`` (points map as ``R p + t``), or its inverse.
    """
    aa = axisangle.reshape(axisangle.shape[0], -1)
    t = translation.reshape(translation.shape[0], -1)
    if aa.shape[1] != 3 or t.shape != aa.shape:
        raise ValueError(
            f"axisangle and translation must hold one 3-vector per item, got "
            f"{tuple(axisangle.shape)} and {tuple(translation.shape)}"
        )
    R = axis_angle_to_rotation_matrix(aa)
    top = torch.cat([R, t.unsqueeze(-1)], dim=-1)  # (B, 3, 4)
    bottom = top.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(aa.shape[0], 1, 4)
    T = torch.cat([top, bottom], dim=1)
    return invert(T) if invert_pose else T
