"""Render one SynthNight sequence to disk in the dataset schema.

A :class:`SequenceJob` is everything that determines a sequence's files: rendering it twice
gives byte-identical files (all randomness comes from generators seeded by ``seed`` and the
sequence's ``split_code``/``index``). The job's JSON is written last as
``sequences/<name>/.done``; a later run with the same job can skip the sequence.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from stages import io
from stages.datasets import schema

from . import camera, looks
from .lidar import LidarSpec
from .render import Renderer
from .world import generate_world, replace_layout

GENERATOR_VERSION = 3  # 2: night motion blur (looks.NightLook.shutter_s); 3: SIMD dispatch pinned (determinism.py)
DONE_MARKER = ".done"
LAYERS = ("depth", "lidar", "regions", "moving")


@dataclass(frozen=True)
class SequenceJob:
    """One sequence to render.

    Attributes:
        name: sequence folder name.
        split: the split it belongs to.
        split_code: small integer identifying the split in the seed.
        index: index of the sequence within its split (seeds it).
        seed: dataset seed.
        condition: "day" or "night".
        look: night look name ("nuscenes" | "robotcar"), "" for day.
        frames: number of frames.
        height, width: image size, pixels.
        fps: frames per second.
        speed_mps: (min, max) ego speed, m/s.
        curvature_max: largest road curvature, 1/m.
        with_day: also write the matched day rendering (``day_rgb``) of night frames.
        max_depth_m: dense depth beyond this is stored as 0.
        lidar_beams, lidar_azimuth_step_deg: LiDAR scan pattern.
    """

    name: str
    split: str
    split_code: int
    index: int
    seed: int
    condition: str
    look: str
    frames: int
    height: int
    width: int
    fps: float
    speed_mps: tuple[float, float]
    curvature_max: float
    with_day: bool
    max_depth_m: float
    lidar_beams: int
    lidar_azimuth_step_deg: float

    def marker(self) -> str:
        data = dataclasses.asdict(self)
        data["generator_version"] = GENERATOR_VERSION
        return json.dumps(data, sort_keys=True, indent=1) + "\n"

    def is_done(self, root: str | Path) -> bool:
        path = Path(root) / "sequences" / self.name / DONE_MARKER
        return path.is_file() and path.read_text() == self.marker()


def build_renderer(job: SequenceJob) -> Renderer:
    """The sequence's world and renderer (deterministic in the job)."""
    look = looks.NIGHT_LOOKS[job.look] if job.condition == "night" else None
    layout = look.layout if look is not None else looks.DAY.layout
    layout = replace_layout(layout, curvature_max=job.curvature_max)
    rng = np.random.default_rng([job.seed, job.split_code, job.index, 0])
    world = generate_world(rng, duration_s=job.frames / job.fps, speed_mps=job.speed_mps, layout=layout)
    K = camera.intrinsics(job.height, job.width)
    lidar = LidarSpec(beams=job.lidar_beams, azimuth_step_deg=job.lidar_azimuth_step_deg)
    return Renderer(world, K, job.height, job.width, job.fps, max_depth_m=job.max_depth_m, lidar=lidar)


def frame_name(i: int) -> str:
    return f"{i:06d}"


def render_sequence(job: SequenceJob, root: str | Path, progress: Callable[[int], None] | None = None) -> dict:
    """Render ``job`` under dataset ``root`` (frames, poses.txt, meta.json, then the marker).

    Returns:
        {"name", "frames", "skipped"}: a summary.
    """
    root = Path(root)
    if job.is_done(root):
        if progress:
            progress(job.frames)
        return {"name": job.name, "frames": job.frames, "skipped": True}
    renderer = build_renderer(job)
    look = looks.NIGHT_LOOKS[job.look] if job.condition == "night" else None
    with_day = job.with_day and job.condition == "night"
    poses = []
    for i in range(job.frames):
        rng = np.random.default_rng([job.seed, job.split_code, job.index, i + 1])
        f = renderer.render(i, job.condition, look, looks.DAY, rng, with_day=with_day)
        schema.write_frame(root, job.name, frame_name(i), f.rgb, depth=f.depth, lidar=f.lidar,
                           regions=f.regions, moving=f.moving, day_rgb=f.day_rgb)
        poses.append(f.pose)
        if progress:
            progress(1)
    schema.write_poses(root, job.name, np.stack(poses))
    world = renderer.world
    meta = schema.SequenceMeta(
        condition=job.condition,
        K=tuple(tuple(float(v) for v in row) for row in renderer.K),
        frames=tuple(frame_name(i) for i in range(job.frames)),
        fps=job.fps,
        layers=LAYERS + (("day_rgb",) if with_day else ()),
        extra={
            "generator": "synthnight",
            "generator_version": GENERATOR_VERSION,
            "split": job.split,
            "look": job.look,
            "curvature_per_m": world.road.curvature,
            "lanes_per_direction": world.road.lanes,
            "ego_speed_mps": world.ego_speed,
            "camera_height_m": 1.5,
        },
    )
    schema.write_sequence_meta(root, job.name, meta)
    io.write_text(root / "sequences" / job.name / DONE_MARKER, job.marker())
    return {"name": job.name, "frames": job.frames, "skipped": False}
