"""SynthNight night frames have what they claim: exposure labels that agree with the pixels,
signal-dependent sensor noise, frame-to-frame illumination changes, two distinct looks whose
grayscale statistics fall in the ranges measured on real night frames."""
import dataclasses

import numpy as np
import pytest

from stages.config import build
from stages.datasets import realism
from stages.datasets.synthnight import camera, looks
from stages.datasets.synthnight.sequence import build_renderer
from stages.imaging import luminance
from stages.dag.generate import GenerateConfig, plan, smoke_config


def _night_jobs(cfg):
    return [j for j in plan(cfg) if j.condition == "night"]


def _render(job, i, with_day=False, noise_seed=0):
    r = build_renderer(job)
    look = looks.NIGHT_LOOKS[job.look]
    return r.render(i, "night", look, looks.DAY, np.random.default_rng([noise_seed, i]), with_day=with_day)


@pytest.fixture(scope="module")
def smoke_frames():
    out = {}
    for job in _night_jobs(smoke_config())[:4]:
        out.setdefault(job.look, []).extend(_render(job, i) for i in (1, 4))
    return out


def test_both_looks_are_planned_and_differ(smoke_frames):
    assert set(smoke_frames) == {"nuscenes", "robotcar"}
    mean = {k: np.mean([f.rgb.reshape(-1, 3).mean(0) for f in v], axis=0) for k, v in smoke_frames.items()}
    # sodium lamps: robotcar is brighter and much more orange (red over blue)
    assert mean["robotcar"].mean() > 1.5 * mean["nuscenes"].mean()
    red_blue = {k: m[0] / m[2] for k, m in mean.items()}
    assert red_blue["robotcar"] > 1.3 and red_blue["robotcar"] > 1.1 * red_blue["nuscenes"], red_blue


def test_exposure_labels_are_substantial_and_agree_with_pixels(smoke_frames):
    for look, frames in smoke_frames.items():
        regions = np.stack([f.regions for f in frames])
        gray = np.stack([luminance(f.rgb) for f in frames])
        under, over = regions == 1, regions == 2
        assert under.mean() > (0.05 if look == "nuscenes" else 0.02), look
        assert over.mean() > 0.001, look
        # under-labelled pixels are dark, over-labelled ones near 255, the rest in between
        assert np.median(gray[under]) < 0.06, look
        assert np.median(gray[over]) > 0.93, look
        assert (gray[over] > 0.8).mean() > 0.9, look
        normal = regions == 0
        assert 0.05 < np.median(gray[normal]) < 0.9, look


def test_noise_variance_grows_with_signal():
    job = _night_jobs(smoke_config())[1]  # robotcar: a wide range of signal levels
    shot = looks.NIGHT_LOOKS[job.look].sensor.shot
    frames = [_render(job, 3, noise_seed=k) for k in range(10)]
    gamma = looks.NIGHT_LOOKS[job.look].sensor.gamma
    lin = np.stack([(f.rgb.astype(np.float64) / 255) ** gamma for f in frames])  # (N, H, W, 3)
    clean = frames[0].clean.astype(np.float64) ** gamma
    assert all(np.array_equal(frames[0].clean, f.clean) for f in frames), "the scene must not change"
    mean, var = clean.ravel(), lin.var(axis=0, ddof=1).ravel()
    ok = (mean > 0.02) & (mean < 0.7)
    a, b = np.polyfit(mean[ok], var[ok], 1)
    assert a > 0
    # the fitted slope is the sensor's shot-noise coefficient (quantisation adds a little)
    assert 0.6 * shot < a < 1.6 * shot, (a, shot)
    # brighter pixels are noisier
    lo, hi = (mean > 0.02) & (mean < 0.08), (mean > 0.3) & (mean < 0.7)
    assert var[hi].mean() > 2 * var[lo].mean()


