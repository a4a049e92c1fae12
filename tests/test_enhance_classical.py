import cv2
import numpy as np
import pytest
import torch
from skimage import exposure

from stages.enhance.classical import (
    apply_lut,
    clahe,
    clip_histogram,
    denoise_nlm,
    equalize_hist,
    lut_from_histogram,
    mcie,
    mcie_lut,
    mcie_torch,
)


def dark_image(h=32, w=40, seed=0):
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w]
    base = 20 + 15 * np.sin(u / 5.0) * np.cos(v / 4.0)
    img = np.stack([base, base * 0.8, base * 0.6], -1) + rng.normal(0, 3, (h, w, 3))
    img[h // 2 : h // 2 + 4, w // 2 : w // 2 + 4] = 250  # a lamp
    return np.clip(img, 0, 255).round().astype(np.uint8)


def test_equalize_hist_modes():
    img = dark_image()
    per = equalize_hist(img, mode="rgb")
    for c in range(3):
        assert np.array_equal(per[..., c], cv2.equalizeHist(np.ascontiguousarray(img[..., c])))
    luma = equalize_hist(img)
    assert luma.shape == img.shape and luma.dtype == np.uint8
    assert luma.mean() > img.mean() + 30  # a dark image is brightened
    gray = np.repeat(img[..., :1], 3, axis=-1)  # R = G = B: luma HE is HE of that channel
    assert np.abs(equalize_hist(gray).astype(int) - cv2.equalizeHist(np.ascontiguousarray(gray[..., 0]))[..., None]).max() <= 1
    with pytest.raises(ValueError, match="mode 'hsv'"):
        equalize_hist(img, mode="hsv")
    with pytest.raises(ValueError, match=r"equalize_hist: expected an \(H, W, 3\) uint8 RGB image"):
        equalize_hist(img.astype(np.float32))


def test_clahe_is_opencv_and_differs_from_skimage():
    img = dark_image(64, 64)
    gray = np.repeat(img[..., :1], 3, axis=-1)
    ours = clahe(gray, clip_limit=2.0, grid=4)[..., 0]
    ref = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(4, 4)).apply(np.ascontiguousarray(gray[..., 0]))
    assert np.abs(ours.astype(int) - ref.astype(int)).max() <= 1  # YCrCb round trip
    # scikit-image at "the same" settings (16 px tiles, its default clip) is another image
    sk = exposure.equalize_adapthist(gray[..., 0], kernel_size=16, clip_limit=0.01)
    sk8 = np.round(sk * 255).astype(int)
    assert np.abs(sk8 - ref.astype(int)).mean() > 5
    with pytest.raises(ValueError, match="clip_limit must be > 0"):
        clahe(img, clip_limit=0)


def test_clip_histogram_known_values():
    out = clip_histogram(np.array([10.0, 0.0, 0.0, 2.0]), limit=4.0)
    assert out.tolist() == [5.5, 1.5, 1.5, 3.5]  # overflow 6 spread as 1.5 per bin


def test_clip_histogram_sums_and_limit():
    rng = np.random.default_rng(1)
    hist = np.bincount(rng.integers(0, 40, 5000), minlength=256).astype(float)
    limit = 0.004 * 5000
    clipped = np.minimum(hist, limit)
    assert clipped.max() <= limit  # no bin above the clip before redistribution
    out = clip_histogram(hist, limit)
    assert out.sum() == pytest.approx(5000)  # after redistribution the histogram still sums to the pixels
    overflow = (hist - clipped).sum()
    assert out.max() <= limit + overflow / 256 + 1e-9
    assert np.allclose(out - clipped, overflow / 256)
    with pytest.raises(ValueError, match="limit must be > 0"):
        clip_histogram(hist, 0.0)


