"""The procedural street: road geometry and the layout of everything along it.

World frame: x right, y forward, z up (metres, right-handed), origin on the road centre line
at arc length s = 0, where the road heads along +y. The road centre line is an arc of
constant signed ``curvature`` (1/m, positive turns right), so the *road coordinates* (s, l)
(arc length along the centre line, lateral offset positive to the right) of any point are
analytic (:meth:`Road.to_road`), which keeps lane positions, kerbs and lane markings exact.

Everything is placed in road coordinates and turned into world boxes, vertical cylinders and
spheres by :meth:`World.primitives_at`, which also advances the moving cars to a time. The
layout comes from one ``numpy.random.Generator`` (seeded by the caller per sequence), so the
same seed gives the same street.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

# Primitive kinds.
BOX, CYLINDER, SPHERE = 0, 1, 2

# Materials (ground materials are assigned by the ground intersection, the rest per primitive).
SKY, ROAD, SIDEWALK, KERB, FACADE, ROOF, CAR, CABIN, POLE, LAMP, TRUNK, CROWN, SIGN = range(13)
MATERIAL_NAMES = ("sky", "road", "sidewalk", "kerb", "facade", "roof", "car", "cabin", "pole",
                  "lamp", "trunk", "crown", "sign")

# Facade styles.
BRICK, PLASTER, PANEL = 0, 1, 2

CAMERA_HEIGHT_M = 1.5


@dataclass(frozen=True)
class Road:
    """A constant-curvature street.

    Attributes:
        curvature: signed curvature of the centre line, 1/m (positive: turns right; 0 straight).
        lane_width: metres.
        lanes: lanes per direction.
        parking: width of the parking strip along each kerb, metres (0: none).
        sidewalk: sidewalk width, metres.
        kerb_height: height of the sidewalk above the road, metres.
    """

    curvature: float
    lane_width: float
    lanes: int
    parking: float
    sidewalk: float
    kerb_height: float = 0.15

    @property
    def half_width(self) -> float:
        """Centre line to kerb, metres."""
        return self.lanes * self.lane_width + self.parking

    def heading(self, s):
        """Yaw of the centre line at arc length ``s``, radians, clockwise from +y."""
        return self.curvature * np.asarray(s, dtype=np.float64)

    def to_world(self, s, l):
        """World (x, y) of road coordinates (s, l), metres."""
        s = np.asarray(s, dtype=np.float64)
        l = np.asarray(l, dtype=np.float64)
        psi = self.heading(s)
        if self.curvature == 0.0:
            return l + 0.0 * s, s + 0.0 * l
        r = 1.0 / self.curvature
        return r - (r - l) * np.cos(psi), (r - l) * np.sin(psi)

    def to_road(self, x, y):
        """Road coordinates (s, l) of world points (x, y), metres (valid within a half turn)."""
        x = np.asarray(x)
        y = np.asarray(y)
        if x.dtype != np.float32:  # float32 in, float32 out (the ground pass); else float64
            x, y = x.astype(np.float64), np.asarray(y, dtype=np.float64)
        if self.curvature == 0.0:
            return y + 0 * x, x + 0 * y
        r = x.dtype.type(1.0 / self.curvature)
        sg = np.sign(r)
        rx = r - x
        psi = np.arctan2(sg * y, sg * rx)
        return psi * r, r - sg * np.hypot(rx, y)

    def right_normal(self, s):
        """(..., 2) unit vector pointing to the right of the road at ``s``."""
        psi = self.heading(s)
        return np.stack([np.cos(psi), -np.sin(psi)], axis=-1)


@dataclass
class Primitives:
    """A flat table of primitives in road coordinates (one row each).

    ``half``: half extents (along the road, across, up) for boxes; (r, r, h/2) for cylinders;
    (r, r, r) for spheres. ``z``: height of the centre. ``yaw_off``: yaw relative to the road
    heading at the primitive's s (pi for oncoming cars). ``speed``: ds/dt in m/s (0 static).
    ``colour``: base albedo (RGB, linear [0, 1]); ``seed``: pattern seed; ``style``: material
    variant; ``params``: 4 material parameters (see :mod:`.shading`); ``obj``: object index
    (a car's body and cabin share it).
    """

    kind: np.ndarray
    s: np.ndarray
    l: np.ndarray
    z: np.ndarray
    yaw_off: np.ndarray
    half: np.ndarray
    material: np.ndarray
    speed: np.ndarray
    colour: np.ndarray
    seed: np.ndarray
    style: np.ndarray
    params: np.ndarray
    obj: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    @property
    def moving(self) -> np.ndarray:
        return self.speed != 0.0


@dataclass
class Lamps:
    """Street lamps: light position in road coordinates (s, l, z), relative intensity and
    flicker amplitude (0 = steady), and a per-lamp seed."""

    s: np.ndarray
    l: np.ndarray
    z: np.ndarray
    intensity: np.ndarray
    flicker: np.ndarray
    seed: np.ndarray


@dataclass(frozen=True)
class Layout:
    """Knobs of the street generator (sampled ranges, metres unless stated)."""

    curvature_max: float = 1.0 / 150.0
    straight_prob: float = 0.3
    lamp_spacing: tuple[float, float] = (22.0, 34.0)
    lamp_both_sides: float = 0.5  # probability of lamps on both kerbs (else one side)
    parked_density: tuple[float, float] = (0.3, 0.85)
    oncoming_spacing: tuple[float, float] = (25.0, 70.0)
    tree_prob: float = 0.5
    clutter_per_100m: tuple[float, float] = (2.0, 6.0)
    building_height: tuple[float, float] = (8.0, 20.0)  # range of a street's mean height


@dataclass
class World:
    """One sequence's street: road, primitives, lamps, and the ego trajectory."""

    road: Road
    prims: Primitives
    lamps: Lamps
    ego_s0: float
    ego_speed: float
    ego_l: float
    wobble: np.ndarray  # (6,) amplitudes/phases of the ego's lateral/pitch/yaw wobble
    sun: np.ndarray  # (3,) unit vector towards the sun (world)
    s_range: tuple[float, float]
    seed: int  # pattern seed of the ground textures
    skyline: "Skyline"  # street-facing building walls, for sun shadows

    # -------------------------------------------------------------- ego motion
    def ego_pose(self, time: float) -> np.ndarray:
        """(4, 4) camera-to-world at ``time`` seconds: camera axes x right, y down, z forward."""
        a_l, w_l, a_p, w_p, ph_l, ph_p = self.wobble
        s = self.ego_s0 + self.ego_speed * time
        l = self.ego_l + a_l * np.sin(w_l * time + ph_l)
        dl_ds = a_l * w_l * np.cos(w_l * time + ph_l) / self.ego_speed
        x, y = self.road.to_world(s, l)
        yaw = float(self.road.heading(s)) + np.arctan(dl_ds)
        pitch = a_p * np.sin(w_p * time + ph_p)
        return camera_to_world(np.array([float(x), float(y), CAMERA_HEIGHT_M]), yaw, pitch)

    # -------------------------------------------------------------- primitives at a time
    def primitives_at(self, time: float) -> dict:
        """World-frame geometry of every primitive at ``time`` seconds.

        Returns a dict of arrays (N rows, the order of :attr:`prims`): ``centre`` (N, 3),
        ``yaw`` (N,) radians clockwise from +y, ``half`` (N, 3), ``kind``, ``s`` (N,) arc length.
        """
        p = self.prims
        s = p.s + p.speed * time
        x, y = self.road.to_world(s, p.l)
        centre = np.stack([x, y, p.z], axis=1)
        yaw = self.road.heading(s) + p.yaw_off
        return {"centre": centre, "yaw": yaw, "half": p.half, "kind": p.kind, "s": s}

    def lamp_positions(self) -> np.ndarray:
        """(L, 3) world positions of the lamp light sources."""
        x, y = self.road.to_world(self.lamps.s, self.lamps.l)
        return np.stack([x, y, self.lamps.z], axis=1)


@dataclass
class Skyline:
    """The street-facing walls of the building rows, sampled along the road every ``step``
    metres: for side k (0: left, 1: right) and row r (0 front, 1 back), ``face[k, r, i]`` is
    |l| of the wall at arc length ``s0 + i * step`` (inf in gaps) and ``height[k, r, i]`` its
    height. Used to cast the buildings' shadows analytically (:meth:`shadow`)."""

    s0: float
    step: float
    face: np.ndarray
    height: np.ndarray

    @staticmethod
    def from_walls(walls, s_lo: float, s_hi: float, step: float = 0.5) -> "Skyline":
        n = int(np.ceil((s_hi - s_lo) / step)) + 1
        face = np.full((2, 2, n), np.inf)
        height = np.zeros((2, 2, n))
        grid = s_lo + step * np.arange(n)
        for side, row, a, b, f, h in walls:
            k = int(side > 0)
            m = (grid >= a) & (grid < b)
            face[k, row, m] = f
            height[k, row, m] = h
        return Skyline(s0=s_lo, step=step, face=face, height=height)

    def shadow(self, s: np.ndarray, l: np.ndarray, z: np.ndarray, sun_along: float, sun_across: float,
               sun_up: float, softness: float = 0.3) -> np.ndarray:
        """Share of sun light (0 shadow .. 1 lit) at points with road coordinates (s, l) and
        height z, for a sun direction with road-frame components (along, across, up).

        The ray towards the sun leaves the street sideways towards the wall row on the sun's
        side; it is blocked if it meets that wall below the wall's top. Points on or behind
        the wall face are left lit (the Lambert term handles a wall's own orientation).
        """
        lit = np.ones(np.shape(s), dtype=np.float32)
        if abs(sun_across) < 1e-6 or sun_up <= 0:
            return lit
        k = int(sun_across > 0)
        sign = 1.0 if k else -1.0
        n = self.face.shape[-1]
        for row in (0, 1):
            i0 = np.clip(np.rint((s - self.s0) / self.step).astype(np.int64), 0, n - 1)
            face = self.face[k, row, i0]
            dl = face - sign * l  # lateral distance to the wall, towards the sun
            ok = np.isfinite(face) & (dl > 0.05)
            tau = np.where(ok, dl / abs(sun_across), 0.0)
            s1 = s + tau * sun_along
            i1 = np.clip(np.rint((s1 - self.s0) / self.step).astype(np.int64), 0, n - 1)
            top = self.height[k, row, i1]
            z1 = z + tau * sun_up
            block = np.clip((top - z1) / softness + 0.5, 0.0, 1.0) * (ok & np.isfinite(self.face[k, row, i1]))
            lit *= (1.0 - block).astype(np.float32)
        return lit


def camera_to_world(position: np.ndarray, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """(4, 4) camera-to-world for a camera at ``position`` (world, metres) heading ``yaw``
    (radians clockwise from +y), pitched up by ``pitch`` and rolled by ``roll`` (radians)."""
    # columns: camera x -> world right, camera y -> world down, camera z -> world forward
    base = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    cy, sy = np.cos(yaw), np.sin(yaw)
    rz = np.array([[cy, sy, 0.0], [-sy, cy, 0.0], [0.0, 0.0, 1.0]])
    cp, sp = np.cos(pitch), np.sin(pitch)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    cr, sr = np.cos(roll), np.sin(roll)
    rzc = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = rz @ base @ rx @ rzc
    T[:3, 3] = position
    return T


# ----------------------------------------------------------------------------- generation

class _Builder:
    """Accumulates primitive rows."""

    def __init__(self):
        self.rows: list[tuple] = []
        self.n_obj = 0

    def new_object(self) -> int:
        self.n_obj += 1
        return self.n_obj - 1

    def add(self, kind, s, l, z, half, material, obj, colour, seed, yaw_off=0.0, speed=0.0,
            style=0, params=(0.0, 0.0, 0.0, 0.0)):
        self.rows.append((kind, s, l, z, yaw_off, tuple(half), material, speed, tuple(colour),
                          seed, style, tuple(params), obj))

    def build(self) -> Primitives:
        cols = list(zip(*self.rows))
        return Primitives(
            kind=np.array(cols[0], dtype=np.int8),
            s=np.array(cols[1], dtype=np.float64),
            l=np.array(cols[2], dtype=np.float64),
            z=np.array(cols[3], dtype=np.float64),
            yaw_off=np.array(cols[4], dtype=np.float64),
            half=np.array(cols[5], dtype=np.float64).reshape(-1, 3),
            material=np.array(cols[6], dtype=np.int16),
            speed=np.array(cols[7], dtype=np.float64),
            colour=np.array(cols[8], dtype=np.float32).reshape(-1, 3),
            seed=np.array(cols[9], dtype=np.int64),
            style=np.array(cols[10], dtype=np.int16),
            params=np.array(cols[11], dtype=np.float32).reshape(-1, 4),
            obj=np.array(cols[12], dtype=np.int32),
        )


_BRICK_COLOURS = np.array([[0.45, 0.2, 0.13], [0.55, 0.3, 0.2], [0.38, 0.22, 0.17], [0.6, 0.42, 0.3]])
_PLASTER_COLOURS = np.array([[0.75, 0.7, 0.6], [0.6, 0.62, 0.6], [0.8, 0.72, 0.55], [0.55, 0.5, 0.45],
                             [0.7, 0.55, 0.45]])
_PANEL_COLOURS = np.array([[0.5, 0.5, 0.52], [0.4, 0.42, 0.45], [0.62, 0.6, 0.58]])
_CAR_COLOURS = np.array([[0.6, 0.6, 0.62], [0.05, 0.05, 0.06], [0.75, 0.75, 0.78], [0.45, 0.05, 0.05],
                         [0.08, 0.15, 0.35], [0.2, 0.22, 0.25], [0.5, 0.45, 0.35], [0.15, 0.3, 0.15]])
_SIGN_COLOURS = np.array([[0.1, 0.2, 0.6], [0.7, 0.1, 0.1], [0.8, 0.8, 0.8], [0.1, 0.4, 0.15]])


def _jitter(rng, colour, amount=0.08):
    return np.clip(colour * (1.0 + rng.uniform(-amount, amount, 3)), 0.02, 0.95)


def _add_car(b: _Builder, rng, s, l, yaw_off, speed):
    """A car: body box plus a narrower cabin box; ``params`` carry the car's lights layout."""
    obj = b.new_object()
    length = rng.uniform(3.9, 4.9)
    width = rng.uniform(1.7, 1.9)
    body_top = rng.uniform(0.85, 1.0)
    roof = rng.uniform(1.38, 1.55)
    colour = _jitter(rng, _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))])
    seed = int(rng.integers(1 << 30))
    bottom = 0.22
    b.add(BOX, s, l, 0.5 * (bottom + body_top), (0.5 * length, 0.5 * width, 0.5 * (body_top - bottom)),
          CAR, obj, colour, seed, yaw_off, speed, params=(length, width, body_top, bottom))
    cab_len = 0.52 * length
    # the cabin sits slightly behind the middle: towards -along in the car's own frame
    back = -0.08 * length if yaw_off == 0.0 else 0.08 * length
    b.add(BOX, s + back, l, 0.5 * (body_top + roof), (0.5 * cab_len, 0.5 * width - 0.08, 0.5 * (roof - body_top)),
          CABIN, obj, colour, seed, yaw_off, speed)
    return obj