def test_sensor_noise_model_known_values():
    rng = np.random.default_rng(0)
    signal = np.full((200, 200, 3), 0.25, dtype=np.float32)
    noisy = camera.add_noise(signal, 1e-3, 1e-4, rng)
    assert noisy.var() == pytest.approx(1e-3 * 0.25 + 1e-4, rel=0.05)
    assert noisy.mean() == pytest.approx(0.25, abs=1e-3)
    # gamma and clipping of the display curve
    np.testing.assert_allclose(camera.to_display(np.array([-1.0, 0.0, 0.25, 1.0, 2.0]), 2.0),
                               [0.0, 0.0, 0.5, 1.0, 1.0], atol=1e-6)


def test_illumination_changes_from_frame_to_frame():
    job = next(j for j in _night_jobs(smoke_config()) if j.look == "robotcar")
    r = build_renderer(job)
    look = looks.NIGHT_LOOKS[job.look]
    smooth_only = dataclasses.replace(look, ae_step=0.0)
    drift = [r._exposure_drift(i, smooth_only) for i in range(60)]  # a 6-second stretch
    assert np.ptp(drift) > 0.3 * look.exposure_drift
    assert max(abs(a - b) for a, b in zip(drift, drift[1:])) < 0.05  # slow wander, not flicker
    assert all(np.exp(-look.exposure_drift) <= d <= np.exp(look.exposure_drift) for d in drift)
    # the auto-exposure's discrete steps: a quarter stop away from the set point and back,
    # about ae_step_rate_hz times a second, never further than one step
    assert look.ae_step > 0 and look.ae_step_rate_hz > 0
    levels = np.array([r._exposure_steps(i, look) for i in range(400)]) / look.ae_step
    assert set(np.round(levels, 9)) <= {-1.0, 0.0, 1.0} and {-1.0, 1.0} & set(np.round(levels, 9))
    changes = np.count_nonzero(np.diff(levels))
    expected = 399 * look.ae_step_rate_hz / r.fps
    assert 0.5 * expected < changes < 1.5 * expected, (changes, expected)
    assert not np.any(np.abs(np.diff(levels)) > 1.0)  # -1 <-> +1 only through the set point
    full = np.array([r._exposure_drift(i, look) for i in range(60)])
    np.testing.assert_allclose(full, np.array(drift) * np.exp(levels[:60] * look.ae_step), rtol=1e-6)
    # with every lamp flickering, the lamps' intensities change between frames
    flick = dataclasses.replace(look, flicker_prob=1.0)
    gb = r.geometry(2)
    levels = [[li.intensity for li in r.night_lights(gb, i, flick)[0] if li.glossy] for i in range(6)]
    assert len(levels[0]) > 0
    assert len({tuple(np.round(lv, 6)) for lv in levels}) > 1


def test_matched_day_frame_shows_the_same_view():
    job = next(j for j in _night_jobs(smoke_config()) if j.split == "night_test")
    night = _render(job, 2, with_day=True)
    r = build_renderer(job)
    day = r.render(2, "day", None, looks.DAY, np.random.default_rng(5))
    assert night.day_rgb is not None and night.day_rgb.shape == night.rgb.shape
    # same scene and pose: identical geometry, the day images differ only by sensor noise
    assert np.array_equal(night.depth, day.depth) and np.array_equal(night.pose, day.pose)
    assert np.abs(night.day_rgb.astype(float) - day.rgb.astype(float)).mean() < 3.0
    assert luminance(night.day_rgb).mean() > 2 * luminance(night.rgb).mean()


def test_statistics_fall_in_the_real_ranges_per_look():
    # the default profile's resolution: the looks are tuned there
    cfg = build(GenerateConfig, {}, "generate")
    jobs = [j for j in _night_jobs(cfg) if j.split in ("night_val", "night_test")]
    per_look = {}
    for job in jobs:
        for i in (5, 30):
            f = _render(job, i, noise_seed=1)
            per_look.setdefault(job.look, []).append(realism.image_statistics(luminance(f.rgb)))
    assert set(per_look) == {"nuscenes", "robotcar"}
    for look, stats in per_look.items():
        summary = realism.summarise(stats)
        within = realism.check_against_reference(summary, look)
        assert all(within.values()), (look, {k: (round(summary[k], 4), realism.reference_bounds(look)[k])
                                             for k, ok in within.items() if not ok})


