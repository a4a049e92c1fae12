"""Rendering one frame: ray cast into a G-buffer, shade by day or night, blur a night frame
over its shutter, run the sensor.

A :class:`Renderer` is built once per sequence (world + camera) and renders frames by index.
The geometry pass is shared between the night frame and its matched day frame, so the two
show exactly the same scene, pose and moving-object positions.

Ground truth per frame (see :class:`Frame`): dense depth (camera z, metres; 0 where the ray
meets nothing, i.e. sky, or lies beyond ``max_depth_m``), moving-object mask, exposure regions
from the noise-free image, and the camera-to-world pose, all at the frame's time (the middle
of a night frame's shutter).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stages.imaging import regions_from_intensity

from . import camera as cam
from . import lidar as lidar_mod
from . import raycast, shading
from .lidar import LidarSpec
from .looks import DayLook, NightLook
from .shading import FACE_A0, FACE_C0, FACE_CAP, FACE_CYL, FACE_GROUND, FACE_SPHERE, Light
from .textures import hash01
from .world import BOX, CAR, CYLINDER, FACADE, ROOF, SPHERE, World

# how far behind / ahead of the camera (arc length, metres) primitives are considered: their
# far end must be less than BEHIND_M behind and their near end less than AHEAD_M ahead
BEHIND_M, AHEAD_M = 3.0, 140.0
SKY_T = 1e4  # ray parameter at which sky pixels are placed in the G-buffer
MAX_CAR_LIGHTS = 4  # other cars whose headlights illuminate the scene (nearest first)
LAMP_LIGHT_AHEAD_M = 85.0  # street lamps farther ahead are drawn as glowing cores only
MAX_BLUR_TAPS = 16  # sub-frame samples of the motion blur (one per pixel of smear, at most)


@dataclass
class GBuffer:
    """What every pixel sees. Image-shaped fields are (H, W); per-pixel fields are flat
    (P = H * W, row-major) so they reshape to images; ``hit`` tells sky pixels apart."""

    height: int
    width: int
    t: np.ndarray  # (H, W) depth in metres, np.inf where nothing is hit
    hit: np.ndarray  # (H, W) bool
    prim_map: np.ndarray  # (H, W) int32 primitive index, -1 ground/sky
    moving_map: np.ndarray  # (H, W) bool
    dirs: tuple  # world ray direction components (dx, dy, dz), each (H, W) float32
    flat: np.ndarray  # (P,) flat indices of hit pixels
    prim: np.ndarray  # (P,)
    material: np.ndarray  # (P,) int16
    point: np.ndarray  # (3, P) world, float32
    normal: np.ndarray  # (3, P) unit, world
    view: np.ndarray  # (3, P) unit, from the point towards the camera
    u: np.ndarray  # (P,) surface coordinates, metres
    v: np.ndarray
    fp: np.ndarray  # (P,) metres covered by the pixel on the surface
    face: np.ndarray  # (P,) int8
    local: np.ndarray  # (3, P) position in the primitive's frame (centre origin)
    half: np.ndarray  # (3, P) the primitive's half extents
    pose: np.ndarray  # (4, 4) camera-to-world
    geom: dict
    select: np.ndarray  # primitives near the camera (indices into geom)


@dataclass
class Frame:
    """One rendered frame. ``rgb``/``day_rgb``: (H, W, 3) uint8; ``depth``: (H, W) float32
    metres (0 = unknown); ``regions``/``moving``: (H, W) uint8; ``pose``: (4, 4)
    camera-to-world; ``clean``: (H, W, 3) float32 noise-free display image of ``rgb``;
    ``lidar``: (H, W) float32 sparse depth, metres (0 = no return)."""

    rgb: np.ndarray
    clean: np.ndarray
    depth: np.ndarray
    regions: np.ndarray
    moving: np.ndarray
    pose: np.ndarray
    day_rgb: np.ndarray | None = None
    lidar: np.ndarray | None = None


class Renderer:
    """Renders frames of one world through one pinhole camera.

    Args:
        world: the street.
        K: (3, 3) intrinsics in pixels.
        height, width: image size.
        fps: frames per second (frame i is at time i / fps).
        max_depth_m: dense depth beyond this is stored as 0 (unknown).
        lidar: the LiDAR to simulate (None: no sparse depth).
    """

    def __init__(self, world: World, K: np.ndarray, height: int, width: int, fps: float,
                 max_depth_m: float = 250.0, lidar: LidarSpec | None = None):
        self.world = world
        self.K = np.asarray(K, dtype=np.float64)
        self.height, self.width = height, width
        self.fps = fps
        self.max_depth_m = max_depth_m
        self.rays = cam.pixel_rays(self.K, height, width).astype(np.float32)
        self.cull = raycast.pinhole_cull(self.K, height, width)
        self.focal = float(self.K[0, 0])
        self.car_body = np.flatnonzero((world.prims.material == CAR) & world.prims.moving)
        self.lidar = lidar
        self.lidar_pattern = lidar_mod.scan_pattern(lidar, self.K, height, width) if lidar else None

    # ------------------------------------------------------------------ geometry
    def time(self, index: int) -> float:
        return index / self.fps

    def geometry(self, index: int) -> GBuffer:
        """Ray cast frame ``index`` into a :class:`GBuffer`."""
        world = self.world
        t_now = self.time(index)
        pose = world.ego_pose(t_now)
        R, o = pose[:3, :3], pose[:3, 3]
        rx, ry = self.rays[..., 0], self.rays[..., 1]
        R32 = R.astype(np.float32)
        dirs = tuple(R32[i, 0] * rx + R32[i, 1] * ry + R32[i, 2] for i in range(3))
        ground = raycast.cast_ground(o, dirs, world.road, max_t=1e4)
        geom = world.primitives_at(t_now)
        geom["sin"], geom["cos"] = np.sin(geom["yaw"]), np.cos(geom["yaw"])
        centre32 = np.ascontiguousarray(geom["centre"].T, dtype=np.float32)
        half32 = np.ascontiguousarray(geom["half"].T, dtype=np.float32)
        sin32, cos32 = geom["sin"].astype(np.float32), geom["cos"].astype(np.float32)
        s_cam = world.road.to_road(o[0], o[1])[0]
        ds = geom["s"] - s_cam
        reach = geom["half"][:, 0]
        # a primitive is worth testing if its far end is not behind the camera
        select = np.flatnonzero((ds + reach > -BEHIND_M) & (ds - reach < AHEAD_M))
        w2c = np.linalg.inv(pose)
        t, prim_map = raycast.cast_primitives(o, dirs, geom, select, w2c, self.cull, ground["t"])
        hit = np.isfinite(t)
        # per-pixel fields cover every pixel (sky ones too, placed far away) so they can be
        # viewed as images; shading overwrites the sky
        flat = np.arange(self.height * self.width)
        tf = np.where(hit.ravel(), t.ravel(), np.float32(SKY_T))
        d = np.stack([c.ravel() for c in dirs])  # (3, P)
        point = o.astype(np.float32)[:, None] + tf[None, :] * d
        dnorm = np.sqrt((d * d).sum(axis=0))
        view = -d / dnorm
        prim = prim_map.ravel()
        P = len(flat)
        normal = np.zeros((3, P), dtype=np.float32)
        normal[2] = 1.0
        u = np.zeros(P, dtype=np.float32)
        v = np.zeros(P, dtype=np.float32)
        face = np.full(P, FACE_GROUND, dtype=np.int8)
        local = np.zeros((3, P), dtype=np.float32)
        half = np.zeros((3, P), dtype=np.float32)
        material = ground["material"].ravel().copy()

        # ground: road coordinates; the kerb face is vertical, facing the road centre
        g = prim < 0
        u[g] = ground["s"].ravel()[g]
        v[g] = ground["l"].ravel()[g]
        kf = ground["kerb_face"].ravel() & g
        if kf.any():
            nr = world.road.right_normal(u[kf])
            sgn = -np.sign(v[kf])
            normal[0, kf] = sgn * nr[:, 0]
            normal[1, kf] = sgn * nr[:, 1]
            normal[2, kf] = 0.0
            v[kf] = point[2, kf]

        # primitives: local frame, face, normal, surface coordinates
        pm = np.flatnonzero(~g)
        if len(pm):
            k = prim[pm]
            # float32 tables (transposed once): millimetre precision within 300 m
            c = centre32[:, k]
            h = half32[:, k]
            kind = geom["kind"][k]
            sy, cy = sin32[k], cos32[k]
            rel = point[:, pm] - c
            la = rel[0] * sy + rel[1] * cy
            lb = rel[0] * cy - rel[1] * sy
            loc = np.stack([la, lb, rel[2]])
            n_p = np.zeros((3, len(k)), dtype=np.float32)
            u_p = np.zeros(len(k), dtype=np.float32)
            v_p = np.zeros(len(k), dtype=np.float32)
            f_p = np.zeros(len(k), dtype=np.int8)
            box = kind == BOX
            if box.any():
                lb_, hb_ = loc[:, box], h[:, box]
                ratio = np.abs(lb_) / hb_
                axis = np.argmax(ratio, axis=0)
                sign = np.where(np.take_along_axis(lb_, axis[None], 0)[0] >= 0, 1.0, -1.0).astype(np.float32)
                f_p[box] = (FACE_A0 + 2 * axis + (sign > 0)).astype(np.int8)
                syb, cyb = sy[box], cy[box]
                # world normal of the face: along = (sin, cos, 0), across = (cos, -sin, 0), up
                n_p[0, box] = sign * np.where(axis == 0, syb, np.where(axis == 1, cyb, 0.0))
                n_p[1, box] = sign * np.where(axis == 0, cyb, np.where(axis == 1, -syb, 0.0))
                n_p[2, box] = sign * (axis == 2)
                u_p[box] = np.where(axis == 0, lb_[1] + hb_[1], lb_[0] + hb_[0])
                v_p[box] = np.where(axis == 2, lb_[1] + hb_[1], lb_[2] + hb_[2])
            cyl = kind == CYLINDER
            if cyl.any():
                lc_ = loc[:, cyl]
                r = h[0, cyl]
                cap = lc_[2] >= h[2, cyl] - 1e-4
                rr = np.maximum(np.hypot(rel[0, cyl], rel[1, cyl]), 1e-9)
                n_p[0, cyl] = np.where(cap, 0.0, rel[0, cyl] / rr)
                n_p[1, cyl] = np.where(cap, 0.0, rel[1, cyl] / rr)
                n_p[2, cyl] = cap
                u_p[cyl] = np.arctan2(lc_[1], lc_[0]) * r
                v_p[cyl] = lc_[2] + h[2, cyl]
                f_p[cyl] = np.where(cap, FACE_CAP, FACE_CYL)
            sph = kind == SPHERE
            if sph.any():
                ls_ = loc[:, sph]
                r = h[0, sph]
                n_p[:, sph] = rel[:, sph] / r
                u_p[sph] = np.arctan2(ls_[1], ls_[0]) * r
                v_p[sph] = ls_[2] + r
                f_p[sph] = FACE_SPHERE
            normal[:, pm], u[pm], v[pm], face[pm], local[:, pm], half[:, pm] = n_p, u_p, v_p, f_p, loc, h
            mat = world.prims.material[k].copy()
            mat[(mat == FACADE) & (f_p == FACE_C0 + 1)] = ROOF
            material[pm] = mat

        cos = np.abs((normal * view).sum(axis=0))
        dist = tf * dnorm
        fp = (dist / self.focal / np.sqrt(np.maximum(cos, 0.03))).astype(np.float32)
        moving_flat = np.zeros(P, dtype=bool)
        moving_flat[pm] = world.prims.moving[prim[pm]]
        moving_map = np.zeros(self.height * self.width, dtype=bool)
        moving_map[flat] = moving_flat
        return GBuffer(
            height=self.height, width=self.width, t=t, hit=hit, prim_map=prim_map,
            moving_map=moving_map.reshape(self.height, self.width), dirs=dirs, flat=flat, prim=prim,
            material=material.astype(np.int16), point=point, normal=normal, view=view.astype(np.float32),
            u=u, v=v, fp=fp, face=face, local=local, half=half, pose=pose, geom=geom, select=select,
        )

    def depth(self, gb: GBuffer) -> np.ndarray:
        """(H, W) float32 metres, 0 where unknown (sky, or beyond ``max_depth_m``)."""
        d = np.where(gb.hit & (gb.t <= self.max_depth_m), gb.t, 0.0)
        return d.astype(np.float32)

    # ------------------------------------------------------------------ shading
    def _image(self, gb: GBuffer, radiance: np.ndarray, sky_fn) -> np.ndarray:
        """(H, W, 3) image from per-pixel radiance (P, 3), with ``sky_fn(mask)`` -> (n, 3)
        filling the pixels that hit nothing."""
        img = radiance.reshape(self.height, self.width, 3)
        sky = ~gb.hit
        if sky.any():
            img[sky] = sky_fn(sky)
        return img

    def radiance_day(self, gb: GBuffer, surf: shading.Surfaces, look: DayLook) -> np.ndarray:
        """(H, W, 3) linear day radiance."""
        rad = shading.shade_day(gb, surf, self.world, look.sun, look.sky)
        return self._image(gb, rad, lambda m: shading.sky_day(tuple(d[m] for d in gb.dirs), self.world))

    def night_lights(self, gb: GBuffer, index: int, look: NightLook) -> tuple[list[Light], list[dict]]:
        """Lights that illuminate frame ``index`` and the point emitters to splat (lamp
        cores, car head and tail lights)."""
        world = self.world
        lights: list[Light] = []
        emitters: list[dict] = []
        o = gb.pose[:3, 3]
        s_cam = world.road.to_road(o[0], o[1])[0]
        lamps = world.lamps
        lamp_pos = world.lamp_positions()
        inner, outer = np.cos(np.radians(look.lamp_cone_deg[0])), np.cos(np.radians(look.lamp_cone_deg[1]))
        colour = np.asarray(look.lamp_colour, dtype=np.float32)
        near = np.flatnonzero((lamps.s > s_cam - 15.0) & (lamps.s < s_cam + 110.0))
        for j in near:
            if hash01(lamps.seed[j], 5, 5)[0] >= look.lamp_prob:
                continue  # a dead lamp
            level = lamps.intensity[j]
            if hash01(lamps.seed[j], 6, 6)[0] < look.flicker_prob:
                dip = float(hash01(lamps.seed[j], index, 77)[0])
                level *= 1.0 - 0.7 * max(0.0, 2.0 * dip - 1.0)
            emitters.append({"p": lamp_pos[j], "radiance": look.lamp_radiance * level, "colour": colour,
                             "radius": look.lamp_core_m})
            if lamps.s[j] < s_cam + LAMP_LIGHT_AHEAD_M:  # farther lamps light few pixels: glow only
                lights.append(Light(lamp_pos[j], np.array([0.0, 0.0, -1.0]), outer, inner, colour,
                                    look.lamp_intensity * level, look.lamp_spill, glossy=True,
                                    radius=look.lamp_reach_m))
        head_col = np.array([1.0, 0.97, 0.9], np.float32)
        tail_col = np.array([1.0, 0.08, 0.05], np.float32)
        # the ego car's headlight pair, merged into one spot 0.65 m above the road, 1.9 m
        # ahead of the camera, aimed slightly down
        R = gb.pose[:3, :3]
        axis = R @ np.array([0.0, 0.03, 1.0])
        lights.append(Light(o + R @ np.array([0.0, 0.85, 1.9]), axis / np.linalg.norm(axis),
                            np.cos(np.radians(26.0)), np.cos(np.radians(8.0)), head_col, 2 * look.ego_headlight,
                            0.01, radius=80.0))
        # other cars: head lights light the road ahead of them; both ends are point emitters
        geom = gb.geom
        car_lights = []
        for k in self.car_body:
            ds = geom["s"][k] - s_cam
            if not -20.0 < ds < 110.0:
                continue
            c, yaw, h = geom["centre"][k], geom["yaw"][k], geom["half"][k]
            a_ax = np.array([np.sin(yaw), np.cos(yaw), 0.0])
            b_ax = np.array([np.cos(yaw), -np.sin(yaw), 0.0])
            front = c + a_ax * (h[0] + 0.01)
            front[2] = 0.72
            if -10.0 < ds < 70.0:
                axis = a_ax - np.array([0.0, 0.0, 0.05])
                car_lights.append((abs(ds), Light(front, axis / np.linalg.norm(axis), np.cos(np.radians(32.0)),
                                                  np.cos(np.radians(10.0)), head_col, 2 * look.car_headlight,
                                                  0.01, radius=45.0)))
            for side in (-1.0, 1.0):
                lat = b_ax * side * (h[1] - 0.3)
                pt = c - a_ax * (h[0] + 0.01) + lat
                pt[2] = 0.8
                emitters.append({"p": front + lat, "radiance": look.headlight_radiance, "colour": head_col,
                                 "radius": look.light_core_m, "axis": a_ax})
                emitters.append({"p": pt, "radiance": look.taillight_radiance, "colour": tail_col,
                                 "radius": look.light_core_m, "axis": -a_ax})
        # the nearest cars' beams are what the camera sees lit; farther ones only glow
        car_lights.sort(key=lambda c: c[0])
        lights += [li for _, li in car_lights[:MAX_CAR_LIGHTS]]
        return lights, emitters

    def radiance_night(self, gb: GBuffer, surf: shading.Surfaces, index: int, look: NightLook) -> np.ndarray:
        """(H, W, 3) linear night radiance, with emitter splats."""
        lights, emitters = self.night_lights(gb, index, look)
        rad = shading.shade_night(gb, surf, lights, look)

        def sky(m):
            t = np.sqrt(shading.elevation(tuple(d[m] for d in gb.dirs))).astype(np.float32)[:, None]
            return np.asarray(look.sky_horizon, np.float32) * (1 - t) + np.asarray(look.sky_zenith, np.float32) * t

        img = self._image(gb, rad, sky)
        self._splat(img, gb, emitters)
        return img

    def _splat(self, img: np.ndarray, gb: GBuffer, emitters: list[dict]) -> None:
        """Add small Gaussian blobs for point emitters that are visible from the camera:
        sub-pixel lights stay visible (with flux kept) instead of flickering in and out."""
        if not emitters:
            return
        w2c = np.linalg.inv(gb.pose)
        P = np.stack([e["p"] for e in emitters])
        pc = P @ w2c[:3, :3].T + w2c[:3, 3]
        o = gb.pose[:3, 3]
        H, W = self.height, self.width
        for e, (x, y, z) in zip(emitters, pc):
            if z < 0.5:
                continue
            uu = self.K[0, 0] * x / z + self.K[0, 2]
            vv = self.K[1, 1] * y / z + self.K[1, 2]
            col, row = int(np.floor(uu + 0.5)), int(np.floor(vv + 0.5))
            if not (0 <= col < W and 0 <= row < H):
                continue
            if z > gb.t[row, col] * 1.03 + 0.3:
                continue  # hidden behind something
            facing = 1.0
            if "axis" in e:
                to_cam = o - e["p"]
                cosang = float(np.dot(to_cam, e["axis"]) / np.linalg.norm(to_cam))
                if cosang <= 0.0:
                    continue
                facing = 0.15 + 0.85 * cosang ** 4
            r_px = self.focal * e["radius"] / z
            sigma = max(0.6, 0.6 * r_px)
            amp = e["radiance"] * facing * min(1.0, r_px * r_px / (2.0 * sigma * sigma))
            rad = int(np.ceil(3 * sigma))
            r0, r1, c0, c1 = max(0, row - rad), min(H, row + rad + 1), max(0, col - rad), min(W, col + rad + 1)
            yy, xx = np.mgrid[r0:r1, c0:c1]
            g = np.exp(-((xx - uu) ** 2 + (yy - vv) ** 2) / (2 * sigma * sigma)).astype(np.float32)
            img[r0:r1, c0:c1] += (amp * g)[..., None] * e["colour"]

    # ------------------------------------------------------------------ frames
    def render(self, index: int, condition: str, look: NightLook | None, day: DayLook,
               rng: np.random.Generator, with_day: bool = False) -> Frame:
        """Render frame ``index``.

        Args:
            index: frame number (time = index / fps).
            condition: "day" or "night".
            look: the night look (ignored by day).
            day: the day look (day frames and the matched day rendering).
            rng: this frame's noise generator.
            with_day: also render the matched day image of a night frame.
        """
        gb = self.geometry(index)
        surf = shading.surfaces(gb, self.world, night=condition == "night")
        depth = self.depth(gb)
        day_rgb = None
        if condition == "day":
            rgb, clean = cam.expose(self.radiance_day(gb, surf, day), day.sensor, rng)
        else:
            assert look is not None, "night frames need a look"
            drift = self._exposure_drift(index, look)
            radiance = self.motion_blur(gb, index, self.radiance_night(gb, surf, index, look), look.shutter_s)
            rgb, clean = cam.expose(radiance, look.sensor, rng, drift)
            if with_day:
                day_rgb, _ = cam.expose(self.radiance_day(gb, surf, day), day.sensor, rng)
        regions = regions_from_intensity(clean)
        sparse = None
        if self.lidar is not None:
            # only surfaces the camera sees can give kept returns; an unseen occluder could
            # only remove a return, so casting against the visible primitives is enough
            visible = np.unique(gb.prim[gb.prim >= 0])
            sparse = lidar_mod.scan(gb.geom, self.world.road, visible, gb.pose, self.K, self.height, self.width,
                                    depth, self.lidar, rng, self.lidar_pattern)
        return Frame(rgb=rgb, clean=clean, depth=depth, regions=regions, moving=gb.moving_map.astype(np.uint8),
                     pose=gb.pose, day_rgb=day_rgb, lidar=sparse)

    def shutter_offsets(self, gb: GBuffer, index: int, shutter_s: float, taps: int) -> np.ndarray:
        """(taps, H, W, 2) float32 image displacement (pixels, (du, dv)) of the point each pixel of
        frame ``index`` sees, at ``taps`` instants spread evenly over a shutter of ``shutter_s``
        seconds centred on the frame's time (midpoint rule), relative to where it is at that
        time. The camera moves along its path (:meth:`World.ego_pose`); the scene is held still
        (moving cars smear by the ego motion only) and sky pixels sit ``SKY_T`` away, so they
        move by the camera's rotation alone."""
        t0 = self.time(index)
        point = gb.point.astype(np.float64)

        def project(pose: np.ndarray) -> np.ndarray:
            w2c = np.linalg.inv(pose)
            pc = w2c[:3, :3] @ point + w2c[:3, 3:4]
            z = np.maximum(pc[2], 0.05)  # a point the camera reaches within the shutter stays in front
            return np.stack([self.K[0, 0] * pc[0] / z + self.K[0, 2], self.K[1, 1] * pc[1] / z + self.K[1, 2]], axis=-1)

        centre = project(gb.pose)
        instants = shutter_s * ((np.arange(taps) + 0.5) / taps - 0.5)
        out = np.stack([project(self.world.ego_pose(t0 + dt)) - centre for dt in instants])
        return out.reshape(taps, self.height, self.width, 2).astype(np.float32)

    def motion_blur(self, gb: GBuffer, index: int, radiance: np.ndarray, shutter_s: float) -> np.ndarray:
        """(H, W, 3) linear radiance integrated over a shutter of ``shutter_s`` seconds (0: the
        frame unchanged): the mean over sub-frame instants of the frame resampled at each pixel's
        position minus its displacement (:meth:`shutter_offsets`), i.e. what the pixel saw at that
        instant under the flow at the pixel (first order; at an occlusion edge the near surface
        smears over the far one, not the reverse). One tap per pixel of the longest smear, at
        most ``MAX_BLUR_TAPS``. The depth, masks and pose of the frame stay those of its centre."""
        if shutter_s <= 0.0:
            return radiance
        quarters = self.shutter_offsets(gb, index, shutter_s, 2)  # at -1/4 and +1/4 of the shutter
        span = quarters[1] - quarters[0]
        smear = 2.0 * float(np.sqrt((span * span).sum(axis=-1)).max())  # the whole shutter's, pixels
        taps = int(np.clip(np.ceil(smear) + 1, 2, MAX_BLUR_TAPS))
        offsets = self.shutter_offsets(gb, index, shutter_s, taps)
        v, u = np.mgrid[0:self.height, 0:self.width].astype(np.float32)
        src = np.ascontiguousarray(radiance, dtype=np.float32)
        total = np.zeros_like(src)
        for d in offsets:
            total += cv2.remap(src, u - d[..., 0], v - d[..., 1], interpolation=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
        return total / np.float32(taps)

    def _exposure_drift(self, index: int, look: NightLook) -> float:
        """Auto-exposure gain of frame ``index`` (a multiplicative factor around 1): a slow
        smooth wander of relative amplitude ``look.exposure_drift`` times the discrete steps
        of :meth:`_exposure_steps`."""
        w = self.world.wobble
        t = self.time(index)
        x = np.sin(0.7 * t + 3.0 * w[4]) + 0.5 * np.sin(1.9 * t + 2.0 * w[5])
        return float(np.exp(look.exposure_drift * x / 1.5 + self._exposure_steps(index, look)))

    def _exposure_steps(self, index: int, look: NightLook) -> float:
        """Log gain, in {-1, 0, +1} x ``look.ae_step``, of the auto-exposure's discrete
        corrections up to frame ``index``. Between two frames a step happens with probability
        ``ae_step_rate_hz / fps``: from the set point (0) up or down at random, from either side
        back to the set point, so the gain hunts around its target and stays bounded. The steps
        come from a hash of (frame, sequence seed): every frame is rendered on its own."""
        if look.ae_step <= 0.0 or look.ae_step_rate_hz <= 0.0 or index <= 0:
            return 0.0
        frames = np.arange(1, index + 1)
        steps = hash01(frames, 91, self.world.seed) < min(1.0, look.ae_step_rate_hz / self.fps)
        up = hash01(frames, 92, self.world.seed) < 0.5
        level = 0
        for stepped, goes_up in zip(steps, up):
            if stepped:
                level = 0 if level else (1 if goes_up else -1)
        return float(level * look.ae_step)