def generate_world(rng: np.random.Generator, duration_s: float, speed_mps: tuple[float, float],
                   layout: Layout = Layout(), view_m: float = 140.0) -> World:
    """Sample a street for a sequence lasting ``duration_s`` seconds.

    Args:
        rng: the sequence's generator (the only source of randomness).
        duration_s: time the ego camera drives, seconds.
        speed_mps: (min, max) ego speed, metres per second.
        layout: generator knobs.
        view_m: how far ahead of the last camera position the street is populated, metres.
    """
    if rng.uniform() < layout.straight_prob:
        curvature = 0.0
    else:
        curvature = float(rng.uniform(0.3, 1.0) * layout.curvature_max * rng.choice([-1.0, 1.0]))
    lanes = 2 if rng.uniform() < 0.3 else 1
    road = Road(
        curvature=curvature,
        lane_width=float(rng.uniform(3.0, 3.6)),
        lanes=lanes,
        parking=float(2.2 if rng.uniform() < 0.65 else 0.0),
        sidewalk=float(rng.uniform(2.0, 4.5)),
    )
    speed = float(rng.uniform(*speed_mps))
    ego_s0 = 30.0
    s_end = ego_s0 + speed * duration_s
    s_lo, s_hi = ego_s0 - 30.0, s_end + view_m
    # keep the street within a half turn so road coordinates stay single-valued
    if curvature != 0.0:
        s_hi = min(s_hi, 0.9 * np.pi / abs(curvature))
    hw = road.half_width
    b = _Builder()
    walls: list[tuple] = []  # (side, row, s0, s1, |l| of the street face, height)

    # -- buildings: a front row with gaps and setbacks, and a taller continuous back row
    street_height = rng.uniform(*layout.building_height)
    for side in (-1.0, 1.0):
        s = s_lo - rng.uniform(0.0, 10.0)
        while s < s_hi:
            length = rng.uniform(8.0, 28.0)
            setback = rng.uniform(3.0, 8.0) if rng.uniform() < 0.2 else rng.uniform(0.0, 2.5)
            depth = 12.0
            height = float(np.clip(rng.normal(street_height, 0.25 * street_height), 4.0, 35.0))
            style = int(rng.choice([BRICK, PLASTER, PANEL], p=[0.4, 0.4, 0.2]))
            palette = {BRICK: _BRICK_COLOURS, PLASTER: _PLASTER_COLOURS, PANEL: _PANEL_COLOURS}[style]
            colour = _jitter(rng, palette[rng.integers(len(palette))])
            floor_h = rng.uniform(2.8, 3.6)
            spacing = rng.uniform(2.2, 3.8)
            win_w = rng.uniform(0.9, min(1.6, spacing - 0.5))
            win_h = rng.uniform(1.2, min(1.9, floor_h - 0.7))
            l = side * (hw + road.sidewalk + setback + 0.5 * depth)
            obj = b.new_object()
            walls.append((side, 0, s, s + length, hw + road.sidewalk + setback, height))
            b.add(BOX, s + 0.5 * length, l, 0.5 * height, (0.5 * length, 0.5 * depth, 0.5 * height), FACADE,
                  obj, colour, int(rng.integers(1 << 30)), style=style, params=(floor_h, spacing, win_w, win_h))
            s += length + (rng.uniform(2.0, 8.0) if rng.uniform() < 0.25 else 0.0)
        s = s_lo - rng.uniform(0.0, 20.0)
        back = hw + road.sidewalk + rng.uniform(16.0, 26.0)
        while s < s_hi:
            length = rng.uniform(20.0, 40.0)
            height = rng.uniform(1.2, 2.5) * street_height
            depth = 15.0
            style = int(rng.choice([PLASTER, PANEL]))
            palette = _PLASTER_COLOURS if style == PLASTER else _PANEL_COLOURS
            colour = _jitter(rng, palette[rng.integers(len(palette))])
            obj = b.new_object()
            floor_h = rng.uniform(2.8, 3.4)
            spacing = rng.uniform(2.0, 3.2)
            walls.append((side, 1, s, s + length, back, height))
            b.add(BOX, s + 0.5 * length, side * (back + 0.5 * depth), 0.5 * height,
                  (0.5 * length, 0.5 * depth, 0.5 * height), FACADE, obj, colour, int(rng.integers(1 << 30)),
                  style=style, params=(floor_h, spacing, min(1.4, spacing - 0.6), min(1.6, floor_h - 0.8)))
            s += length

    # -- parked cars along the parking strips
    if road.parking > 0.0:
        density = rng.uniform(*layout.parked_density)
        for side in (-1.0, 1.0):
            s = s_lo
            while s < s_hi:
                slot = rng.uniform(5.5, 7.5)
                if rng.uniform() < density:
                    yaw_off = 0.0 if side > 0 else np.pi
                    _add_car(b, rng, s + 0.5 * slot, side * (hw - 0.5 * road.parking - rng.uniform(-0.1, 0.15)),
                             yaw_off, 0.0)
                s += slot

    # -- moving cars: oncoming traffic on the left lanes, cars ahead in the ego direction
    lw = road.lane_width
    t_end = duration_s
    for lane in range(lanes):
        l = -(0.5 * lw + lane * lw)
        v = rng.uniform(6.0, 13.0)
        s = ego_s0 + rng.uniform(5.0, 40.0)
        # populate so that cars keep arriving for the whole sequence
        while s < s_hi + v * t_end:
            _add_car(b, rng, s, l + rng.uniform(-0.2, 0.2), np.pi, -v)
            s += rng.uniform(*layout.oncoming_spacing)
    ego_lane = int(rng.integers(lanes))
    ego_l = 0.5 * lw + ego_lane * lw
    for lane in range(lanes):
        l = 0.5 * lw + lane * lw
        if lane == ego_lane:
            if rng.uniform() < 0.6:
                gap = rng.uniform(14.0, 40.0)
                # never close in to less than 10 m during the sequence
                v = speed + rng.uniform(-(gap - 10.0) / max(t_end, 1e-3), 2.0)
                _add_car(b, rng, ego_s0 + gap, l, 0.0, max(v, 0.5))
        else:
            v = speed + rng.uniform(-2.0, 3.0)
            s = ego_s0 + rng.uniform(-20.0, 20.0)
            while s < s_hi:
                if abs(s - ego_s0) > 8.0:
                    _add_car(b, rng, s, l, 0.0, max(v, 0.5))
                s += rng.uniform(15.0, 45.0)

    # -- lamp posts: pole, arm over the road, head; the light hangs under the head
    lamp_rows = []
    spacing = rng.uniform(*layout.lamp_spacing)
    both = rng.uniform() < layout.lamp_both_sides
    sides = (1.0, -1.0) if both else ((1.0,) if rng.uniform() < 0.5 else (-1.0,))
    for k, side in enumerate(sides):
        s = s_lo + rng.uniform(0.0, spacing) + (0.5 * spacing if k == 1 else 0.0)
        while s < s_hi:
            obj = b.new_object()
            height = rng.uniform(6.5, 8.5)
            pole_l = side * (hw + 0.45)
            metal = _jitter(rng, np.array([0.35, 0.36, 0.38]), 0.2)
            seed = int(rng.integers(1 << 30))
            b.add(CYLINDER, s, pole_l, 0.5 * height, (0.09, 0.09, 0.5 * height), POLE, obj, metal, seed)
            arm = rng.uniform(1.2, 2.0)
            b.add(BOX, s, pole_l - side * 0.5 * arm, height - 0.05, (0.05, 0.5 * arm, 0.05), POLE, obj, metal, seed)
            head_l = pole_l - side * arm
            b.add(BOX, s, head_l, height - 0.15, (0.35, 0.2, 0.1), LAMP, obj, metal, seed)
            lamp_rows.append((s, head_l, height - 0.28, rng.uniform(0.8, 1.2),
                              rng.uniform(0.3, 0.8) if rng.uniform() < 0.15 else 0.0, int(rng.integers(1 << 30))))
            # a tree halfway to the next lamp, where the sidewalk is wide enough
            if road.sidewalk > 2.6 and rng.uniform() < layout.tree_prob:
                tobj = b.new_object()
                trunk_h = rng.uniform(2.2, 3.0)
                r = rng.uniform(1.3, 2.1)
                ts = s + 0.5 * spacing + rng.uniform(-2.0, 2.0)
                tl = side * (hw + rng.uniform(1.1, 1.5))
                bark = _jitter(rng, np.array([0.25, 0.18, 0.12]), 0.2)
                leaves = _jitter(rng, np.array([0.12, 0.25, 0.08]), 0.25)
                tseed = int(rng.integers(1 << 30))
                b.add(CYLINDER, ts, tl, 0.5 * (trunk_h + 0.5), (0.16, 0.16, 0.5 * (trunk_h + 0.5)), TRUNK, tobj,
                      bark, tseed)
                b.add(SPHERE, ts, tl + side * 0.3, trunk_h + 0.7 * r, (r, r, r), CROWN, tobj, leaves, tseed)
            s += spacing * rng.uniform(0.9, 1.1)

    # -- clutter: bollards, sign posts
    n_clutter = int(rng.uniform(*layout.clutter_per_100m) * (s_hi - s_lo) / 100.0)
    for _ in range(n_clutter):
        side = rng.choice([-1.0, 1.0])
        s = rng.uniform(s_lo, s_hi)
        l = side * (hw + rng.uniform(0.3, 0.8))
        obj = b.new_object()
        seed = int(rng.integers(1 << 30))
        if rng.uniform() < 0.5:
            h = rng.uniform(0.8, 1.1)
            b.add(CYLINDER, s, l, 0.5 * h, (0.07, 0.07, 0.5 * h), POLE, obj,
                  _jitter(rng, np.array([0.3, 0.3, 0.3]), 0.3), seed)
        else:
            h = rng.uniform(2.2, 3.0)
            b.add(CYLINDER, s, l, 0.5 * h, (0.04, 0.04, 0.5 * h), POLE, obj, np.array([0.4, 0.4, 0.42]), seed)
            b.add(BOX, s, l, h + 0.3, (0.03, 0.3, 0.3), SIGN, obj,
                  _SIGN_COLOURS[rng.integers(len(_SIGN_COLOURS))], seed)

    lamp_cols = list(zip(*lamp_rows)) if lamp_rows else [()] * 6
    lamps = Lamps(
        s=np.array(lamp_cols[0], dtype=np.float64),
        l=np.array(lamp_cols[1], dtype=np.float64),
        z=np.array(lamp_cols[2], dtype=np.float64),
        intensity=np.array(lamp_cols[3], dtype=np.float64),
        flicker=np.array(lamp_cols[4], dtype=np.float64),
        seed=np.array(lamp_cols[5], dtype=np.int64),
    )
    sun_el = rng.uniform(np.radians(20), np.radians(60))
    sun_az = rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(sun_el) * np.sin(sun_az), np.cos(sun_el) * np.cos(sun_az), np.sin(sun_el)])
    wobble = np.array([rng.uniform(0.05, 0.2), rng.uniform(0.3, 0.8), np.radians(rng.uniform(0.1, 0.4)),
                       rng.uniform(1.0, 3.0), rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi)])
    return World(road=road, prims=b.build(), lamps=lamps, ego_s0=ego_s0, ego_speed=speed, ego_l=ego_l,
                 wobble=wobble, sun=sun, s_range=(s_lo, s_hi), seed=int(rng.integers(1 << 30)),
                 skyline=Skyline.from_walls(walls, s_lo - 40.0, s_hi + 40.0))


def replace_layout(layout: Layout, **changes) -> Layout:
    """A copy of ``layout`` with some knobs changed."""
    return dataclasses.replace(layout, **changes)
