"""Analytic ray casting of the street: ground (road, kerb, sidewalk), yaw-oriented boxes,
vertical cylinders and spheres, with a z-buffer.

Rays come as a 2-D grid (an image's pixels, or a LiDAR's beams x azimuths) sharing one
origin. Each primitive is intersected only with the rays of its conservative footprint on
the grid (a sub-rectangle found by a ``cull`` function from the primitive's bounding-box
corners), so the cost follows the primitives' screen area rather than pixels x primitives.

Ray parameter ``t``: the hit point is ``origin + t * dir``. For camera rays with
``dir = R @ K^-1 [u, v, 1]`` the camera-frame z of the hit equals ``t``, i.e. ``t`` is the
depth; for unit LiDAR rays ``t`` is the range.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from .world import BOX, CYLINDER, KERB, ROAD, SIDEWALK, SKY, Road

NEAR = 0.05  # metres: hits closer than this along the ray are ignored

# the 12 edges of a box given corners indexed by bits (a, b, c) of the corner number
_CORNER_SIGNS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.float64) * 2 - 1
_EDGES = np.array([(i, i | (1 << k)) for i in range(8) for k in range(3) if not i & (1 << k)])


def prim_axes(yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World unit vectors of a primitive's local 'along' and 'across' axes, each (N, 3)."""
    sy, cy = np.sin(yaw), np.cos(yaw)
    zeros = np.zeros_like(yaw)
    return np.stack([sy, cy, zeros], axis=-1), np.stack([cy, -sy, zeros], axis=-1)


def box_corners(centre: np.ndarray, yaw: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(N, 8, 3) world corners of yaw-oriented boxes (also bounds cylinders and spheres)."""
    a, b = prim_axes(yaw)
    sc = _CORNER_SIGNS[None] * half[:, None, :]
    return (centre[:, None, :] + sc[..., 0:1] * a[:, None, :] + sc[..., 1:2] * b[:, None, :]
            + sc[..., 2:3] * np.array([0.0, 0.0, 1.0]))


def pinhole_cull(K: np.ndarray, height: int, width: int, margin: int = 1) -> Callable:
    """Cull function for a pinhole camera: camera-frame corners (N, 8, 3) -> (N, 4) int
    [row0, row1, col0, col1) rectangles (empty when row0 >= row1 or col0 >= col1).

    The box is clipped against the near plane first so boxes reaching behind the camera
    (a facade beside it) still get an exact rectangle.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    def cull(corners: np.ndarray) -> np.ndarray:
        z = corners[..., 2]
        front = z > NEAR
        p, q = corners[:, _EDGES[:, 0]], corners[:, _EDGES[:, 1]]
        zp, zq = p[..., 2], q[..., 2]
        cross = (zp - NEAR) * (zq - NEAR) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(cross, (NEAR - zp) / (zq - zp), 0.0)
        xing = p + f[..., None] * (q - p)
        pts = np.concatenate([corners, xing], axis=1)
        ok = np.concatenate([front, cross], axis=1)
        zz = np.where(ok, np.maximum(pts[..., 2], NEAR), 1.0)
        u = np.where(ok, fx * pts[..., 0] / zz + cx, np.nan)
        v = np.where(ok, fy * pts[..., 1] / zz + cy, np.nan)
        out = np.zeros((len(corners), 4), dtype=np.int64)
        any_ok = ok.any(axis=1)
        if any_ok.any():
            with np.errstate(invalid="ignore"):
                umin = np.nanmin(u[any_ok], axis=1)
                umax = np.nanmax(u[any_ok], axis=1)
                vmin = np.nanmin(v[any_ok], axis=1)
                vmax = np.nanmax(v[any_ok], axis=1)
            big = 1e6
            out[any_ok, 0] = np.clip(np.floor(np.clip(vmin, -big, big)) - margin + 1, 0, height)
            out[any_ok, 1] = np.clip(np.floor(np.clip(vmax, -big, big)) + margin + 1, 0, height)
            out[any_ok, 2] = np.clip(np.floor(np.clip(umin, -big, big)) - margin + 1, 0, width)
            out[any_ok, 3] = np.clip(np.floor(np.clip(umax, -big, big)) + margin + 1, 0, width)
        return out

    return cull


def azimuth_cull(azimuths: np.ndarray, n_rows: int, margin: int = 2) -> Callable:
    """Cull function for a scanning LiDAR whose grid columns are the (ascending) azimuths
    ``azimuths`` (radians, positive to the right of the sensor's z axis): restricts columns
    by the corners' azimuths and keeps every row (elevation along a segment is not monotonic)."""
    n_cols = len(azimuths)

    def cull(corners: np.ndarray) -> np.ndarray:
        z = corners[..., 2]
        az = np.arctan2(corners[..., 0], z)
        ahead = (z > 0.1).all(axis=1)
        c0 = np.searchsorted(azimuths, az.min(axis=1)) - margin
        c1 = np.searchsorted(azimuths, az.max(axis=1)) + margin
        out = np.zeros((len(corners), 4), dtype=np.int64)
        out[:, 1] = n_rows
        out[:, 2] = np.where(ahead, np.clip(c0, 0, n_cols), 0)
        out[:, 3] = np.where(ahead, np.clip(c1, 0, n_cols), n_cols)
        # boxes entirely behind the sensor never return
        behind = (z < -0.1).all(axis=1)
        out[behind, 3] = 0
        return out

    return cull


def _hit_box(o, dx, dy, dz, c, yaw, half):
    sy, cy = np.float32(np.sin(yaw)), np.float32(np.cos(yaw))
    rx, ry, rz = o[0] - c[0], o[1] - c[1], o[2] - c[2]
    oa, ob = np.float32(rx * sy + ry * cy), np.float32(rx * cy - ry * sy)
    da = dx * sy + dy * cy
    db = dx * cy - dy * sy
    tn = None
    tf = None
    # slabs; a direction component of exactly 0 gives +-inf, which the min/max handle
    with np.errstate(divide="ignore", invalid="ignore"):
        for oo, d, h in ((oa, da, half[0]), (ob, db, half[1]), (np.float32(rz), dz, half[2])):
            inv = np.float32(1.0) / d
            t1 = (np.float32(-h) - oo) * inv
            t2 = (np.float32(h) - oo) * inv
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            if tn is None:
                tn, tf = lo, hi
            else:
                np.maximum(tn, lo, out=tn)
                np.minimum(tf, hi, out=tf)
    return np.where((tn <= tf) & (tn > NEAR), tn, np.float32(np.inf))


def _hit_cylinder(o, dx, dy, dz, c, half):
    r, hh = half[0], half[2]
    rx, ry = np.float32(o[0] - c[0]), np.float32(o[1] - c[1])
    A = dx * dx + dy * dy
    B = rx * dx + ry * dy
    C = np.float32(rx * rx + ry * ry - r * r)
    disc = B * B - A * C
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-B - np.sqrt(disc)) / A
    z = np.float32(o[2] - c[2]) + t * dz
    t = np.where((disc >= 0) & (t > NEAR) & (np.abs(z) <= hh), t, np.float32(np.inf))
    top = c[2] + hh
    if o[2] > top:  # looking down on a bollard: its top disc is visible
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = np.float32(top - o[2]) / dz
        px, py = rx + tc * dx, ry + tc * dy
        cap = (dz < 0) & (px * px + py * py <= r * r) & (tc > NEAR)
        t = np.where(cap & (tc < t), tc, t)
    return t


