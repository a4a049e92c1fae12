"""Lighting and sensor presets: the day look and the two night looks.

``nuscenes``: mostly black frames; the road ahead lit by the ego car's headlights, sparse
dim street lights, scattered lit windows, small saturated head/tail-light blobs.
``robotcar``: dense orange sodium street lamps with large glare halos and lens-flare ghosts,
a brighter but noisy (and glossy, wet-looking) road, saturated oncoming headlights.

Both looks share the phenomena that break photometric consistency between neighbouring
frames: flickering lamps, lens-flare ghosts that move against the scene, a slowly wandering
auto-exposure that also corrects in discrete steps (hunting), motion blur from the long night
shutter (20 ms nuScenes, 40 ms RobotCar: a point's smear grows as it nears the camera, so two
frames show it smeared differently), and sensor noise.

Numbers are in the renderer's relative radiance units (day sun irradiance = 1). They were
tuned so that the grayscale statistics of rendered frames fall inside the ranges measured on
real frames (``stages.datasets.realism.REAL_NIGHT_REFERENCE``); the ``generate`` stage reports
the achieved statistics beside those ranges and a test checks them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from .camera import Sensor
from .world import Layout


@dataclass(frozen=True)
class DayLook:
    """Sun + sky lighting and a low-noise sensor."""

    sun: float = 1.2
    sky: float = 0.3
    sensor: Sensor = Sensor(exposure=0.8, shot=1.5e-4, read=1e-6, gamma=2.2)
    layout: Layout = Layout()


@dataclass(frozen=True)
class NightLook:
    """A night look. Intensities: lamps and headlights in radiance units x m^2 (irradiance
    at 1 m on the beam axis); ``*_radiance``: radiance of emitter surfaces; splat radii in
    metres (the physical size of a light's bright core)."""

    name: str
    layout: Layout
    lamp_colour: tuple[float, float, float]
    lamp_intensity: float
    lamp_cone_deg: tuple[float, float]  # (inner, outer) half angles
    lamp_spill: float
    lamp_reach_m: float  # a lamp's light is cut off (smoothly) at this distance
    lamp_radiance: float
    lamp_core_m: float
    ambient: float
    ambient_colour: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    sky_zenith: tuple[float, float, float]
    window_radiance: float
    window_colour: tuple[float, float, float]
    ego_headlight: float
    car_headlight: float
    headlight_radiance: float
    taillight_radiance: float
    light_core_m: float
    road_specular: float
    road_gloss: float
    sensor: Sensor
    exposure_drift: float  # relative amplitude of the slow auto-exposure wander
    flicker_prob: float  # share of lamps that flicker
    lamp_prob: float = 1.0  # share of lamp posts that are lit
    # auto-exposure hunting: the camera's exposure control corrects in discrete steps of
    # ``ae_step`` (natural log of the gain; log 1.2 = a quarter stop), on average
    # ``ae_step_rate_hz`` times a second, stepping away from its set point and back
    ae_step: float = 0.0
    ae_step_rate_hz: float = 0.0
    # shutter time, seconds: at night the exposure control runs the shutter long, so the
    # camera's own motion during it smears the image along the optical flow (motion blur;
    # day frames, a few milliseconds at most, are rendered sharp)
    shutter_s: float = 0.0
    extra: dict = field(default_factory=dict)


NUSCENES = NightLook(
    name="nuscenes",
    layout=Layout(lamp_spacing=(40.0, 65.0), lamp_both_sides=0.2, building_height=(10.0, 22.0)),
    lamp_colour=(1.0, 0.78, 0.5),
    lamp_intensity=9.0,
    lamp_cone_deg=(25.0, 60.0),
    lamp_spill=0.05,
    lamp_reach_m=25.0,
    lamp_radiance=40.0,
    lamp_core_m=0.2,
    ambient=0.0005,
    ambient_colour=(0.75, 0.8, 1.0),
    sky_horizon=(0.0018, 0.0018, 0.0022),
    sky_zenith=(0.0006, 0.0006, 0.0009),
    window_radiance=0.6,
    window_colour=(1.0, 0.78, 0.5),
    ego_headlight=20.0,
    car_headlight=40.0,
    headlight_radiance=60.0,
    taillight_radiance=12.0,
    light_core_m=0.12,
    road_specular=0.0,
    road_gloss=20.0,
    sensor=Sensor(exposure=1.2, shot=1.0e-3, read=2.2e-6, gamma=1.9, black=0.0001, veil=0.01,
                  bloom=((0.008, 0.25), (0.03, 0.04)), bloom_threshold=0.9,
                  ghosts=((-0.55, 0.015, 0.02), (-1.25, 0.035, 0.008))),
    exposure_drift=0.08,
    flicker_prob=0.1,
    lamp_prob=0.7,
    ae_step=0.18,
    ae_step_rate_hz=0.5,
    shutter_s=0.02,
)

ROBOTCAR = NightLook(
    name="robotcar",
    layout=Layout(lamp_spacing=(16.0, 24.0), lamp_both_sides=0.8, building_height=(5.0, 9.0)),
    lamp_colour=(1.0, 0.52, 0.16),
    lamp_intensity=300.0,
    lamp_cone_deg=(20.0, 55.0),
    lamp_spill=0.003,
    lamp_reach_m=22.0,
    lamp_radiance=25.0,
    lamp_core_m=0.3,
    ambient=0.0004,
    ambient_colour=(1.0, 0.6, 0.3),
    sky_horizon=(0.0012, 0.0008, 0.0005),
    sky_zenith=(0.0006, 0.0005, 0.0004),
    window_radiance=1.5,
    window_colour=(1.0, 0.75, 0.45),
    ego_headlight=120.0,
    car_headlight=120.0,
    headlight_radiance=150.0,
    taillight_radiance=20.0,
    light_core_m=0.15,
    road_specular=0.6,
    road_gloss=25.0,
    sensor=Sensor(exposure=1.3, shot=2.0e-4, read=1.5e-6, gamma=1.9, black=0.0, veil=0.0,
                  bloom=((0.012, 0.6), (0.06, 0.004)), bloom_threshold=0.8,
                  ghosts=((-0.6, 0.02, 0.05), (-1.3, 0.04, 0.02))),
    exposure_drift=0.06,
    flicker_prob=0.15,
    ae_step=0.18,
    ae_step_rate_hz=0.5,
    shutter_s=0.04,
)

NIGHT_LOOKS = {"nuscenes": NUSCENES, "robotcar": ROBOTCAR}
DAY = DayLook()
