"""Procedural, band-limited textures, evaluated per pixel from surface coordinates.

Every pattern is a pure function of *surface* coordinates in metres (road arc length and
lateral offset, a facade's along/up coordinates, a car's local frame), so texture stays glued
to the geometry from frame to frame: the property photometric self-supervision relies on.

Aliasing would break that property (a pattern finer than a pixel flickers as the camera
moves), so every function takes ``footprint``, the size in metres that one pixel covers on the
surface, and fades out the detail that the pixel cannot resolve (frequencies above about a
quarter of a cycle per footprint are replaced by their mean). All functions are vectorised over
1-D arrays of pixels and return float32.
"""
from __future__ import annotations

import cv2
import numpy as np

# Fade an octave from full weight at f*footprint = FADE_START to zero at FADE_END cycles
# per footprint (Nyquist is 0.5; fading earlier keeps the interpolated warps smooth).
FADE_START, FADE_END = 0.2, 0.45


def hash01(ix, iy, seed) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) for integer lattice points.

    Args:
        ix, iy: integer arrays or ints (broadcastable), lattice coordinates.
        seed: int or integer array broadcastable to ``ix``, selects an independent pattern.

    Returns:
        float32 array in [0, 1).
    """
    x, y, s = (_u32(a) for a in (ix, iy, seed))
    # uint32 arithmetic wraps modulo 2**32, which is the point of an integer hash
    with np.errstate(over="ignore"):
        h = x * np.uint32(0x8DA6B343) ^ y * np.uint32(0xD8163841) ^ s * np.uint32(0xCB1AB31F)
        h ^= h >> np.uint32(15)
        h *= np.uint32(0x2C1B3C6D)
        h ^= h >> np.uint32(12)
        h *= np.uint32(0x297A2D39)
        h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _u32(a) -> np.ndarray:
    """The low 32 bits of an integer (array) as uint32, at least 1-D."""
    a = np.atleast_1d(np.asarray(a))
    if a.dtype == np.uint32:
        return a
    if a.dtype == np.int32:
        return a.view(np.uint32)
    return (a.astype(np.int64) & 0xFFFFFFFF).astype(np.uint32)


_TILE_SIZE = 512
_TILE: np.ndarray | None = None


def _tile() -> np.ndarray:
    """A fixed 512 x 512 tile of uniform random values (the lattice of the value noise)."""
    global _TILE
    if _TILE is None:
        _TILE = np.random.default_rng(20230101).random((_TILE_SIZE, _TILE_SIZE), dtype=np.float32)
    return _TILE


def value_noise(x: np.ndarray, y: np.ndarray, seed) -> np.ndarray:
    """Value noise in [0, 1]: random lattice values, one cell per unit of ``x``/``y``,
    bilinearly interpolated (OpenCV ``remap`` over a fixed random tile, which is far faster
    than hashing every lattice corner in numpy). ``seed`` (int or per-point integer array)
    shifts the lookup to an unrelated part of the tile; the tile repeats every 512 cells.

    Args:
        x, y: float arrays (same shape, any), lattice units.
        seed: pattern selector.

    Returns:
        float32 array of the shape of ``x``.
    """
    shape = np.shape(x)
    n = _TILE_SIZE
    # per-seed offsets from the golden-ratio sequence: cheap, and well spread over the tile
    sd = (_u32(seed) & np.uint32(0xFFFF)).astype(np.float32)
    ox = (sd * np.float32(0.6180339887)) % np.float32(1.0) * np.float32(n)
    oy = (sd * np.float32(0.7548776662)) % np.float32(1.0) * np.float32(n)
    xs = np.asarray(x, dtype=np.float32).reshape(-1) + ox
    ys = np.asarray(y, dtype=np.float32).reshape(-1) + oy
    xs -= np.float32(n) * np.floor(xs * np.float32(1.0 / n))
    ys -= np.float32(n) * np.floor(ys * np.float32(1.0 / n))
    if xs.size == 0:
        return np.zeros(shape, dtype=np.float32)
    # remap wants 2-D maps with fewer than 32767 columns
    cols = min(xs.size, 16384)
    rows = -(-xs.size // cols)
    pad = rows * cols - xs.size
    if pad:
        xs = np.concatenate([xs, np.zeros(pad, np.float32)])
        ys = np.concatenate([ys, np.zeros(pad, np.float32)])
    out = cv2.remap(_tile(), xs.reshape(rows, cols), ys.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1)[: rows * cols - pad].reshape(shape)


def octave_weight(freq: float | np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Weight in [0, 1] of a pattern with ``freq`` cycles per metre seen through pixels of
    ``footprint`` metres: 1 when well resolved, 0 when it would alias."""
    r = np.asarray(freq, dtype=np.float32) * footprint
    return np.clip((FADE_END - r) / (FADE_END - FADE_START), 0.0, 1.0).astype(np.float32)