def _hit_sphere(o, dx, dy, dz, c, half):
    r = half[0]
    rx, ry, rz = (np.float32(o[i] - c[i]) for i in range(3))
    A = dx * dx + dy * dy + dz * dz
    B = rx * dx + ry * dy + rz * dz
    C = np.float32(rx * rx + ry * ry + rz * rz - r * r)
    disc = B * B - A * C
    with np.errstate(invalid="ignore"):
        t = (-B - np.sqrt(disc)) / A
    return np.where((disc >= 0) & (t > NEAR), t, np.float32(np.inf))


def cast_primitives(
    origin: np.ndarray,
    dirs: tuple[np.ndarray, np.ndarray, np.ndarray],
    geom: dict,
    select: np.ndarray,
    sensor_from_world: np.ndarray,
    cull: Callable,
    t_init: np.ndarray,
    occlusion_cull: bool = True,
    unit_rays: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of every ray among the selected primitives.

    Args:
        origin: (3,) world ray origin, metres.
        dirs: world ray direction components (dx, dy, dz), each (R, C) float32.
        geom: world geometry from :meth:`World.primitives_at` (``centre``, ``yaw``, ``half``, ``kind``).
        select: (M,) indices of the primitives worth testing (already range-culled).
        sensor_from_world: (4, 4) world -> sensor frame, for the cull function.
        cull: sensor-frame corners (M, 8, 3) -> (M, 4) rectangles, see :func:`pinhole_cull`.
        t_init: (R, C) float32 current z-buffer (e.g. the ground hits); np.inf = nothing yet.
        occlusion_cull: test primitives front to back and shrink each one's rectangle to
            the rays whose current hit is farther than a lower bound of the primitive's ``t``
            (its nearest corner's sensor z, which bounds both depth and range).
        unit_rays: the rays are unit vectors (``t`` is the range), so the distance to the
            primitive's bounding sphere is a tighter lower bound.

    Returns:
        t: (R, C) float32 ray parameter of the nearest hit (np.inf: none), and
        index: (R, C) int32 primitive index (into ``geom``) or -1 where the nearest hit is
        not a primitive.
    """
    t = t_init.astype(np.float32, copy=True)
    index = np.full(t.shape, -1, dtype=np.int32)
    if len(select) == 0:
        return t, index
    centre, yaw, half, kind = geom["centre"][select], geom["yaw"][select], geom["half"][select], geom["kind"][select]
    corners = box_corners(centre, yaw, half)
    cs = corners @ sensor_from_world[:3, :3].T + sensor_from_world[:3, 3]
    rects = cull(cs)
    znear = cs[..., 2].min(axis=1)
    if unit_rays:
        # every point of the box is at least |centre| - |half| from the origin
        dist = np.linalg.norm(cs.mean(axis=1), axis=1) - np.linalg.norm(half, axis=1)
        znear = np.maximum(znear, dist)
    dx, dy, dz = dirs
    live = np.flatnonzero((rects[:, 0] < rects[:, 1]) & (rects[:, 2] < rects[:, 3]))
    if occlusion_cull:
        live = live[np.argsort(znear[live], kind="stable")]
    for j in live:
        r0, r1, c0, c1 = rects[j]
        # the occlusion test costs a few array passes: worth it on large rectangles only
        if occlusion_cull and znear[j] > NEAR and (r1 - r0) * (c1 - c0) > 256:
            behind = t[r0:r1, c0:c1] > znear[j]
            rows = np.flatnonzero(behind.any(axis=1))
            if len(rows) == 0:
                continue
            cols = np.flatnonzero(behind.any(axis=0))
            r0, r1 = r0 + rows[0], r0 + rows[-1] + 1
            c0, c1 = c0 + cols[0], c0 + cols[-1] + 1
        sub = (slice(r0, r1), slice(c0, c1))
        k = kind[j]
        if k == BOX:
            th = _hit_box(origin, dx[sub], dy[sub], dz[sub], centre[j], yaw[j], half[j])
        elif k == CYLINDER:
            th = _hit_cylinder(origin, dx[sub], dy[sub], dz[sub], centre[j], half[j])
        else:
            th = _hit_sphere(origin, dx[sub], dy[sub], dz[sub], centre[j], half[j])
        tv = t[sub]
        closer = th < tv
        if closer.any():
            tv[closer] = th[closer]
            index[sub][closer] = select[j]
    return t, index


def cast_ground(origin: np.ndarray, dirs: tuple[np.ndarray, np.ndarray, np.ndarray], road: Road,
                max_t: float = np.inf) -> dict:
    """Intersect rays with the street surface: road at z = 0 between the kerbs, sidewalk at
    z = kerb_height outside them, and the kerb's vertical face in between.

    Args:
        origin: (3,) world origin, metres (above the sidewalk).
        dirs: world direction components (dx, dy, dz), each (R, C).
        road: the street.
        max_t: rays hitting farther than this count as missing the ground.

    Returns:
        dict with ``t`` (R, C) float32 (np.inf where the ray rises or misses), ``material``
        (R, C) int16 (ROAD, SIDEWALK, KERB, or SKY where missed), ``s``, ``l`` (R, C) road
        coordinates of the hit (0 where missed), ``kerb_face`` (R, C) bool.
    """
    # float32 is ample here: metres within a few hundred of the origin
    f32 = np.float32
    dx, dy, dz = (np.asarray(d, dtype=np.float32) for d in dirs)
    down = dz < f32(-1e-9)
    hw = road.half_width
    kh = road.kerb_height
    safe_dz = np.where(down, dz, f32(-1.0))
    tb = np.where(down, f32(-origin[2]) / safe_dz, f32(0.0))
    ta = np.where(down, f32(kh - origin[2]) / safe_dz, f32(0.0))
    ox, oy = f32(origin[0]), f32(origin[1])
    sa, la = road.to_road(ox + ta * dx, oy + ta * dy)
    sb, lb = road.to_road(ox + tb * dx, oy + tb * dy)
    ala, alb = np.abs(la), np.abs(lb)
    on_walk = ala > hw
    on_road = ~on_walk & (alb <= hw)
    # the kerb face lies between the two plane hits; |l| is close to linear along that short
    # stretch, so interpolating where it reaches the kerb line is accurate to millimetres
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.clip((hw - ala) / (alb - ala), 0.0, 1.0)
    f = np.nan_to_num(f)
    t = np.where(on_walk, ta, np.where(on_road, tb, ta + f * (tb - ta)))
    s = np.where(on_walk, sa, np.where(on_road, sb, sa + f * (sb - sa)))
    l = np.where(on_walk, la, np.where(on_road, lb, np.sign(la + lb) * hw))
    material = np.where(on_walk, SIDEWALK, np.where(on_road, ROAD, KERB)).astype(np.int16)
    # the top of the kerb stone is kerb too
    material[on_walk & (ala < hw + 0.15)] = KERB
    miss = ~down | (t > max_t)
    t = np.where(miss, np.inf, t).astype(np.float32)
    material[miss] = SKY
    s[miss] = 0.0
    l[miss] = 0.0
    return {"t": t, "material": material, "s": s, "l": l, "kerb_face": ~on_walk & ~on_road & ~miss}
