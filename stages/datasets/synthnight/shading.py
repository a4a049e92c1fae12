"""Surface appearance (albedo, emitters) and lighting (day sun and sky; night lamps,
headlights, lit windows).

:func:`surfaces` turns a G-buffer (what each pixel hit, where, with which normal and surface
coordinates) into an albedo per pixel plus the emitter masks a night look colours in;
:func:`shade_day` and :func:`shade_night` turn those into linear scene radiance.

Surface coordinates (metres) used by the patterns: ground ``(s, l)`` (road arc length and
lateral offset), box faces ``(u, v)`` (along the face, height above the box bottom), cylinder
``(arc, height)``, sphere ``(arc, height)``. ``params`` of a facade are (floor height, window
spacing, window width, window height); of a car body (length, width, body top, bottom).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import textures as tx
from .world import (BRICK, CABIN, CAR, CROWN, FACADE, KERB, LAMP, PANEL, POLE, ROAD, ROOF, SIDEWALK, SIGN,
                    TRUNK, World)

# faces of a box: 0/1 = -/+ along, 2/3 = -/+ across, 4/5 = bottom/top; 6 cylinder side, 7 cap,
# 8 sphere, 9 ground (kerb face included)
FACE_A0, FACE_A1, FACE_B0, FACE_B1, FACE_C0, FACE_C1, FACE_CYL, FACE_CAP, FACE_SPHERE, FACE_GROUND = range(10)


@dataclass
class Surfaces:
    """Per hit pixel (P rows): ``albedo`` (P, 3) linear RGB; emitter strengths (P,) in [0, 1]
    for lit ``window``, car ``head`` and ``tail`` lights and ``lamp`` heads; ``glass`` (P,)
    share of the pixel that is glass (sky reflections by day)."""

    albedo: np.ndarray
    window: np.ndarray
    head: np.ndarray
    tail: np.ndarray
    lamp: np.ndarray
    glass: np.ndarray


def _grey(n, value):
    return np.full((n, 3), value, dtype=np.float32)


def _periodic(x, period, centre):
    """Signed distance of ``x`` to the nearest of the points ``centre + k * period``."""
    d = x - centre
    return d - period * np.round(d / period)


def _road(s, l, fp, world: World):
    road = world.road
    n = len(s)
    seed = world.seed
    base = 0.11 + 0.03 * tx.hash01(seed, 1, 17)
    grain = (1.0 + 0.8 * tx.fbm(s, l, fp, seed, 4.0, 4)
             + 0.45 * tx.fbm(s, l, fp, seed + 1, 0.25, 3))
    # darker tar patches where low-frequency noise runs high
    patch = np.clip((tx.value_noise(s * 0.12, l * 0.3, seed + 3) - 0.62) * 8.0, 0.0, 1.0)
    grain = np.clip(grain, 0.2, 2.5) * (1.0 - 0.35 * patch)
    a = _grey(n, base) * grain[:, None] * np.array([1.0, 1.0, 1.04], dtype=np.float32)
    lw, hw = road.lane_width, road.half_width
    paint = np.zeros(n, dtype=np.float32)
    if road.lanes == 1:
        dash = tx.stripe_coverage(_periodic(s, 9.0, 0.0), 1.5, fp)
        paint = np.maximum(paint, tx.stripe_coverage(l, 0.06, fp) * dash)
    else:
        paint = np.maximum(paint, tx.stripe_coverage(np.abs(l) - 0.12, 0.06, fp))
        dash = tx.stripe_coverage(_periodic(s, 12.0, 0.0), 2.0, fp)
        paint = np.maximum(paint, tx.stripe_coverage(np.abs(l) - lw, 0.06, fp) * dash)
    edge = road.lanes * lw
    paint = np.maximum(paint, tx.stripe_coverage(np.abs(l) - (edge - 0.15), 0.07, fp))
    if road.parking > 0.0:
        bay = tx.stripe_coverage(_periodic(s, 6.5, 0.0), 0.06, fp) * (np.abs(l) > edge) * (np.abs(l) < hw - 0.3)
        paint = np.maximum(paint, bay)
    wear = 0.75 + 0.25 * tx.fbm(s, l, fp, seed + 2, 3.0, 2)
    paint = paint * np.clip(wear, 0.0, 1.0)
    white = np.array([0.7, 0.7, 0.66], dtype=np.float32)
    return a * (1.0 - paint[:, None]) + white[None, :] * paint[:, None]


def _sidewalk(s, l, fp, world: World):
    n = len(s)
    seed = world.seed + 101
    tile = 0.5
    ts, tl = tx.cells(s, tile), tx.cells(l, tile)
    shade = 0.72 + 0.56 * tx.hash01(ts, tl, seed)
    w = tx.octave_weight(1.0 / tile, fp)
    shade = shade * w + 1.0 * (1.0 - w)
    joints = np.maximum(tx.grid_lines(s, tile, 0.02, fp), tx.grid_lines(l, tile, 0.02, fp))
    grain = 1.0 + 0.5 * tx.fbm(s, l, fp, seed, 5.0, 3) + 0.3 * tx.fbm(s, l, fp, seed + 1, 0.5, 2)
    a = _grey(n, 0.36) * np.array([1.0, 0.97, 0.93], dtype=np.float32) * (shade * grain)[:, None]
    return a * (1.0 - 0.6 * joints[:, None])


def _kerb(u, v, fp, world: World):
    n = len(u)
    grain = 1.0 + 0.35 * tx.fbm(u, v, fp, world.seed + 202, 7.0, 3)
    stones = 0.9 + 0.2 * tx.hash01(tx.cells(u, 1.0), 0, world.seed + 203)
    joints = tx.grid_lines(u, 1.0, 0.015, fp)
    return _grey(n, 0.5) * (grain * stones * (1.0 - 0.5 * joints))[:, None]


def _facade(u, v, fp, face_len, face_h, colour, seed, style, params, face, night=True):
    """Facade wall with a grid of windows. Returns (albedo (n, 3), glass (n,), lit (n,));
    ``lit`` (the lit-window emission mask) is only drawn when ``night``."""
    n = len(u)
    floor_h, spacing, win_w, win_h = params[:, 0], params[:, 1], params[:, 2], params[:, 3]
    # wall pattern
    brick = style == BRICK
    panel = style == PANEL
    wall = np.ones(n, dtype=np.float32)
    if brick.any():
        bu, bv, bf = u[brick], v[brick], fp[brick]
        row = tx.cells(bv, 0.075)
        offset = 0.125 * (row & 1)
        col = tx.cells(bu, 0.25, offset)
        var = 0.6 + 0.8 * tx.hash01(col, row, seed[brick])
        w = tx.octave_weight(1.0 / 0.075, bf)
        var = var * w + (1.0 - w)
        mortar = np.maximum(tx.grid_lines(bv, 0.075, 0.012, bf), tx.grid_lines(bu - offset, 0.25, 0.012, bf))
        wall[brick] = var * (1.0 - mortar) + 1.6 * mortar
    if panel.any():
        pu, pv, pf = u[panel], v[panel], fp[panel]
        jl = np.maximum(tx.grid_lines(pu, spacing[panel], 0.03, pf), tx.grid_lines(pv, floor_h[panel], 0.03, pf))
        pvar = 0.75 + 0.5 * tx.hash01(tx.cells(pu, 1.0) // 3, tx.cells(pv, 1.0), seed[panel])
        wall[panel] = pvar * (1.0 - 0.5 * jl)
    plaster = ~brick & ~panel
    if plaster.any():
        cornice = tx.stripe_coverage(_periodic(v[plaster], floor_h[plaster], 0.0), 0.08, fp[plaster])
        wall[plaster] = 1.0 - 0.25 * cornice
    stain = 1.0 + 0.6 * tx.fbm(u, v, fp, seed, 0.7, 5) + 0.35 * tx.fbm(u, v, fp, seed + 5, 6.0, 2)
    albedo = colour * (wall * stain)[:, None]
    # windows: columns centred on the face, floors from the first floor up
    n_cols = np.floor((face_len - 0.6) / spacing)
    off = 0.5 * (face_len - n_cols * spacing)
    cu = np.floor((u - off) / spacing)
    wx = u - off - (cu + 0.5) * spacing
    fl = np.floor(v / floor_h)
    n_fl = np.floor((face_h - 0.4) / floor_h)
    sill = np.minimum(0.9, 0.5 * (floor_h - win_h))
    wy = v - fl * floor_h - sill - 0.5 * win_h
    shop = (tx.hash01(seed, 7, 7) < 0.45) & (fl == 0)
    ww = np.where(shop, spacing - 0.35, win_w)
    wh = np.where(shop, np.minimum(2.3, floor_h - 0.5), win_h)
    wy = np.where(shop, v - 0.35 - 0.5 * wh, wy)
    valid = (cu >= 0) & (cu < n_cols) & (fl < n_fl) & ((fl >= 1) | shop)
    cov = tx.stripe_coverage(wx, 0.5 * ww, fp) * tx.stripe_coverage(wy, 0.5 * wh, fp) * valid
    frame = (tx.stripe_coverage(wx, 0.5 * ww + 0.07, fp) * tx.stripe_coverage(wy, 0.5 * wh + 0.07, fp)
             * valid - cov).clip(0.0, 1.0)
    win_id = tx.hash01(cu.astype(np.int64) * 31 + face, fl.astype(np.int64), seed)
    glass_col = np.stack([0.06 + 0.08 * win_id, 0.08 + 0.08 * win_id, 0.1 + 0.1 * win_id], axis=1).astype(np.float32)
    frame_col = np.where((seed % 2 == 0)[:, None], 0.7, 0.15).astype(np.float32)
    albedo = albedo * (1.0 - cov - frame)[:, None] + glass_col * cov[:, None] + frame_col * frame[:, None]
    if not night:
        return albedo.astype(np.float32), cov.astype(np.float32), np.zeros(n, np.float32)
    # lit at night: per-window draw against the building's lit share (params carry none, so
    # the share is itself drawn per building), brighter for shops
    lit_share = 0.08 + 0.35 * tx.hash01(seed, 3, 3)
    lit_draw = tx.hash01(cu.astype(np.int64) + 977 * face, fl.astype(np.int64), seed + 11)
    lit = (lit_draw < np.where(shop, 0.7, lit_share)).astype(np.float32)
    level = 0.5 + 0.5 * tx.hash01(cu.astype(np.int64), fl.astype(np.int64), seed + 12)
    # curtains and interiors make lit windows uneven
    inner = np.clip(0.75 + 0.5 * tx.fbm(u, v, fp, seed + 13, 1.5, 2), 0.3, 1.2)
    return albedo.astype(np.float32), cov.astype(np.float32), (cov * lit * level * inner).astype(np.float32)


def surfaces(gb, world: World, night: bool = True) -> Surfaces:
    """Albedo and emitters of every pixel of the G-buffer ``gb`` (see :mod:`.render`);
    ``night=False`` skips the lit-window pattern (day frames do not use the emitters)."""
    P = len(gb.material)
    albedo = np.zeros((P, 3), dtype=np.float32)
    z = np.zeros(P, dtype=np.float32)
    window, head, tail, lamp, glass = z.copy(), z.copy(), z.copy(), z.copy(), z.copy()
    mat, u, v, fp, face = gb.material, gb.u, gb.v, gb.fp, gb.face
    prims = world.prims
    pid = gb.prim

    m = mat == ROAD
    if m.any():
        albedo[m] = _road(u[m], v[m], fp[m], world)
    m = mat == SIDEWALK
    if m.any():
        albedo[m] = _sidewalk(u[m], v[m], fp[m], world)
    m = mat == KERB
    if m.any():
        albedo[m] = _kerb(u[m], v[m], fp[m], world)

    m = np.flatnonzero((mat == FACADE) | (mat == ROOF))
    if len(m):
        k = pid[m]
        half = gb.half[:, m]
        f = face[m]
        side = (f == FACE_B0) | (f == FACE_B1)
        face_len = np.where(side, 2 * half[0], 2 * half[1])
        a, g, lit = _facade(u[m], v[m], fp[m], face_len, 2 * half[2], prims.colour[k], prims.seed[k],
                            prims.style[k], prims.params[k], f.astype(np.int32), night)
        roof = mat[m] == ROOF
        if roof.any():
            rm = m[roof]
            a[roof] = _grey(len(rm), 0.2) * (1.0 + 0.3 * tx.fbm(u[rm], v[rm], fp[rm], 5, 1.0, 3))[:, None]
            g[roof] = 0.0
            lit[roof] = 0.0
        albedo[m], glass[m], window[m] = a, g, lit

    m = np.flatnonzero(mat == CAR)
    if len(m):
        albedo[m], head[m], tail[m] = _car_body(gb, m, world)
    m = np.flatnonzero(mat == CABIN)
    if len(m):
        k = pid[m]
        col = prims.colour[k]
        f = face[m]
        uu, vv, ff = u[m], v[m], fp[m]
        half = gb.half[:, m]
        flen = np.where((f == FACE_B0) | (f == FACE_B1), 2 * half[0], 2 * half[1])
        pane = (tx.stripe_coverage(uu - 0.5 * flen, 0.5 * flen - 0.12, ff)
                * tx.stripe_coverage(vv - half[2], half[2] - 0.06, ff))
        pane = np.where((f == FACE_C1) | (f == FACE_C0), 0.0, pane).astype(np.float32)
        g = np.array([0.05, 0.06, 0.07], dtype=np.float32)
        albedo[m] = col * (1.0 - pane)[:, None] + g * pane[:, None]
        glass[m] = pane
    m = np.flatnonzero((mat == POLE) | (mat == SIGN) | (mat == LAMP))
    if len(m):
        k = pid[m]
        streak = 1.0 + 0.25 * tx.fbm(u[m], v[m], fp[m], prims.seed[k], 4.0, 3, aspect=0.1)
        a = prims.colour[k] * streak[:, None]
        sign = mat[m] == SIGN
        if sign.any():
            sm = m[sign]
            f = face[sm]
            front = (f == FACE_A0) | (f == FACE_A1)
            half = gb.half[:, sm]
            inner = (tx.stripe_coverage(u[sm] - half[1], half[1] - 0.05, fp[sm])
                     * tx.stripe_coverage(v[sm] - half[2], half[2] - 0.05, fp[sm]))
            border = 1.0 - inner
            a[sign] = np.where(front[:, None], a[sign] * (1 - border[:, None]) + 0.8 * border[:, None], 0.3)
        lamp_m = mat[m] == LAMP
        lamp[m[lamp_m]] = (face[m[lamp_m]] == FACE_C0).astype(np.float32)
        albedo[m] = a
    m = np.flatnonzero(mat == TRUNK)
    if len(m):
        k = pid[m]
        bark = 1.0 + 0.5 * tx.fbm(u[m], v[m], fp[m], prims.seed[k], 8.0, 3, aspect=0.2)
        albedo[m] = prims.colour[k] * bark[:, None]
    m = np.flatnonzero(mat == CROWN)
    if len(m):
        k = pid[m]
        leaves = tx.fbm(u[m], v[m], fp[m], prims.seed[k], 1.5, 5, gain=0.65)
        albedo[m] = prims.colour[k] * np.clip(1.0 + 1.4 * leaves, 0.15, 2.0)[:, None]
    np.clip(albedo, 0.0, 0.95, out=albedo)
    return Surfaces(albedo=albedo, window=window, head=head, tail=tail, lamp=lamp, glass=glass)


def _car_body(gb, m, world: World):
    prims = world.prims
    k = gb.prim[m]
    col = prims.colour[k]
    loc = gb.local[:, m]
    half = gb.half[:, m]
    f = gb.face[m]
    ff = gb.fp[m]
    length, bottom = prims.params[k, 0], prims.params[k, 3]
    height = loc[2] + half[2] + bottom  # above the ground
    dirt = 1.0 + 0.12 * tx.fbm(gb.u[m], gb.v[m], ff, prims.seed[k], 3.0, 2)
    a = col * dirt[:, None]
    side = (f == FACE_B0) | (f == FACE_B1)
    # wheels: dark discs on the sides
    wx = np.abs(loc[0]) - (0.5 * length - 0.85)
    r = np.sqrt(wx * wx + (height - 0.32) ** 2)
    wheel = np.clip((0.34 - r) / np.maximum(ff, 1e-3) + 0.5, 0.0, 1.0) * side
    door = tx.stripe_coverage(_periodic(loc[0], 0.95, 0.1), 0.01, ff) * side * 0.6
    a = a * (1.0 - np.maximum(wheel, door))[:, None] + 0.03 * wheel[:, None]
    # lights on the ends: the car's front is its local +along face
    lat = np.abs(loc[1]) - (half[1] - 0.3)
    front = f == FACE_A1
    rear = f == FACE_A0
    head = tx.stripe_coverage(lat, 0.16, ff) * tx.stripe_coverage(height - 0.72, 0.07, ff) * front
    tail = tx.stripe_coverage(lat, 0.12, ff) * tx.stripe_coverage(height - 0.8, 0.07, ff) * rear
    grille = tx.stripe_coverage(loc[1], half[1] - 0.55, ff) * tx.stripe_coverage(height - 0.55, 0.1, ff) * front
    plate = tx.stripe_coverage(loc[1], 0.26, ff) * tx.stripe_coverage(height - 0.5, 0.06, ff) * rear
    a = a * (1.0 - grille)[:, None] + 0.04 * grille[:, None]
    a = a * (1.0 - plate)[:, None] + 0.75 * plate[:, None]
    a = a * (1.0 - head)[:, None] + 0.8 * head[:, None]
    a = a * (1.0 - tail)[:, None] + np.array([0.5, 0.05, 0.04], dtype=np.float32) * tail[:, None]
    # parked cars have their lights off
    on = prims.moving[k].astype(np.float32)
    return a.astype(np.float32), (head * on).astype(np.float32), (tail * on).astype(np.float32)


# ----------------------------------------------------------------------------- lighting

def elevation(dirs) -> np.ndarray:
    dx, dy, dz = (d.ravel() for d in dirs)
    return np.clip(dz / np.sqrt(dx * dx + dy * dy + dz * dz), 0.0, 1.0)


def sky_day(dirs, world: World) -> np.ndarray:
    """(N, 3) day sky radiance for world ray directions ``dirs`` = (dx, dy, dz), each (H, W)."""
    dx, dy, dz = (d.ravel() for d in dirs)
    norm = np.sqrt(dx * dx + dy * dy + dz * dz)
    el = np.clip(dz / norm, 0.0, 1.0)
    horizon = np.array([0.85, 0.88, 0.92], dtype=np.float32)
    zenith = np.array([0.35, 0.52, 0.85], dtype=np.float32)
    t = np.sqrt(el)[:, None].astype(np.float32)
    sky = horizon * (1 - t) + zenith * t
    # clouds on a layer 1 km up: coordinates follow the direction, so they stay put in the world
    up = np.maximum(dz / norm, 0.03)
    cx, cy = dx / norm * (1000.0 / up), dy / norm * (1000.0 / up)
    c = np.clip(tx.fbm(cx, cy, np.ones(len(cx), np.float32), world.seed + 900, 1 / 900.0, 4) * 1.8 + 0.1,
                0.0, 1.0)
    sky = sky * (1 - c[:, None]) + np.float32(0.95) * c[:, None]
    return (1.15 * sky).astype(np.float32)


def shade_day(gb, surf: Surfaces, world: World, sun_strength: float = 1.0, sky_strength: float = 0.45) -> np.ndarray:
    """(P, 3) day radiance of the hit pixels: Lambert sun + hemispherical sky + sky
    reflections on glass."""
    n = gb.normal
    sun = world.sun.astype(np.float32)
    lam = np.clip(sun[0] * n[0] + sun[1] * n[1] + sun[2] * n[2], 0.0, None)
    # building shadows: the sun's road-frame direction taken at the camera (the street
    # bends little over the view)
    o = gb.pose[:3, 3]
    s_cam = float(world.road.to_road(o[0], o[1])[0])
    psi = float(world.road.heading(s_cam))
    along = world.sun[0] * np.sin(psi) + world.sun[1] * np.cos(psi)
    across = world.sun[0] * np.cos(psi) - world.sun[1] * np.sin(psi)
    lit = lam > 0
    if lit.any():
        p = gb.point[:, lit]
        s_p, l_p = world.road.to_road(p[0], p[1])
        lam[lit] *= world.skyline.shadow(s_p, l_p, p[2], along, across, world.sun[2])
    sky_w = 0.6 + 0.4 * n[2]
    sun_col = np.array([1.0, 0.96, 0.88], dtype=np.float32) * np.float32(sun_strength)
    sky_col = np.array([0.55, 0.65, 0.85], dtype=np.float32) * np.float32(sky_strength)
    light = lam[:, None] * sun_col + sky_w[:, None] * sky_col
    rad = surf.albedo * light
    if surf.glass.any():
        refl = np.array([0.55, 0.62, 0.75], dtype=np.float32) * np.float32(0.35)
        rad += surf.glass[:, None] * refl
    return rad


@dataclass(frozen=True)
class Light:
    """A spot or point light (world frame): position (3,), axis (3,) unit, cone cosines
    (outer, inner; outer = -1 for a point light), colour (3,) and intensity, and ``spill``:
    the share of intensity outside the cone; ``glossy``: whether it makes the wet road glint;
    ``radius``: range of influence, metres (a smooth window ``(1 - (d/r)^4)^2`` brings the
    light to zero there, so a light only costs the pixels it can reach)."""

    position: np.ndarray
    axis: np.ndarray
    cos_outer: float
    cos_inner: float
    colour: np.ndarray
    intensity: float
    spill: float = 0.0
    glossy: bool = False
    radius: float = float("inf")  # metres; beyond it the light is cut off (smoothly)


TILE = 8  # light culling works on tiles of TILE x TILE pixels


def _to_tiles(a: np.ndarray, H: int, W: int, fill: float = 0.0) -> np.ndarray:
    """(C, H*W) per-pixel values -> (C, T, TILE*TILE) tiles (edge tiles padded with ``fill``)."""
    C = a.shape[0]
    img = a.reshape(C, H, W)
    Hp, Wp = -(-H // TILE) * TILE, -(-W // TILE) * TILE
    if (Hp, Wp) != (H, W):
        img = np.pad(img, ((0, 0), (0, Hp - H), (0, Wp - W)), constant_values=fill)
    t = img.reshape(C, Hp // TILE, TILE, Wp // TILE, TILE).transpose(0, 1, 3, 2, 4)
    return np.ascontiguousarray(t).reshape(C, -1, TILE * TILE)


def _from_tiles(t: np.ndarray, H: int, W: int) -> np.ndarray:
    """(T, TILE*TILE, C) tiles -> (H*W, C)."""
    Hp, Wp = -(-H // TILE) * TILE, -(-W // TILE) * TILE
    C = t.shape[-1]
    img = t.reshape(Hp // TILE, Wp // TILE, TILE, TILE, C).transpose(0, 2, 1, 3, 4).reshape(Hp, Wp, C)
    return np.ascontiguousarray(img[:H, :W]).reshape(H * W, C)


def irradiance(points: np.ndarray, normals: np.ndarray, lights: list[Light], valid: np.ndarray,
               shape: tuple[int, int], gloss: tuple[np.ndarray, np.ndarray, float, float] | None = None) -> np.ndarray:
    """(P, 3) irradiance from ``lights`` at the surface points of an image.

    Inverse-square falloff (softened within 0.5 m), Lambert, smooth cone edges, and a smooth
    cut-off at each light's ``radius``. Each light is only evaluated on the 8 x 8 pixel tiles
    whose bounding box of valid points its sphere of influence reaches.

    Args:
        points: (3, P) world points of the P = H * W pixels (row-major).
        normals: (3, P) unit normals.
        lights: the lights.
        valid: (P,) bool, pixels with a surface (the rest get arbitrary values).
        shape: (H, W).
        gloss: optional (weight (P,), view (3, P) unit, strength, exponent): a Blinn-Phong
            highlight of the ``glossy`` lights where weight > 0 (the wet road), modulated by
            the albedo like the diffuse term.
    """
    H, W = shape
    pts = _to_tiles(points, H, W)
    nrm = _to_tiles(normals, H, W)
    ok = _to_tiles(valid[None].astype(np.float32), H, W)[0] > 0
    lo = np.where(ok, pts, np.inf).min(axis=2)  # (3, T)
    hi = np.where(ok, pts, -np.inf).max(axis=2)
    out = np.zeros((pts.shape[1], TILE * TILE, 3), dtype=np.float32)
    if gloss is not None:
        gw = _to_tiles(gloss[0][None], H, W)[0]
        gv = _to_tiles(gloss[1], H, W)
        glossy_tile = gw.max(axis=1) > 0
    f32 = np.float32
    for li in lights:
        c = li.position[:, None]
        gap = np.maximum(np.maximum(lo - c, c - hi), 0.0)
        sel = np.flatnonzero((gap * gap).sum(axis=0) < li.radius ** 2)
        if len(sel) == 0:
            continue
        px, py, pz = pts[:, sel]
        nx, ny, nz = nrm[:, sel]
        lx = f32(li.position[0]) - px
        ly = f32(li.position[1]) - py
        lz = f32(li.position[2]) - pz
        d2 = lx * lx + ly * ly + lz * lz
        inv = f32(1.0) / np.sqrt(d2 + f32(1e-12))
        falloff = f32(li.intensity) / (d2 + f32(0.25))
        if np.isfinite(li.radius):
            q = d2 * f32(1.0 / li.radius ** 2)
            w = np.maximum(f32(1.0) - q * q, f32(0.0))
            falloff *= w * w
        if li.cos_outer > -1.0:
            ax = li.axis.astype(np.float32)
            cc = -(ax[0] * lx + ax[1] * ly + ax[2] * lz) * inv
            x = np.clip((cc - f32(li.cos_outer)) * f32(1.0 / (li.cos_inner - li.cos_outer)), 0.0, 1.0)
            falloff *= f32(li.spill) + f32(1.0 - li.spill) * (x * x * (3 - 2 * x))
        e = np.maximum((nx * lx + ny * ly + nz * lz) * inv, f32(0.0))
        if gloss is not None and li.glossy:
            # the highlight only exists on glossy (road) tiles: evaluate it there
            g = np.flatnonzero(glossy_tile[sel])
            if len(g):
                _, _, strength, exponent = gloss
                vx, vy, vz = gv[:, sel[g]]
                ig = inv[g]
                hx, hy, hz = lx[g] * ig + vx, ly[g] * ig + vy, lz[g] * ig + vz
                nh = np.clip((nx[g] * hx + ny[g] * hy + nz[g] * hz) / np.sqrt(hx * hx + hy * hy + hz * hz + 1e-12),
                             0.0, 1.0)
                e[g] += gw[sel[g]] * f32(strength) * nh ** f32(exponent)
        e *= falloff
        out[sel] += e[..., None] * li.colour.astype(np.float32)
    return _from_tiles(out, H, W)


def shade_night(gb, surf: Surfaces, lights: list[Light], look) -> np.ndarray:
    """(P, 3) night radiance of the hit pixels: ambient + artificial lights + emitters
    (lit windows, car lights, lamp heads), with the wet-road glint of glossy lights."""
    amb = np.float32(look.ambient) * np.asarray(look.ambient_colour, dtype=np.float32)
    gloss = None
    if look.road_specular > 0:
        gloss = ((gb.material == ROAD).astype(np.float32), gb.view, look.road_specular, look.road_gloss)
    e = irradiance(gb.point, gb.normal, lights, gb.hit.ravel(), (gb.height, gb.width), gloss)
    e += amb[None, :]
    rad = surf.albedo * e
    rad += surf.window[:, None] * (np.float32(look.window_radiance) * np.asarray(look.window_colour, np.float32))
    rad += surf.head[:, None] * (np.float32(look.headlight_radiance) * np.array([1.0, 0.97, 0.9], np.float32))
    rad += surf.tail[:, None] * (np.float32(look.taillight_radiance) * np.array([1.0, 0.08, 0.05], np.float32))
    rad += surf.lamp[:, None] * (np.float32(look.lamp_radiance) * np.asarray(look.lamp_colour, np.float32))
    return rad