def test_mcie_lut_on_a_flat_histogram():
    # every value exactly 10 times: 10 / 2560 = 0.0039 < 0.004, so nothing is clipped
    values = np.repeat(np.arange(256, dtype=np.uint8), 10).reshape(64, 40)
    frame = np.stack([values] * 3, -1)
    lut = mcie_lut(frame)
    expected = np.round(255 * (np.arange(256) + 1) / 256).astype(np.uint8)
    assert lut.shape == (3, 256) and lut.dtype == np.uint8
    assert np.array_equal(lut[0], expected)


def test_mcie_lut_monotonic_and_same_across_frames():
    f0, f1, f2 = dark_image(seed=0), dark_image(seed=1) // 2, dark_image(seed=2)
    lut = mcie_lut(f0)
    assert np.all(np.diff(lut.astype(int), axis=1) >= 0)
    assert np.all(lut[:, 255] == 255)
    out = mcie([f0, f1, f2])
    assert np.array_equal(out[0], apply_lut(f0, lut))
    assert np.array_equal(out[1], apply_lut(f1, lut))  # frame 0's mapping, not f1's own
    assert not np.array_equal(out[1], apply_lut(f1, mcie_lut(f1)))
    # clipping limits the gain: a step is at most 255 * (0.004 + overflow / 256 / pixels) + 1
    # (rounding) <= 255 * (0.004 + 1 / 256) + 1 < 4, where plain HE of this dark frame jumps far more
    assert np.diff(lut.astype(int), axis=1).max() <= 3
    he_lut = np.diff(np.cumsum(np.bincount(f0[..., 0].ravel(), minlength=256)) * 255 // f0[..., 0].size)
    assert he_lut.max() > 10
    with pytest.raises(ValueError, match="clip_ratio must be in"):
        mcie([f0], clip_ratio=0.0)
    with pytest.raises(ValueError, match="no frames"):
        mcie([])


def test_lut_from_histogram_per_row():
    h1 = np.zeros(256)
    h1[10] = 100
    h2 = np.zeros(256)
    h2[200] = 400
    luts = lut_from_histogram(np.stack([h1, h2]))
    assert np.array_equal(luts[0], lut_from_histogram(h1))
    assert np.array_equal(luts[1], lut_from_histogram(h2))


def test_mcie_torch_matches_numpy():
    rng = np.random.default_rng(3)
    frames = [[dark_image(12, 16, seed=int(rng.integers(1000))) for _ in range(3)] for _ in range(2)]
    frames[1] = [f // 3 for f in frames[1]]  # a second batch element with other statistics
    x = torch.from_numpy(np.asarray(frames)).permute(0, 1, 4, 2, 3).float() / 255.0
    out = mcie_torch(x)
    assert out.shape == x.shape and out.dtype == torch.float32
    for b in range(2):
        ref = mcie(frames[b])
        for f in range(3):
            got = (out[b, f].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()
            assert np.array_equal(got, ref[f])
    # quantisation: inputs off the k/255 grid give the same result as their rounded values
    jitter = (x + 0.3 / 255).clamp(0, 1)
    assert torch.equal(mcie_torch(jitter), out)
    with pytest.raises(ValueError, match=r"expected \(B, F, 3, H, W\)"):
        mcie_torch(x[:, 0])


def test_denoise_nlm_reduces_noise_and_keeps_colour():
    rng = np.random.default_rng(4)
    img = np.zeros((32, 32, 3))
    img[..., 0] = 180
    img[..., 2] = 40
    noisy = np.clip(img + rng.normal(0, 12, img.shape), 0, 255).astype(np.uint8)
    out = denoise_nlm(noisy, strength=15)
    assert out.shape == noisy.shape and out.dtype == np.uint8
    assert out[..., 0].std() < noisy[..., 0].std() / 2
    assert out[..., 0].mean() == pytest.approx(noisy[..., 0].mean(), abs=4)  # red stays red
    assert out[..., 2].mean() == pytest.approx(noisy[..., 2].mean(), abs=4)
    with pytest.raises(ValueError, match="strength must be >= 0"):
        denoise_nlm(noisy, strength=-1)
