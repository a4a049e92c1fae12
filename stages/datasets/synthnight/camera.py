"""The camera: pinhole geometry and the sensor that turns scene radiance into 8-bit pixels.

Sensor pipeline (per colour channel, linear values where 1.0 is the full-well/white level):

1. signal ``S = exposure * radiance``;
2. optics: the lens point-spread function (a Gaussian of ``psf_sigma_px`` pixels, which also
   keeps geometric edges from aliasing), glare: every value above ``bloom_threshold`` spills
   into Gaussian halos
   (``bloom``: pairs of (sigma as a fraction of the image width, gain)), lens-flare ghosts
   (``ghosts``: the same excess reflected through the optical centre), plus veiling glare
   (``veil`` times the frame's mean signal) and a black-level pedestal ``black``;
3. Poisson-Gaussian noise: ``S_noisy = S + sqrt(a * S + b) * N(0, 1)``, i.e. noise
   variance ``a * signal + b`` with ``a = shot``, ``b = read`` (the Gaussian approximation
   of photon shot noise plus read noise, independent per pixel and channel);
4. clipping to [0, 1], display gamma ``v = S ** (1 / gamma)``, rounding to 8 bits.

The *clean* display image (steps 1, 2 and 4 without noise or rounding) is returned too; the
exposure-region labels are computed from it, so they describe the scene's radiance rather than
the noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Horizontal focal length as a fraction of the image width: the KITTI-like normalised
# intrinsics monodepth2 uses (fx = 0.58 W), about 81 degrees of horizontal field of view.
FOCAL_FRACTION = 0.58


def intrinsics(height: int, width: int) -> np.ndarray:
    """(3, 3) pinhole K in pixels for an image of ``height`` x ``width``: square pixels,
    fx = fy = 0.58 * width, principal point at the image centre ((W - 1) / 2, (H - 1) / 2)
    under the integer-pixel-centre convention."""
    f = FOCAL_FRACTION * width
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def pixel_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 3) camera-frame rays ``K^-1 [u, v, 1]`` through pixel centres (z component 1,
    so a ray parameter equals depth)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


@dataclass(frozen=True)
class Sensor:
    """Sensor and optics constants (see the module docstring for the pipeline).

    Attributes:
        exposure: radiance -> linear signal gain.
        shot: ``a`` of the noise variance ``a * S + b`` (S linear, 1 = white).
        read: ``b`` of the noise variance.
        gamma: display gamma.
        black: linear pedestal added before noise.
        veil: veiling glare, fraction of the mean linear signal added to every pixel.
        bloom: ((sigma as a fraction of image width, gain), ...) glare halos.
        bloom_threshold: linear signal above which light spills into the halos (and ghosts).
        ghosts: ((magnification, sigma as a fraction of image width, gain), ...) lens-flare
            ghosts: inter-reflections between lens surfaces image every over-threshold source
            a second time, on the line through the optical centre, at ``magnification`` times
            its offset from the centre (negative: on the opposite side) and defocused. A ghost
            moves against the scene as the camera turns or a light passes, so no depth
            explains it: one of the night phenomena that break photometric consistency.
        psf_sigma_px: standard deviation of the lens blur, pixels (0: none).

    The noise is per output pixel whatever the resolution: the looks reproduce the noise
    measured on real frames at their training resolution, not a physical sensor binned down.
    """

    exposure: float = 1.0
    shot: float = 1e-4
    read: float = 1e-6
    gamma: float = 2.2
    black: float = 0.0
    veil: float = 0.0
    bloom: tuple[tuple[float, float], ...] = ()
    bloom_threshold: float = 1.0
    ghosts: tuple[tuple[float, float, float], ...] = ()
    psf_sigma_px: float = 0.6


def _blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur of an (H, W, 3) float32 image (sigma 0: unchanged); wide kernels run on a
    reduced copy."""
    if sigma_px <= 0.0:
        return image
    if sigma_px <= 3.0:
        return cv2.GaussianBlur(image, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    h, w = image.shape[:2]
    factor = int(min(sigma_px / 1.5, max(1, min(h, w) // 4)))
    small = cv2.resize(image, (max(1, w // factor), max(1, h // factor)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma_px / factor, borderType=cv2.BORDER_REFLECT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def ghost_image(excess: np.ndarray, magnification: float) -> np.ndarray:
    """(H, W, 3) image of ``excess`` scaled by ``magnification`` about the image centre (the
    principal point of :func:`intrinsics`): a pixel at centre offset d lands at
    ``magnification * d``; what falls outside the frame is lost."""
    h, w = excess.shape[:2]
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    m = float(magnification)
    forward = np.float32([[m, 0.0, cx * (1.0 - m)], [0.0, m, cy * (1.0 - m)]])
    return cv2.warpAffine(excess, forward, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0)


def optics(signal: np.ndarray, sensor: Sensor) -> np.ndarray:
    """Lens blur, glare halos, lens-flare ghosts, veiling glare and the pedestal on a linear
    (H, W, 3) signal."""
    out = signal.astype(np.float32, copy=True)
    if sensor.psf_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), sensor.psf_sigma_px, borderType=cv2.BORDER_REFLECT)
    if sensor.bloom or sensor.ghosts:
        excess = np.maximum(signal - sensor.bloom_threshold, 0.0).astype(np.float32)
        if excess.any():
            width = signal.shape[1]
            for sigma_frac, gain in sensor.bloom:
                out += np.float32(gain) * _blur(excess, sigma_frac * width)
            for magnification, sigma_frac, gain in sensor.ghosts:
                out += np.float32(gain) * _blur(ghost_image(excess, magnification), sigma_frac * width)
    if sensor.veil:
        out += np.float32(sensor.veil * float(np.clip(signal, 0.0, 4.0).mean()))
    if sensor.black:
        out += np.float32(sensor.black)
    return out


def to_display(linear: np.ndarray, gamma: float) -> np.ndarray:
    """Clip a linear signal to [0, 1] and apply the display gamma (float32 in [0, 1])."""
    return np.power(np.clip(linear, 0.0, 1.0), np.float32(1.0 / gamma)).astype(np.float32)


def add_noise(signal: np.ndarray, shot: float, read: float, rng: np.random.Generator) -> np.ndarray:
    """Poisson-Gaussian noise with variance ``shot * S + read`` (S clipped to [0, 1])."""
    var = np.float32(shot) * np.clip(signal, 0.0, 1.0) + np.float32(read)
    return signal + np.sqrt(var) * rng.standard_normal(signal.shape, dtype=np.float32)


def expose(radiance: np.ndarray, sensor: Sensor, rng: np.random.Generator,
           exposure_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Run the sensor on a scene radiance image.

    Args:
        radiance: (H, W, 3) float linear scene radiance (RGB).
        sensor: sensor constants.
        rng: noise generator (seed it per frame for reproducible noise).
        exposure_scale: multiplies ``sensor.exposure`` (auto-exposure drift).

    Returns:
        rgb: (H, W, 3) uint8, the recorded frame;
        clean: (H, W, 3) float32 in [0, 1], the same without noise or rounding.
    """
    signal = optics(radiance * np.float32(sensor.exposure * exposure_scale), sensor)
    clean = to_display(signal, sensor.gamma)
    noisy = to_display(add_noise(signal, sensor.shot, sensor.read, rng), sensor.gamma)
    rgb = np.clip(np.rint(noisy * 255.0), 0, 255).astype(np.uint8)
    return rgb, clean