def test_lens_flare_ghost_lies_opposite_the_source_through_the_centre():
    h, w = 41, 81
    signal = np.zeros((h, w, 3), np.float32)
    signal[10, 60] = 50.0  # a saturated point source up and right of the centre (20, 40)
    flat = camera.Sensor(psf_sigma_px=0.0, bloom_threshold=1.0)
    ghosted = dataclasses.replace(flat, ghosts=((-0.5, 0.0, 0.1),))
    ghost = camera.optics(signal, ghosted) - camera.optics(signal, flat)
    row, col = np.unravel_index(np.argmax(ghost[..., 0]), (h, w))
    # centre offset (-10, +20) lands at -0.5 x that: (+5, -10) from the centre
    assert (row, col) == (25, 30)
    assert ghost[row, col, 0] == pytest.approx(0.1 * 49.0, rel=1e-5)
    # nothing below the threshold makes a ghost
    dim = np.full((h, w, 3), 0.5, np.float32)
    np.testing.assert_array_equal(camera.optics(dim, ghosted), camera.optics(dim, flat))


def test_motion_blur_smears_along_the_ego_motion():
    job = next(j for j in _night_jobs(smoke_config()) if j.look == "robotcar")
    r = build_renderer(job)
    look = looks.NIGHT_LOOKS[job.look]
    assert look.shutter_s > 0 and looks.NIGHT_LOOKS["nuscenes"].shutter_s > 0
    gb = r.geometry(3)
    # the middle of an odd number of instants is the frame's own time: no displacement there
    offsets = r.shutter_offsets(gb, 3, look.shutter_s, 3)
    assert np.abs(offsets[1]).max() < 1e-3
    # the two halves of the shutter move a pixel in opposite directions, by about the same
    # amount (the ego motion is smooth; near points move faster as they approach), and twice the shutter smears about twice as far
    np.testing.assert_allclose(offsets[0], -offsets[2], rtol=0.1, atol=0.05)
    double = r.shutter_offsets(gb, 3, 2 * look.shutter_s, 3)
    np.testing.assert_allclose(double[2], 2 * offsets[2], rtol=0.1, atol=0.05)
    # forward motion: near surfaces smear further than far ones, the sky hardly at all
    smear = np.hypot(*(offsets[2] - offsets[0]).transpose(2, 0, 1))
    near, far = (gb.t < 8.0) & gb.hit, (gb.t > 40.0) & gb.hit
    assert near.any() and far.any() and (~gb.hit).any()
    assert np.median(smear[near]) > 3 * np.median(smear[far])
    assert np.median(smear[~gb.hit]) < 0.5
    # the blur averages the frame over the shutter: a uniform image stays uniform, a zero
    # shutter changes nothing, and a blurred frame keeps its depth and exposure while its
    # detail (the image's gradient energy) drops
    flat = np.full((r.height, r.width, 3), 0.3, np.float32)
    np.testing.assert_allclose(r.motion_blur(gb, 3, flat, look.shutter_s), flat, atol=1e-6)
    radiance = np.random.default_rng(0).random((r.height, r.width, 3), dtype=np.float32)
    assert np.array_equal(r.motion_blur(gb, 3, radiance, 0.0), radiance)
    blurred = r.motion_blur(gb, 3, radiance, look.shutter_s)
    assert blurred.mean() == pytest.approx(radiance.mean(), rel=0.02)
    assert np.abs(np.diff(blurred, axis=1)).mean() < 0.8 * np.abs(np.diff(radiance, axis=1)).mean()
    sharp = r.render(3, "night", dataclasses.replace(look, shutter_s=0.0), looks.DAY, np.random.default_rng(1),
                     with_day=True)
    moving = r.render(3, "night", look, looks.DAY, np.random.default_rng(1), with_day=True)
    assert np.array_equal(sharp.depth, moving.depth) and np.array_equal(sharp.pose, moving.pose)
    assert not np.array_equal(sharp.rgb, moving.rgb)
    # the matched day rendering has a short shutter: the same with or without the night's blur
    assert np.array_equal(sharp.day_rgb, moving.day_rgb)
