"""Where a trained depth net's error sits, and what the photometric loss says there
(docs/findings.md#the-day-prior-and-its-bounds).

    .venv/bin/python scripts/diagnose_depth.py errors artifacts/train_day/seed1024 data/synthnight
    .venv/bin/python scripts/diagnose_depth.py landscape artifacts/train_day/seed1024 data/synthnight

``errors``: AbsRel of the checkpoint on a split (dense GT, 40 m cap, median scaling, the
evaluate stage's protocol), broken down by GT depth bin, by image-row quarter (top first) and
into static / independently moving pixels (SynthNight's ``moving`` layer), with the mean
scaled prediction / GT per depth bin (> 1: predicted too far), and by local texture (the
luma's gradient at the net's input size, in four equal-count bins): is the error where the
frames have nothing for the photometric loss to match?

``landscape``: on the frames where the checkpoint fails on near static surfaces (GT < 5 m,
AbsRel > 0.5; "near_bad") and on the pixels it gets right (AbsRel < 0.3; "good"), the
per-pixel minimum photometric error over the two neighbouring frames (GT pose; SSIM + L1 as
in training) when the target is warped with depth = s x GT, for a range of s, at full
resolution and on images downsampled 2x, 4x and 8x. A minimum at s = 1 says the loss
prefers the true depth there; the slope between the prediction's s (about 2 for near_bad)
and 1 is the pull the loss exerts on a wrong estimate.

``masks``: for a STEPS checkpoint, a figure (``--out``) of a few night frames with the SIE's
illumination x, the enhanced frame the depth net sees, the bridge mask M_uc (white = weight 1)
and the AbsRel error map, and the mean M_uc weight per exposure region over the split.

    .venv/bin/python scripts/diagnose_depth.py masks artifacts/train_night/steps/seed1024 \
        data/synthnight --split night_test --out docs/figures/steps_masks.png

``objective``: md2's multi-scale photometric loss (the training loss without smoothness) with
the true poses (and, with ``--features <run>``, FeatDepth's feature-metric term with that run's
feature net), for the GT depth and for each checkpoint's median-scaled depth, on every 20th
triplet of day_train at the checkpoint's training size: which depth map the objective prefers
(docs/findings.md#the-day-prior-and-its-bounds); then scale 0's per-pixel minimum error (the two warped sources
and the identity automask) averaged by GT region (the depth bins of ``errors``, the pixels
beyond the cap, the sky): where each map wins or loses it (section 22). ``errors --split
day_train`` scores a run on the frames it trained on: fit against generalisation (section 22).

    .venv/bin/python scripts/diagnose_depth.py objective artifacts/train_day/seed1024 data/synthnight \
        /tmp/bounds/gt_depth

``night_statistics``: each day prior (the checkpoint and ``more``) on a night split, with its
own BatchNorm statistics (the day frames') and with statistics re-estimated on the night
training frames, over the 16 x 4 fixed batches the md2 night run of its seed calibrates on
(precise BN, no weight changed: AdaBN, Li et al. 2016); with ``--compare`` (a score folder per
seed, e.g. artifacts/scores/synthnight/md2/seed1024 ...) a paired bootstrap of each against the
night runs: how much of what night training buys is its BatchNorm statistics
(docs/findings.md#the-night-penalty). The DAG scores the same statistics as the report's row
``day_night_bn`` (stage score_day, with the fused inference net: equal up to float rounding).

    .venv/bin/python scripts/diagnose_depth.py night_statistics artifacts/train_day/seed1024 data/synthnight \
        artifacts/train_day/seed1 artifacts/train_day/seed2 --split night_test \
        --compare artifacts/scores/synthnight/md2/seed{1024,1,2}

``features``: for a run trained with FeatDepth's feature-metric term (``loss.feature_metric`` > 0)
or a ``feature_net`` pretraining run, what its feature net learned (docs/findings.md#the-day-prior-and-its-bounds): a figure (``--out``) of a few frames with the feature net's reconstruction, its first
feature map (the level the loss warps, unit-scaled per channel as the loss sees a batch of that
one frame) as its first three principal components in RGB, and that map's gradient magnitude
beside the image's; and, over the split, the mean gradient
of the image and of the unit-scaled features in the four texture bins of ``errors``: does the
feature map have slopes where the image has none (the discriminative term's purpose)?

    .venv/bin/python scripts/diagnose_depth.py features /tmp/fm/seed1024 data/synthnight \
        --out docs/figures/feature_metric.png

``errors``, ``landscape`` and ``objective`` need a dataset with dense GT, poses (``poses.txt``: one 3x4 camera-to-world matrix per
line) and, for ``errors``, the ``moving`` layer: SynthNight has all three.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from stages.datasets.schema import DatasetReader, scale_intrinsics  # noqa: E402
from stages.evaluation.tables_and_figures import colorize, error_to_rgb, image_grid  # noqa: E402
from stages.datasets.triplets import TripletDataset  # noqa: E402
from stages.depth.feature_metric import feature_metric_loss  # noqa: E402
from stages.depth.geometry import warp  # noqa: E402
from stages.depth.nets import MAX_DEPTH_M, MIN_DEPTH_M, depth_to_disp, disp_to_depth  # noqa: E402
from stages.depth.losses import per_pixel_min_reprojection, photometric_error  # noqa: E402
from stages.evaluation.metrics import DepthProtocol, align_prediction  # noqa: E402
from stages.evaluation.scoring import frame_batch, split_entries  # noqa: E402
from stages.methods.depth.md2 import multiscale_photometric_loss  # noqa: E402
from stages.methods.predictor import load_predictor  # noqa: E402

DEPTH_BINS_M = (0.0, 5.0, 10.0, 20.0, 40.0)
SCALES = (0.5, 0.7, 0.85, 1.0, 1.2, 1.4, 1.7, 2.0, 2.5, 3.0, 4.0)
NEAR_M, BAD, GOOD = 5.0, 0.5, 0.3
TEXTURE_BINS = 4


def scaled_prediction(predictor, reader: DatasetReader, seq: str, frame: str, cap_m: float):
    """(batch, GT (H, W) metres, median-scaled prediction (H, W), valid mask, per-pixel AbsRel)."""
    batch = frame_batch(reader, seq, frame)
    gt = batch["depth_gt"][0, 0].numpy()
    pred, valid, _ = align_prediction(predictor(batch)["depth"][0, 0].numpy(), gt, DepthProtocol(cap_m=cap_m))
    rel = np.abs(pred - gt) / np.maximum(gt, 1e-6)
    return batch, gt, pred, valid, rel


def errors(args: argparse.Namespace) -> None:
    predictor, reader = load_predictor(args.checkpoint), DatasetReader(args.data_dir)
    entries = split_entries(reader, args.split)[:: args.stride]
    sums: dict[str, list[float]] = {}  # name -> [sum of AbsRel, pixels, sum of pred / GT]

    def add(name: str, sel: np.ndarray, rel: np.ndarray, ratio: np.ndarray) -> None:
        acc = sums.setdefault(name, [0.0, 0, 0.0])
        acc[0] += float(rel[sel].sum())
        acc[1] += int(sel.sum())
        acc[2] += float(ratio[sel].sum())

    per_image = []
    texture_rel: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (texture, rel, GT < NEAR_M)
    for seq, frame in entries:
        batch, gt, pred, valid, rel = scaled_prediction(predictor, reader, seq, frame, args.cap_m)
        ratio = pred / np.maximum(gt, 1e-6)
        per_image.append(float(rel[valid].mean()))
        tex = local_texture(batch["gray"][0, 0, 0].numpy(), predictor.size)
        texture_rel.append((tex[valid], rel[valid], gt[valid] < NEAR_M))
        for lo, hi in zip(DEPTH_BINS_M, DEPTH_BINS_M[1:]):
            add(f"GT {lo:g}-{hi:g} m", valid & (gt >= lo) & (gt < hi), rel, ratio)
        rows = np.arange(gt.shape[0])[:, None] * 4 // gt.shape[0]
        for q in range(4):
            add(f"row quarter {q} (0 = top)", valid & (rows == q), rel, ratio)
        moving = reader.moving(seq, frame).astype(bool)
        for name, sel in (("static", ~moving), ("moving", moving)):
            add(name, valid & sel, rel, ratio)
            add(f"{name}, GT < {NEAR_M:g} m", valid & sel & (gt < NEAR_M), rel, ratio)
    total = sum(sums[f"GT {lo:g}-{hi:g} m"][1] for lo, hi in zip(DEPTH_BINS_M, DEPTH_BINS_M[1:]))
    print(f"{args.checkpoint}: {len(entries)} frames of {args.split}, AbsRel {np.mean(per_image):.3f} "
          f"(mean over images; {args.cap_m:g} m cap, median scaling)")
    print(f"{'pixels':<28} {'share':>6} {'AbsRel':>7} {'pred/GT':>8}")
    for name, (s, n, r) in sums.items():
        print(f"{name:<28} {n / total:6.3f} {s / max(n, 1):7.3f} {r / max(n, 1):8.2f}")
    tex, rel, near = (np.concatenate(parts) for parts in zip(*texture_rel))
    edges = np.quantile(tex, np.linspace(0.0, 1.0, TEXTURE_BINS + 1))
    print(f"by local texture at the net's input size {predictor.size[0]}x{predictor.size[1]} (mean |Sobel| "
          f"of the luma over 3x3 px; {TEXTURE_BINS} equal-count bins of the split's valid pixels, flattest first)")
    print(f"{'texture bin':<28} {'range':>15} {'AbsRel':>7} {'near share':>11} {'AbsRel near':>12}")
    for b in range(TEXTURE_BINS):
        sel = (tex >= edges[b]) & ((tex < edges[b + 1]) | (b == TEXTURE_BINS - 1))
        near_sel = sel & near
        near_rel = f"{rel[near_sel].mean():12.3f}" if near_sel.any() else f"{'-':>12}"
        print(f"{'bin ' + str(b):<28} {edges[b]:7.4f}-{edges[b + 1]:.4f} {rel[sel].mean():7.3f} "
              f"{near_sel.sum() / max(sel.sum(), 1):11.3f} {near_rel}")


def local_texture(gray: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Local texture strength of a frame as the depth net sees it.

    Args:
        gray: (H, W) float luma in [0, 1] at the stored resolution.
        size: (h, w) of the network input; the frame is area-resized to it first, because
            the photometric loss compares frames at that size (and coarser).

    Returns:
        (H, W) float32: mean Sobel gradient magnitude (luma per pixel of the net's input) over
        3x3 pixels of the net's input, resized back to (H, W) by nearest neighbour.
    """
    H, W = gray.shape
    small = cv2.resize(gray.astype(np.float32), (size[1], size[0]), interpolation=cv2.INTER_AREA)
    gx = cv2.Sobel(small, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(small, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    mag = cv2.blur(np.sqrt(gx * gx + gy * gy), (3, 3))
    return cv2.resize(mag, (W, H), interpolation=cv2.INTER_NEAREST)


def landscape(args: argparse.Namespace) -> None:
    predictor, reader = load_predictor(args.checkpoint), DatasetReader(args.data_dir)
    root = Path(args.data_dir)
    curves: dict[tuple[int, str], list[list[float]]] = {}
    for seq in sorted({s for s, _ in split_entries(reader, args.split)}):
        c2w = np.loadtxt(root / "sequences" / seq / "poses.txt").reshape(-1, 3, 4)
        c2w = np.concatenate([c2w, np.tile([[[0.0, 0.0, 0.0, 1.0]]], (len(c2w), 1, 1))], axis=1)
        K_full = reader.meta(seq).K_array
        frames = reader.meta(seq).frames
        for t in range(1, len(frames) - 1, args.stride):
            batch, gt, _, _, rel = scaled_prediction(predictor, reader, seq, frames[t], 1e9)
            moving = reader.moving(seq, frames[t]).astype(bool)
            known = (gt > 0) & ~moving
            masks = {"near_bad": known & (gt < NEAR_M) & (rel > BAD), "good": known & (gt < 40.0) & (rel < GOOD)}
            if masks["near_bad"].sum() < 50:
                continue
            target = batch["color"][:, 0]
            sources = [(frame_batch(reader, seq, frames[s])["color"][:, 0],
                        torch.from_numpy(np.linalg.inv(c2w[s]) @ c2w[t]).float()[None]) for s in (t - 1, t + 1)]
            depth = torch.from_numpy(np.where(gt > 0, gt, 1000.0)).float()[None, None]
            H, W = gt.shape
            for f in (1, 2, 4, 8):
                h, w = H // f, W // f
                K = torch.tensor(scale_intrinsics(K_full, w / W, h / H), dtype=torch.float32)
                tgt = F.interpolate(target, size=(h, w), mode="area")
                d = F.interpolate(depth, size=(h, w), mode="nearest")
                small = {k: F.interpolate(torch.from_numpy(m).float()[None, None], size=(h, w),
                                          mode="nearest")[0, 0].bool().numpy() for k, m in masks.items()}
                row = {k: [] for k in small}
                for s in SCALES:
                    err = torch.cat([photometric_error(warp(F.interpolate(src, size=(h, w), mode="area"), d * s, T, K)[0], tgt)
                                     for src, T in sources], dim=1).min(dim=1).values[0].numpy()
                    for k, m in small.items():
                        row[k].append(float(err[m].mean()) if m.any() else float("nan"))
                for k, values in row.items():
                    curves.setdefault((f, k), []).append(values)
    print("photometric error (min over 2 sources, GT pose) at depth = s x GT; rows: resolution, pixels")
    print(f"{'':<22}" + " ".join(f"{s:>6g}" for s in SCALES))
    for (f, k), rows in curves.items():
        print(f"{'1/' + str(f) + ' ' + k + f' (n={len(rows)})':<22}"
              + " ".join(f"{v:6.3f}" for v in np.nanmean(np.array(rows), axis=0)))


@torch.no_grad()
def objective(args: argparse.Namespace) -> None:
    """The training objective (md2's multi-scale photometric loss, true poses, no smoothness)
    of the GT depth and of each checkpoint's depth (median-scaled to the GT, so the metric
    poses fit it) on triplets of the split, at the checkpoint's training size."""
    predictors = [load_predictor(c) for c in [args.checkpoint, *args.more]]
    height, width = predictors[0].size
    reader = DatasetReader(args.data_dir)
    data = TripletDataset(args.data_dir, args.split, height=height, width=width, num_scales=4, with_gt=True)
    sizes = [(height >> s, width >> s) for s in range(4)]

    def pyramid(depth: torch.Tensor) -> list[torch.Tensor]:
        # depth (1, 1, H0, W0) metres, 0 = no GT (the sky: the far end of the range)
        d = F.interpolate(depth, size=(height, width), mode="nearest")
        d = torch.where(d > 0, d, torch.full_like(d, MAX_DEPTH_M)).clamp(MIN_DEPTH_M, MAX_DEPTH_M)
        disp = depth_to_disp(d)
        return [F.interpolate(disp, size=size, mode="area") for size in sizes]

    names = ["GT depth", *[str(c) for c in [args.checkpoint, *args.more]]]
    totals = {(mode, n): [] for mode in ("per_scale_sfm", "full") for n in names}
    feature_net = _feature_net(args.features)[0] if args.features else None
    feature_terms: dict[str, list[float]] = {n: [] for n in names}
    # scale 0's per-pixel minimum error, summed per GT-depth region: [sum, pixels] per (region, name)
    region_names = objective_region_names(args.cap_m)
    regions = {(r, n): [0.0, 0] for r in region_names for n in names}
    for i in range(0, len(data), args.stride):
        item = data[i]
        color, gt = item["color"][None], item["depth_gt"][None]
        target, sources = color[:, 0], [color[:, 1], color[:, 2]]
        poses = [item["pose_gt"][None, 1], item["pose_gt"][None, 2]]
        candidates = [pyramid(gt)]
        batch = frame_batch(reader, item["seq"], item["frame"])
        valid = (gt > 0) & (gt < args.cap_m)
        for predictor in predictors:
            pred = predictor(batch)["depth"]
            pred = F.interpolate(pred, size=gt.shape[-2:], mode="nearest")
            candidates.append(pyramid(pred * (gt[valid].median() / pred[valid].median())))
        for mode in ("per_scale_sfm", "full"):
            for name, disps in zip(names, candidates):
                out = multiscale_photometric_loss(target, sources, disps, poses, item["K"][None], smoothness=0.0,
                                                  resolution=mode)
                totals[(mode, name)].append(float(out["photometric"]))
        if feature_net is not None:
            with torch.no_grad():
                stems = feature_net.stems(color)
            for name, disps in zip(names, candidates):
                feature_terms[name].append(float(feature_metric_loss(stems, disps[0], poses, item["K"][None, 0],
                                                                     MIN_DEPTH_M, MAX_DEPTH_M)))
        region_of = objective_regions(F.interpolate(gt, size=(height, width), mode="nearest")[0, 0], args.cap_m)
        for name, disps in zip(names, candidates):
            err = scale0_min_error(target, sources, disps[0], poses, item["K"][0])
            for r, sel in region_of.items():
                regions[(r, name)][0] += float(err[sel].sum())
                regions[(r, name)][1] += int(sel.sum())
    print(f"md2's photometric loss with the true poses, {len(totals[('full', names[0])])} triplets of {args.split} "
          f"at {height}x{width} (lower = preferred by the objective)")
    for (mode, name), values in totals.items():
        print(f"{mode:<14} {name:<60} {np.mean(values):.5f}")
    if feature_net is not None:
        print(f"FeatDepth's feature-metric term with the true poses, the feature net of {args.features}")
        for name, values in feature_terms.items():
            print(f"{'feature_metric':<14} {name:<60} {np.mean(values):.5f}")
    pixels = {r: regions[(r, names[0])][1] for r in region_names}
    total = max(sum(pixels.values()), 1)
    print(f"scale 0 ({height}x{width}): mean per-pixel minimum error (two warped sources and the identity "
          f"automask) by GT region; which pixels each depth map wins or loses the objective on")
    for i, name in enumerate(names):
        print(f"  [{i}] {name}")
    print(f"{'region':<14} {'share':>6} " + " ".join(f"{'[' + str(i) + ']':>8}" for i in range(len(names))))
    for r in region_names:
        means = [regions[(r, n)][0] / max(regions[(r, n)][1], 1) for n in names]
        print(f"{r:<14} {pixels[r] / total:6.3f} " + " ".join(f"{m:8.5f}" for m in means))


def objective_region_bins(cap_m: float) -> list[tuple[float, float]]:
    """The depth bins of ``errors`` cut at ``cap_m``, with one more from the last edge to the cap
    when the cap lies beyond them (60 m for nuScenes and RobotCar): (lo, hi) metres."""
    edges = [e for e in DEPTH_BINS_M if e < cap_m] + [cap_m]
    return list(zip(edges, edges[1:]))


def objective_region_names(cap_m: float) -> list[str]:
    """The row names of the objective's region table, in order."""
    return [f"GT {lo:g}-{hi:g} m" for lo, hi in objective_region_bins(cap_m)] + ["beyond cap", "sky"]


def objective_regions(gt: torch.Tensor, cap_m: float) -> dict[str, torch.Tensor]:
    """Boolean (H, W) masks keyed by :func:`objective_region_names`: the depth bins up to
    ``cap_m`` (the pixels AbsRel counts), "beyond cap" (GT >= cap_m: in the loss, not in
    AbsRel) and "sky" (no GT); each pixel in exactly one. ``gt``: (H, W) metres, 0 = no GT."""
    masks = [(gt > 0) & (gt >= lo) & (gt < hi) for lo, hi in objective_region_bins(cap_m)]
    return dict(zip(objective_region_names(cap_m), [*masks, gt >= cap_m, gt <= 0]))


def scale0_min_error(target: torch.Tensor, sources: list[torch.Tensor], disp: torch.Tensor,
                     poses: list[torch.Tensor], K: torch.Tensor) -> torch.Tensor:
    """Monodepth2's per-pixel minimum at the finest scale: over the warped sources and the
    un-warped ones (the automask, with the training loss's tie offset), as
    :func:`~stages.methods.depth.md2.multiscale_photometric_loss` takes it at scale 0
    (:func:`~stages.depth.losses.per_pixel_min_reprojection`, the training loss's own minimum).

    Args:
        target: (1, 3, H, W) in [0, 1]; sources: frames like it; disp: (1, 1, H, W) in [0, 1];
        poses: (1, 4, 4) ``T_target_to_source`` per source; K: (3, 3) pixels at (H, W).

    Returns:
        (H, W) error (SSIM + L1 mix of :func:`photometric_error`).
    """
    depth = disp_to_depth(disp)
    warped = torch.cat([photometric_error(warp(src, depth, T, K)[0], target) for src, T in zip(sources, poses)], dim=1)
    identity = torch.cat([photometric_error(src, target) for src in sources], dim=1)
    return per_pixel_min_reprojection(warped, identity)[0][0, 0]


def masks(args: argparse.Namespace) -> None:
    predictor, reader = load_predictor(args.checkpoint), DatasetReader(args.data_dir)
    if not predictor.with_mask:
        raise SystemExit(f"{args.checkpoint}: method {predictor.method!r} has no bridge mask (a STEPS checkpoint is needed)")
    entries = split_entries(reader, args.split)[:: args.stride]
    protocol = DepthProtocol(cap_m=args.cap_m)
    names = ("normal", "under", "over")  # the regions layer's codes 0, 1, 2 (stages/imaging.py)
    weight_sum, pixels = np.zeros(3), np.zeros(3)
    rows = []
    shown = set(np.linspace(0, len(entries) - 1, 3).round().astype(int).tolist())
    for k, (seq, frame) in enumerate(entries):
        batch = frame_batch(reader, seq, frame)
        out = predictor(batch)
        size = batch["color"].shape[-2:]
        mask = F.interpolate(out["bridge_mask"], size=size, mode="bilinear", align_corners=False)[0, 0].numpy()
        regions = reader.regions(seq, frame)
        for code in range(3):
            weight_sum[code] += float(mask[regions == code].sum())
            pixels[code] += int((regions == code).sum())
        if k in shown:
            x = F.interpolate(out["illumination"], size=size, mode="bilinear", align_corners=False)[0, 0].numpy()
            enhanced = (F.interpolate(out["enhanced"], size=size, mode="bilinear", align_corners=False)[0]
                        .permute(1, 2, 0).clamp(0, 1).numpy() * 255).round().astype(np.uint8)
            pred = out["depth"][0, 0].numpy()
            gt = batch["depth_gt"][0, 0].numpy()
            rows.append([(f"{seq} {frame}", reader.rgb(seq, frame)), ("illumination x", colorize(x, 0, 1, "gray")),
                         ("enhanced I / x", enhanced), ("M_uc (white = 1)", colorize(mask, 0, 1, "gray")),
                         ("AbsRel 0-0.5", error_to_rgb(pred, gt, protocol, f"{seq} {frame}"))])
    for code, name in enumerate(names):
        if pixels[code]:
            print(f"mean M_uc weight, {name}-exposed pixels ({pixels[code] / pixels.sum():.1%} of all): "
                  f"{weight_sum[code] / pixels[code]:.3f}")
    print(f"mean M_uc weight, all pixels: {weight_sum.sum() / pixels.sum():.3f}")
    if args.out:
        image_grid(rows, args.out, title=f"{args.checkpoint}: SIE and bridge mask on {args.split}")
        print(f"wrote {args.out}")


def night_statistics(args: argparse.Namespace) -> None:
    import json

    from stages.dag.evaluate import NIGHT_STATISTICS_VARIANT
    from stages.methods.training_data import calibration_inputs
    from stages.evaluation.statistics import align_images, paired_bootstrap
    from stages.tooling.pipeline import load_stage_config
    from stages.training.batchnorm import recalibrated_batchnorm

    reader = DatasetReader(args.data_dir)
    entries = split_entries(reader, args.split)[:: args.stride]
    keys = [f"{seq}/{frame}" for seq, frame in entries]
    rows: dict[str, dict[str, dict[str, float]]] = {"own": {}, "night": {}}
    for checkpoint in [args.checkpoint, *args.more]:
        predictor = load_predictor(checkpoint, fast=False)  # the plain net: its statistics are read at each call
        seed = predictor.cfg.engine.seed
        night = load_stage_config("train_night", args.params, {"init": "scratch"}, variant=NIGHT_STATISTICS_VARIANT,
                                  seed=seed)
        inputs = calibration_inputs(night, args.data_dir)

        def abs_rel() -> dict[str, float]:
            out = {}
            for k, (seq, frame) in zip(keys, entries):
                _, _, _, valid, rel = scaled_prediction(predictor, reader, seq, frame, args.cap_m)
                out[k] = float(rel[valid].mean())
            return out

        name = f"seed{seed}"
        rows["own"][name] = abs_rel()
        with recalibrated_batchnorm({"depth.encoder": predictor.depth.encoder}, inputs):
            rows["night"][name] = abs_rel()
        print(f"{checkpoint} ({name}): AbsRel on {len(keys)} frames of {args.split}: own statistics "
              f"{np.mean(list(rows['own'][name].values())):.3f}, statistics of {night.data.train_split} "
              f"{np.mean(list(rows['night'][name].values())):.3f}", flush=True)
    _, own = align_images(rows["own"], keys)
    _, adapted = align_images(rows["night"], keys)
    d = paired_bootstrap(adapted, own, paired_seeds=True)
    print(f"night statistics - own: {d.difference:+.3f} [{d.low:+.3f}, {d.high:+.3f}] (paired over seeds and images)")
    if args.compare:
        if len(args.compare) != adapted.shape[0]:
            raise SystemExit(f"--compare: {len(args.compare)} score folders for {adapted.shape[0]} day priors (one per seed, same order)")
        runs = {}
        for folder in args.compare:
            split_rows = json.loads((Path(folder) / "per_image.json").read_text())[args.split]["dense"]
            runs[folder] = {f"{r['seq']}/{r['frame']}": float(r["abs_rel"]) for r in split_rows}
        _, trained = align_images(runs, keys)
        d = paired_bootstrap(trained, adapted, paired_seeds=True)
        print(f"{', '.join(args.compare)}: AbsRel {trained.mean():.3f}; minus the day priors with night statistics: "
              f"{d.difference:+.3f} [{d.low:+.3f}, {d.high:+.3f}] (paired over seeds and images)")


def features(args: argparse.Namespace) -> None:
    """The feature net of a ``loss.feature_metric`` run on the split (see the module docstring)."""
    from stages.depth.feature_metric import unit_scale

    net, file, cfg = _feature_net(args.checkpoint)
    reader = DatasetReader(args.data_dir)
    entries = split_entries(reader, args.split)[:: args.stride]
    size = (cfg.data.height, cfg.data.width)
    textures, image_grads, feature_grads, rows = [], [], [], []
    shown = set(np.linspace(0, len(entries) - 1, 3).round().astype(int).tolist())
    for k, (seq, frame) in enumerate(entries):
        small = cv2.resize(reader.rgb(seq, frame), (size[1], size[0]), interpolation=cv2.INTER_AREA)
        x = torch.from_numpy(small).permute(2, 0, 1)[None].float() / 255.0
        with torch.no_grad():
            _, stems, recon = net(x[:, None])
        f = unit_scale(stems[:, 0])[0]  # as the loss sees a batch of this one frame
        # gradient magnitudes on the feature grid (h, w); the image area-resized to it
        i_grad = _gradient_magnitude(F.interpolate(x, size=f.shape[-2:], mode="area")[0])
        f_grad = _gradient_magnitude(f)
        texture = cv2.resize(local_texture(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY) / 255.0, size),
                             (f.shape[-1], f.shape[-2]), interpolation=cv2.INTER_AREA)
        textures.append(texture.ravel())
        image_grads.append(i_grad.ravel())
        feature_grads.append(f_grad.ravel())
        if k in shown:
            top_i, top_f = (max(float(np.quantile(g, 0.99)), 1e-6) for g in (i_grad, f_grad))
            rows.append([(f"{seq} {frame}", small),
                         ("feature net's reconstruction", (recon[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)),
                         ("first feature map, 3 PCs", _principal_rgb(f)),
                         ("|grad image|", colorize(i_grad, 0, top_i, "gray")),
                         ("|grad features| (unit scale)", colorize(f_grad, 0, top_f, "gray"))])
    texture, i_all, f_all = (np.concatenate(v) for v in (textures, image_grads, feature_grads))
    edges = np.quantile(texture, np.linspace(0, 1, TEXTURE_BINS + 1))
    bins = np.clip(np.searchsorted(edges, texture, side="right") - 1, 0, TEXTURE_BINS - 1)
    print(f"{file}: mean gradient magnitude on the first feature map's grid, {len(entries)} frames of {args.split}, "
          f"by texture quarter of the frame (flattest first)")
    print(f"{'texture bin':<12} {'image':>8} {'features':>9} {'ratio':>7}")
    for b in range(TEXTURE_BINS):
        img_mean, f_mean = float(i_all[bins == b].mean()), float(f_all[bins == b].mean())
        print(f"{b:<12} {img_mean:8.4f} {f_mean:9.4f} {f_mean / max(img_mean, 1e-9):7.1f}")
    if args.out:
        image_grid(rows, args.out, title=f"{file}: feature net on {args.split}")
        print(f"wrote {args.out}")


def _feature_net(path: str):
    """(net in eval mode, file, its run's config) of a feature_net run or of a depth run with
    the feature-metric term (stages.methods.upstream_checkpoints.load_feature_net), or exit naming the file."""
    from stages.methods.upstream_checkpoints import load_feature_net
    from stages.training import CheckpointError

    try:
        return load_feature_net(path)
    except CheckpointError as exc:
        raise SystemExit(str(exc)) from exc


def _gradient_magnitude(x: torch.Tensor) -> np.ndarray:
    """(h, w) channel-mean of |forward difference| in u and v (0 at the last column / row) of a
    (C, h, w) map."""
    gx = torch.zeros_like(x)
    gy = torch.zeros_like(x)
    gx[:, :, :-1] = (x[:, :, 1:] - x[:, :, :-1]).abs()
    gy[:, :-1, :] = (x[:, 1:, :] - x[:, :-1, :]).abs()
    return (gx + gy).mean(0).numpy()


def _principal_rgb(f: torch.Tensor) -> np.ndarray:
    """(h, w, 3) uint8: a (C, h, w) map's first three principal components over its pixels, each
    stretched to its 1-99% range."""
    c, h, w = f.shape
    flat = f.reshape(c, -1).T.double()
    flat = flat - flat.mean(0, keepdim=True)
    _, _, v = torch.linalg.svd(flat, full_matrices=False)
    pcs = (flat @ v[:3].T).numpy()
    lo, hi = np.quantile(pcs, 0.01, axis=0), np.quantile(pcs, 0.99, axis=0)
    pcs = np.clip((pcs - lo) / np.maximum(hi - lo, 1e-9), 0, 1)
    return (pcs.reshape(h, w, 3) * 255).round().astype(np.uint8)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=("errors", "landscape", "masks", "objective", "night_statistics", "features"))
    parser.add_argument("checkpoint", help="best.pt of a depth stage, or its output folder")
    parser.add_argument("data_dir")
    parser.add_argument("more", nargs="*", help="objective: further checkpoints to compare")
    parser.add_argument("--split", default="", help="default: day_test (objective: day_train)")
    parser.add_argument("--stride", type=int, default=0, help="every n-th frame (default: landscape 8, else 1)")
    parser.add_argument("--cap-m", type=float, default=40.0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="", help="masks, features: the figure to write (PNG)")
    parser.add_argument("--params", default="params.yaml", help="night_statistics: the params of the night runs")
    parser.add_argument("--compare", nargs="*", default=[], help="night_statistics: the night runs' score folders, one per seed")
    parser.add_argument("--features", default="", help="objective: also the feature-metric term, with this run's feature net")
    args = parser.parse_args(argv)
    args.stride = args.stride or {"landscape": 8, "objective": 20}.get(args.what, 1)
    args.split = args.split or ("day_train" if args.what == "objective" else "day_test")
    torch.set_num_threads(args.threads)
    {"errors": errors, "landscape": landscape, "masks": masks, "objective": objective,
     "night_statistics": night_statistics, "features": features}[args.what](args)
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))
