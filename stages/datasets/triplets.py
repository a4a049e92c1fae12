"""A torch Dataset of frame triplets (0, -1, +1) over a split of any dataset in the schema.

Item layout (the project's batch convention; the DataLoader adds the batch dimension B):

* ``"color"``: (F, 3, H, W) float32 RGB in [0, 1], frames in ``frame_ids`` order (index 0 is
  the target frame 0);
* ``"gray"``: (F, 1, H, W) Rec. 601 luma of ``"color"``;
* ``"K"``: (S, 3, 3) float32 intrinsics in pixels at scales 0..S-1 (image size
  ``(H >> s, W >> s)``), from :func:`schema.scale_intrinsics`;
* with ``with_gt`` (where the dataset has the layer), at the stored (native) size, not resized:
  ``"depth_gt"`` / ``"lidar_gt"`` (1, H0, W0) float32 metres, 0 = unknown; ``"regions"``
  (1, H0, W0) int64 (0 normal, 1 under, 2 over); ``"moving"`` (1, H0, W0) bool;
  ``"day_matched"`` (3, H, W) float32, the matched day rendering of frame 0, resized like
  ``"color"`` (it is an image of the same view);
* ``"pose_gt"``: (F, 4, 4) float32 ``T_target_to_source`` per frame id (identity for 0) when the
  sequence has poses;
* ``"day_color"``: (3, H, W) float32, an unpaired day frame drawn from ``day_split``
  deterministically from (seed, index), when ``day_split`` is given;
* ``"seq"``, ``"frame"``: strings; ``"index"``: int.

``views="day_matched"`` makes ``"color"`` (every frame of the item) the matched day renderings
(``day_rgb`` layer: the same camera, pose and scene in daylight) instead of the frames: the
same-frames, same-budget day counterfactual of a night training run. Every sequence of the
split must have the layer (SynthNight writes it for its night splits).

Resizing uses OpenCV ``INTER_AREA``. Augmentation (``augment=True``): a horizontal flip (p = 0.5)
and a colour jitter (brightness, contrast and saturation factors in [0.8, 1.2], a hue shift in
[-0.1, 0.1] of the hue circle: monodepth2's ColorJitter(0.2, 0.2, 0.2, 0.1)), the same for every
frame of the item; the flip mirrors K (cx -> W - 1 - cx) and
the poses (T -> M T M, M = diag(-1, 1, 1, 1)) and the GT layers. Draws are deterministic in
(seed, epoch, index); call :meth:`TripletDataset.set_epoch` to vary them across epochs.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from stages.datasets import schema
from stages.imaging import luma

_MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])
# Decoded, resized frames kept per dataset (per DataLoader worker): 256 MiB holds every frame
# of a SynthNight train split at 96x320 several times over; beyond it frames are decoded anew.
FRAME_CACHE_BYTES = 256 * 2**20


def _resize(image: np.ndarray, height: int | None, width: int | None) -> np.ndarray:
    if height is None or (image.shape[0] == height and image.shape[1] == width):
        return image
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def _to_tensor(rgb: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(rgb.transpose(2, 0, 1).copy()).float().div_(255.0)


def _jitter(color: torch.Tensor, b: float, c: float, s: float, h: float) -> torch.Tensor:
    """Brightness x b, contrast x c about the mean gray, saturation x s about the gray,
    hue rotated by h turns; ``color`` (F, 3, H, W) in [0, 1]."""
    import kornia

    out = (color * b).clamp(0, 1)
    mean = luma(out).mean(dim=(-3, -2, -1), keepdim=True)
    out = ((out - mean) * c + mean).clamp(0, 1)
    g = luma(out)
    out = ((out - g) * s + g).clamp(0, 1)
    if h != 0.0:
        out = kornia.enhance.adjust_hue(out, h * 2 * np.pi).clamp(0, 1)
    return out


#: what ``"color"`` shows: the split's frames, or their matched day renderings
VIEWS = ("frames", "day_matched")


class TripletDataset(Dataset):
    """Triplets (or single frames) of a split.

    Args:
        root: dataset root in the schema.
        split: split name (day_train, night_train, night_val, night_test, day_test).
        frame_ids: time offsets to load, target first; (0,) for evaluation.
        height, width: resize images to this size (both or neither); None keeps the stored size.
        num_scales: number of intrinsics scales S in ``"K"``.
        with_gt: add the ground-truth layers the dataset has.
        day_split: a split (of the same dataset) to draw ``"day_color"`` from.
        augment: horizontal flip + colour jitter.
        seed: seed of the augmentation and day-frame draws.
        cache_bytes: keep up to this many bytes of decoded, resized RGB frames (uint8) in
            memory, so that later epochs skip the PNG decode and the resize (the items are
            the same bit for bit); 0 turns the cache off.

    Raises:
        SchemaError: a missing or empty split, an entry whose neighbours are missing,
            malformed metadata; the message names the file. Reading a missing or corrupt
            image raises FileNotFoundError / ValueError naming the image.

    Example::

        ds = TripletDataset("data/synthnight", "night_train", height=96, width=320)
        item = ds[0]
        item["color"].shape   # (3, 3, 96, 320)
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str,
        frame_ids: Sequence[int] = (0, -1, 1),
        height: int | None = None,
        width: int | None = None,
        num_scales: int = 4,
        with_gt: bool = False,
        day_split: str | None = None,
        augment: bool = False,
        seed: int = 0,
        cache_bytes: int = FRAME_CACHE_BYTES,
        views: str = "frames",
    ):
        self.reader = schema.DatasetReader(root)
        self.root = Path(root)
        self.split = split
        self.frame_ids = tuple(int(f) for f in frame_ids)
        if not self.frame_ids or self.frame_ids[0] != 0:
            raise ValueError(f"frame_ids must start with 0 (the target frame), got {frame_ids}")
        if (height is None) != (width is None):
            raise ValueError(f"give both height and width or neither, got height={height}, width={width}")
        if height is not None and (height < 1 or width < 1):
            raise ValueError(f"height and width must be positive, got {height}x{width}")
        if num_scales < 1:
            raise ValueError(f"num_scales must be >= 1, got {num_scales}")
        if views not in VIEWS:
            raise ValueError(f"views must be one of {VIEWS}, got {views!r}")
        self.views = views
        self.height, self.width = height, width
        self.num_scales = num_scales
        self.with_gt = with_gt
        self.augment = augment
        self.seed = seed
        self.epoch = 0
        if cache_bytes < 0:
            raise ValueError(f"cache_bytes must be >= 0, got {cache_bytes}")
        self.cache_bytes = int(cache_bytes)
        self._rgb_cache: dict[tuple[str, str, str], np.ndarray] = {}
        self._rgb_cache_used = 0
        self._index: dict[str, dict[str, int]] = {}
        split_path = self.root / "splits" / f"{split}.txt"
        self.entries = self.reader.split(split)
        if not self.entries:
            raise schema.SchemaError(f"split {split} of {self.root} is empty ({split_path})")
        self._check_entries(self.entries, split)
        if views == "day_matched":
            lacking = sorted({seq for seq, _ in self.entries if not self.reader.has(seq, "day_rgb")})
            if lacking:
                raise schema.SchemaError(
                    f"views day_matched: sequences {lacking[:5]} of split {split} ({split_path}) have no day_rgb "
                    f"layer (matched day renderings); {self.root / 'sequences' / lacking[0]} lacks day_rgb/")
        self.day_entries: list[tuple[str, str]] = []
        if day_split is not None:
            self.day_entries = self.reader.split(day_split)
            if not self.day_entries:
                raise schema.SchemaError(
                    f"split {day_split} of {self.root} is empty ({self.root / 'splits' / f'{day_split}.txt'})")
            self._check_entries(self.day_entries, day_split, offsets=(0,))

    def _frames(self, seq: str) -> dict[str, int]:
        """Frame name -> position in time of ``seq`` (cached)."""
        if seq not in self._index:
            meta_path = self.root / "sequences" / seq / "meta.json"
            if not meta_path.is_file():
                raise schema.SchemaError(f"sequence {seq} has no {meta_path}")
            self._index[seq] = {f: i for i, f in enumerate(self.reader.meta(seq).frames)}
        return self._index[seq]

    def _neighbour(self, seq: str, frame: str, offset: int) -> str:
        frames = self.reader.meta(seq).frames
        return frames[self._frames(seq)[frame] + offset]

    def _check_entries(self, entries, split, offsets=None) -> None:
        split_path = self.root / "splits" / f"{split}.txt"
        offsets = self.frame_ids if offsets is None else offsets
        for seq, frame in entries:
            try:
                index = self._frames(seq)
            except schema.SchemaError as exc:
                raise schema.SchemaError(f"{split_path}: {exc}") from exc
            if frame not in index:
                raise schema.SchemaError(
                    f"{split_path}: frame {seq} {frame} is not listed in {self.root / 'sequences' / seq / 'meta.json'}")
            i, n = index[frame], len(index)
            for off in offsets:
                if not 0 <= i + off < n:
                    raise schema.SchemaError(
                        f"{split_path}: frame {seq} {frame} has no neighbour at offset {off:+d} "
                        f"(list only frames with all of frame_ids {self.frame_ids})")

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draws (deterministic in (seed, epoch, index))."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.entries)

    # -------------------------------------------------------------- item
    def _size(self) -> tuple[int, int]:
        if self.height is not None:
            return self.height, self.width
        return self.reader.info.height, self.reader.info.width

    def _rgb(self, seq: str, frame: str, views: str | None = None) -> np.ndarray:
        """(h, w, 3) uint8 RGB of ``seq``/``frame`` at the output size (``views``: "frames",
        or "day_matched" for its day rendering; default this dataset's), from the cache when it
        is there (read-only: callers copy before they change it)."""
        views = self.views if views is None else views
        key = (seq, frame, views)
        image = self._rgb_cache.get(key)
        if image is None:
            read = self.reader.day_rgb if views == "day_matched" else self.reader.rgb
            image = _resize(read(seq, frame), *self._size())
            if self._rgb_cache_used + image.nbytes <= self.cache_bytes:
                image.setflags(write=False)
                self._rgb_cache[key] = image
                self._rgb_cache_used += image.nbytes
        return image

    def intrinsics(self, seq: str, flip: bool = False) -> torch.Tensor:
        """(S, 3, 3) float32 intrinsics of ``seq`` at every scale of the output size."""
        K0 = self.reader.meta(seq).K_array
        h0, w0 = self.reader.info.height, self.reader.info.width
        h, w = self._size()
        out = []
        for s in range(self.num_scales):
            hs, ws = max(1, h >> s), max(1, w >> s)
            K = schema.scale_intrinsics(K0, ws / w0, hs / h0)
            if flip:
                K[0, 2] = ws - 1 - K[0, 2]
            out.append(K)
        return torch.from_numpy(np.stack(out)).float()

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self.entries):
            raise IndexError(f"index {index} out of range for split {self.split} ({len(self.entries)} items)")
        seq, frame = self.entries[index]
        rng = np.random.default_rng([self.seed, self.epoch, index])
        flip = bool(self.augment and rng.random() < 0.5)
        jitter = (rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.2), rng.uniform(-0.1, 0.1))
        h, w = self._size()
        names = [self._neighbour(seq, frame, off) for off in self.frame_ids]
        frames = [self._rgb(seq, name) for name in names]
        color = torch.stack([_to_tensor(f) for f in frames])
        if flip:
            color = color.flip(-1)
        if self.augment:
            color = _jitter(color, *jitter)
        item = {"color": color, "gray": luma(color), "K": self.intrinsics(seq, flip), "seq": seq,
                "frame": frame, "index": index}
        meta = self.reader.meta(seq)
        if (self.root / "sequences" / seq / "poses.txt").is_file():
            poses = self.reader.poses(seq)
            cw = {f: poses[self._frames(seq)[n]] for f, n in zip(self.frame_ids, names)}
            rel = []
            for f in self.frame_ids:
                T = np.linalg.inv(cw[f]) @ cw[0]  # target camera -> source camera
                rel.append(_MIRROR @ T @ _MIRROR if flip else T)
            item["pose_gt"] = torch.from_numpy(np.stack(rel)).float()
        if self.with_gt:
            def layer(t: torch.Tensor) -> torch.Tensor:
                return t.flip(-1) if flip else t

            if self.reader.has(seq, "depth"):
                item["depth_gt"] = layer(torch.from_numpy(self.reader.depth(seq, frame))[None])
            if self.reader.has(seq, "lidar"):
                item["lidar_gt"] = layer(torch.from_numpy(self.reader.lidar(seq, frame))[None])
            if self.reader.has(seq, "regions"):
                item["regions"] = layer(torch.from_numpy(self.reader.regions(seq, frame).astype(np.int64))[None])
            if self.reader.has(seq, "moving"):
                item["moving"] = layer(torch.from_numpy(self.reader.moving(seq, frame) > 0)[None])
            if self.reader.has(seq, "day_rgb"):
                item["day_matched"] = layer(_to_tensor(_resize(self.reader.day_rgb(seq, frame), h, w)))
        if self.day_entries:
            dseq, dframe = self.day_entries[int(rng.integers(len(self.day_entries)))]
            item["day_color"] = _to_tensor(self._rgb(dseq, dframe, views="frames"))
        return item
