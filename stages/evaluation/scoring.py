"""Scoring: run a depth predictor over one split of a dataset and score it against one GT kind
under a :class:`~stages.evaluation.metrics.DepthProtocol` (the protocol itself, its valid mask,
alignment and per-image metrics live in :mod:`stages.evaluation.metrics`).

A *predictor* is a callable ``predict_fn(batch) -> depth`` where ``batch`` has the triplet
dataset's keys for ``frame_ids=(0,)`` (see the project conventions) and ``depth`` is a
torch tensor (B, 1, h, w) in metres at any resolution (it is resized to the GT size here).
A predictor may instead return a dict ``{"depth": (B, 1, h, w), "enhanced": (B, 3, h, w)
in [0, 1]}`` when it has an enhancer whose output the report should show.

GT is read here from the dataset at its stored resolution, never from the batch, so every
method is scored against the same pixels whatever resolution it predicts at.
:func:`evaluate_predictions` scores one GT kind; :func:`evaluate_split` scores several
(dense and sparse) from one prediction per frame.

Batches: by default :func:`frame_batches` builds them from the stored frames (full stored
resolution, B = 1, keys ``color``, ``gray``, ``K``, ``depth_gt``, ``lidar_gt``,
``regions``, ``seq``, ``frame``). A predictor trained at a lower resolution resizes its
input itself (and must use ``batch["K"]`` consistently), or the caller passes its own
``batches`` iterable built with the triplet dataset.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Iterable, Iterator, Literal, Mapping, Sequence

import numpy as np
import torch
from tqdm import tqdm

from stages import io
from stages.datasets.schema import DatasetReader, SchemaError, scale_intrinsics, validate_entries
from stages.evaluation.metrics import DepthProtocol, EvaluationError, aggregate, evaluate_image
from stages.imaging import RegionThresholds, luma, regions_from_intensity

GT_LAYERS = {"dense": "depth", "sparse": "lidar"}
PredictFn = Callable[[dict], "torch.Tensor | Mapping[str, torch.Tensor]"]


def split_entries(reader: DatasetReader, split: str, max_images: int = 0) -> list[tuple[str, str]]:
    """The split's (seq, frame) entries, checked against meta.json; the first ``max_images``
    when it is > 0 (a fixed, reproducible subset: the split file's order)."""
    entries = reader.split(split)
    validate_entries(reader, entries, split)
    return entries[:max_images] if max_images > 0 else entries


def has_gt(reader: DatasetReader, entries: Sequence[tuple[str, str]], gt_kind: str) -> bool:
    """Whether every sequence in ``entries`` has the GT layer of ``gt_kind``."""
    layer = _gt_layer(gt_kind)
    seqs = {seq for seq, _ in entries}
    return bool(seqs) and all(reader.has(seq, layer) for seq in seqs)


def _gt_layer(gt_kind: str) -> str:
    if gt_kind not in GT_LAYERS:
        raise ValueError(f"gt_kind {gt_kind!r} is not one of {sorted(GT_LAYERS)}")
    return GT_LAYERS[gt_kind]


def frame_batch(reader: DatasetReader, seq: str, frame: str, num_scales: int = 4) -> dict:
    """One stored frame as a B = 1 batch with the triplet dataset's keys (frame_ids=(0,)).

    Returns:
        "color" (1, 1, 3, H, W) float32 [0, 1] RGB; "gray" (1, 1, 1, H, W) Rec. 601 luma;
        "K" (1, S, 3, 3) float32 intrinsics at scales 0..S-1 (image size H // 2^s);
        "depth_gt" / "lidar_gt" (1, 1, H, W) metres (0 unknown) where the layer exists;
        "regions" (1, 1, H, W) int64 where the layer exists; "day_matched" (1, 1, 3, H, W)
        float32, the matched day rendering of the frame, where the layer exists; "seq", "frame":
        lists of one str.
    """
    rgb = reader.rgb(seq, frame)
    h, w = rgb.shape[:2]
    color = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)
    gray = luma(color)
    K = reader.meta(seq).K_array
    Ks = [scale_intrinsics(K, (w // 2**s) / w, (h // 2**s) / h) for s in range(num_scales)]
    batch = {
        "color": color[None, None],
        "gray": gray[None, None],
        "K": torch.from_numpy(np.stack(Ks)).float()[None],
        "seq": [seq],
        "frame": [frame],
    }
    if reader.has(seq, "depth"):
        batch["depth_gt"] = torch.from_numpy(reader.depth(seq, frame))[None, None]
    if reader.has(seq, "lidar"):
        batch["lidar_gt"] = torch.from_numpy(reader.lidar(seq, frame))[None, None]
    if reader.has(seq, "regions"):
        batch["regions"] = torch.from_numpy(reader.regions(seq, frame).astype(np.int64))[None, None]
    if reader.has(seq, "day_rgb"):
        day = torch.from_numpy(reader.day_rgb(seq, frame)).permute(2, 0, 1).float().div_(255.0)
        batch["day_matched"] = day[None, None]
    return batch


def frame_batches(reader: DatasetReader, entries: Iterable[tuple[str, str]], num_scales: int = 4) -> Iterator[dict]:
    """:func:`frame_batch` for each entry, in order."""
    for seq, frame in entries:
        yield frame_batch(reader, seq, frame, num_scales)


def split_output(output) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(depth (B, 1, h, w), enhanced (B, 3, h, w) or None) from a predictor's output."""
    if isinstance(output, Mapping):
        if "depth" not in output:
            raise EvaluationError(f"predictor returned a dict without 'depth' (keys {sorted(output)})")
        return output["depth"], output.get("enhanced")
    return output, None


def image_regions(
    reader: DatasetReader, seq: str, frame: str, thresholds: RegionThresholds
) -> tuple[np.ndarray, str]:
    """(regions (H, W) uint8, source): the dataset's labels where it has them ("labels"),
    otherwise thresholds on the input frame's luminance ("intensity")."""
    if reader.has(seq, "regions"):
        return reader.regions(seq, frame), "labels"
    return regions_from_intensity(reader.rgb(seq, frame), thresholds), "intensity"


def evaluate_predictions(
    reader: DatasetReader,
    split: str,
    predict_fn: PredictFn,
    protocol: DepthProtocol,
    gt_kind: Literal["dense", "sparse"],
    method: str,
    *,
    max_images: int = 0,
    batches: Iterable[dict] | None = None,
    region_thresholds: RegionThresholds = RegionThresholds(),
    out_path: str | os.PathLike | None = None,
    on_prediction: Callable[[str, str, dict, torch.Tensor, torch.Tensor | None], None] | None = None,
    progress: bool = False,
) -> dict:
    """Score ``predict_fn`` on ``split`` against ``gt_kind`` GT.

    Args:
        reader: the dataset.
        split: split name (night_test, day_test, ...).
        predict_fn: see the module docstring.
        protocol: the protocol (cap, min depth, scaling, resize, crop, clip).
        gt_kind: "dense" (the depth layer) or "sparse" (the lidar layer).
        method: the method's name, recorded in the result.
        max_images: score only the first N entries of the split (0 = all).
        batches: batches to feed ``predict_fn``, one per entry in split order with matching
            "seq"/"frame" keys; default :func:`frame_batches`. Batches of B > 1 are allowed.
        region_thresholds: for images without region labels.
        out_path: where to write the result JSON (atomically); None = don't write.
        on_prediction: called as ``f(seq, frame, batch, depth (1, h, w), enhanced (3, h, w) |
            None)`` for every image (the evaluate stage saves a few for the report).
        progress: show a tqdm bar.

    Returns:
        {the 7 metrics, "median_ratio_mean", "median_ratio_std", "regions": {...},
        "protocol": {cap_m, min_depth_m, median_scaling, resize, crop, clip, gt_kind, split,
        dataset, n_images, method, region_source, region_thresholds}}.

    Raises:
        SchemaError: the dataset lacks the GT layer for ``gt_kind`` on this split.
        EvaluationError: an image has no valid GT pixel (naming it), or the batches do not
            match the split entries.
    """
    result = evaluate_split(
        reader, split, predict_fn, protocol, (gt_kind,), method, max_images=max_images, batches=batches,
        region_thresholds=region_thresholds, on_prediction=on_prediction, progress=progress,
    )[gt_kind]
    if out_path is not None:
        io.write_json(Path(out_path), result)
    return result


def evaluate_split(
    reader: DatasetReader,
    split: str,
    predict_fn: PredictFn,
    protocol: DepthProtocol,
    gt_kinds: Sequence[str],
    method: str,
    *,
    max_images: int = 0,
    batches: Iterable[dict] | None = None,
    region_thresholds: RegionThresholds = RegionThresholds(),
    on_prediction: Callable[[str, str, dict, torch.Tensor, torch.Tensor | None], None] | None = None,
    progress: bool = False,
    keep_images: bool = False,
) -> dict[str, dict]:
    """:func:`evaluate_predictions` against several GT kinds with one prediction per image
    (the predictor runs once per frame whatever the number of GT kinds).

    Returns:
        {gt_kind: result} in the order of ``gt_kinds``; with ``keep_images`` each result also
        has "images": one :func:`stages.evaluation.metrics.evaluate_image` dict per scored
        frame, plus its "seq" and "frame", in the split file's order.
    """
    protocol.validate("protocol")
    if not gt_kinds:
        raise ValueError("evaluate_split: give at least one gt_kind")
    layers = {kind: _gt_layer(kind) for kind in gt_kinds}
    entries = split_entries(reader, split, max_images)
    if not entries:
        raise SchemaError(f"{reader.root}/splits/{split}.txt: the split is empty")
    for kind, layer in layers.items():
        missing = sorted({seq for seq, _ in entries if not reader.has(seq, layer)})
        if missing:
            raise SchemaError(
                f"{reader.root}: split {split} has no {kind} GT (layer '{layer}') for sequences {missing}"
            )
    if batches is None:
        batches = frame_batches(reader, entries)
    wanted = iter(entries)
    per_image: dict[str, list] = {kind: [] for kind in gt_kinds}
    sources = set()
    bar = tqdm(total=len(entries), desc=f"{method} {split}", disable=not progress)
    with torch.no_grad():
        for batch in batches:
            depth, enhanced = split_output(predict_fn(batch))
            if depth.ndim != 4 or depth.shape[1] != 1:
                raise EvaluationError(f"{method}: predictor must return depth (B, 1, h, w), got {tuple(depth.shape)}")
            for i, (seq, frame) in enumerate(zip(batch["seq"], batch["frame"])):
                expected = next(wanted, None)
                if expected != (seq, frame):
                    raise EvaluationError(
                        f"{method}: batches out of step with split {split}: got {seq} {frame}, expected {expected}"
                    )
                regions, source = image_regions(reader, seq, frame, region_thresholds)
                sources.add(source)
                pred = depth[i, 0].detach().cpu().double().numpy()
                for kind, layer in layers.items():
                    gt = getattr(reader, layer)(seq, frame)
                    name = f"{split} {seq} {frame}" + ("" if len(layers) == 1 else f" ({kind} GT)")
                    scored = evaluate_image(pred, gt, protocol, regions, name)
                    per_image[kind].append({"seq": seq, "frame": frame, **scored} if keep_images else scored)
                if on_prediction is not None:
                    on_prediction(seq, frame, batch, depth[i].detach().cpu(),
                                  None if enhanced is None else enhanced[i].detach().cpu())
                bar.update(1)
    bar.close()
    left = next(wanted, None)
    if left is not None:
        raise EvaluationError(f"{method}: batches ended before split {split} entry {left[0]} {left[1]}")
    results = {}
    for kind in gt_kinds:
        result = aggregate(per_image[kind])
        n_images = result.pop("n_images")
        result["protocol"] = {
            **protocol.record(),
            "gt_kind": kind,
            "split": split,
            "dataset": reader.info.name,
            "n_images": n_images,
            "method": method,
            "region_source": next(iter(sources)) if len(sources) == 1 else "mixed",
            "region_thresholds": {"under_max": region_thresholds.under_max, "over_min": region_thresholds.over_min},
        }
        if keep_images:
            result["images"] = per_image[kind]
        results[kind] = result
    return results