def fbm(
    x: np.ndarray,
    y: np.ndarray,
    footprint: np.ndarray,
    seed: int | np.ndarray,
    base_freq: float,
    octaves: int,
    gain: float = 0.5,
    aspect: float = 1.0,
) -> np.ndarray:
    """Band-limited fractal noise, zero mean, roughly in [-1, 1].

    Args:
        x, y: surface coordinates in metres.
        footprint: metres per pixel on the surface (same shape as ``x``).
        seed: pattern selector.
        base_freq: cycles per metre of the first octave; each next octave doubles it.
        octaves: number of octaves.
        gain: amplitude ratio between successive octaves.
        aspect: frequency multiplier along ``y`` (streaks when != 1).
    """
    shape = np.shape(x)
    x, y = np.asarray(x).reshape(-1), np.asarray(y).reshape(-1)
    footprint = np.broadcast_to(np.asarray(footprint, dtype=np.float32), shape).reshape(-1)
    out = np.zeros(x.shape, dtype=np.float32)
    seeds = _u32(seed).reshape(-1) * np.uint32(7)
    amp, freq, norm = 1.0, base_freq, 0.0
    for k in range(octaves):
        w = octave_weight(freq * max(aspect, 1.0), footprint)
        live = np.flatnonzero(w > 0)
        if len(live) == len(w):
            n = value_noise(x * np.float32(freq), y * np.float32(freq * aspect), seeds + np.uint32(k * 1013))
            out += (amp * 2.0) * (n - 0.5) * w
        elif len(live):
            # fine octaves matter on near pixels only: evaluate them there
            sd = seeds[live] if seeds.size > 1 else seeds
            n = value_noise(x[live] * np.float32(freq), y[live] * np.float32(freq * aspect), sd + np.uint32(k * 1013))
            out[live] += (amp * 2.0) * (n - 0.5) * w[live]
        norm += amp
        amp *= gain
        freq *= 2.0
    return (out / np.float32(norm)).reshape(shape)


def stripe_coverage(dist: np.ndarray, half_width: float | np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Share in [0, 1] of a pixel covered by the stripe ``|dist| < half_width`` (metres):
    the exact overlap of a box filter ``footprint`` metres wide centred at ``dist`` with the
    stripe, so thin stripes fade instead of aliasing."""
    fp = np.maximum(footprint, np.float32(1e-4))
    d = np.asarray(dist, dtype=np.float32)
    hw = np.asarray(half_width, dtype=np.float32)
    half = np.float32(0.5) * fp
    overlap = np.minimum(d + half, hw) - np.maximum(d - half, -hw)
    return (np.clip(overlap, 0.0, None) / fp).astype(np.float32)


def grid_lines(
    x: np.ndarray, period: float, line_width: float, footprint: np.ndarray
) -> np.ndarray:
    """Coverage in [0, 1] of thin lines every ``period`` metres (joints, mortar), anti-aliased
    and faded to their mean coverage ``line_width / period`` when unresolvable."""
    d = x - period * np.round(x / period)
    cov = stripe_coverage(d, 0.5 * line_width, footprint)
    w = octave_weight(1.0 / period, footprint)
    mean = line_width / period
    return (cov * w + mean * (1.0 - w)).astype(np.float32)


def cells(x: np.ndarray, period: float, offset: float = 0.0) -> np.ndarray:
    """Integer cell index of ``x`` on a lattice of ``period`` metres, shifted by ``offset``."""
    return np.floor((x - offset) / period).astype(np.int32)
