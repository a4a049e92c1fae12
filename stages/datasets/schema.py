"""The on-disk contract every dataset writes (SynthNight and the real-dataset adapters alike),
so every later stage runs unchanged on any of them.

Layout under a dataset root ``data/<name>/``::

    dataset.json                         DatasetInfo: name, source, version, height, width,
                                         depth_cap_m, camera_model, notes
    sequences/<seq>/meta.json            SequenceMeta: condition (day|night), K (3x3, pixels,
                                         for the stored images), fps, frame names in time order
    sequences/<seq>/rgb/<frame>.png      8-bit colour, stored RGB-correct (PNG channel order)
    sequences/<seq>/depth/<frame>.npy    dense GT depth, metres, float32 (H, W); 0 = unknown
    sequences/<seq>/lidar/<frame>.npy    sparse GT depth, metres, float32 (H, W); 0 = no return
    sequences/<seq>/regions/<frame>.png  uint8 (H, W): 0 normal, 1 under-, 2 over-exposed
                                         (stages.imaging.REGION_*)
    sequences/<seq>/moving/<frame>.png   uint8 (H, W): 1 on independently moving objects
    sequences/<seq>/day_rgb/<frame>.png  matched day rendering of a night frame (same pose)
    sequences/<seq>/poses.txt            one line per frame: 12 floats, the top 3x4 rows of the
                                         camera-to-world matrix, row-major (metres)
    splits/<split>.txt                   "<seq> <frame>" per line

Camera convention: pinhole, x right, y down, z forward (OpenCV); K maps camera coordinates
to pixel coordinates whose integer values are pixel centres.

All writers are atomic (temporary file, then rename). All readers raise errors naming the
file that is missing, corrupt or inconsistent.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Literal, Sequence

import numpy as np

from stages import io
from stages.config import InputError

SCHEMA_VERSION = 1
SPLITS = ("day_train", "night_train", "night_val", "night_test", "day_test")
OPTIONAL_LAYERS = ("depth", "lidar", "regions", "moving", "day_rgb")


class SchemaError(InputError, ValueError):
    """A dataset on disk does not follow the schema; the message names the file."""


def check_split_names(names: Sequence[str], where: str) -> None:
    """Refuse a split name the schema does not define (a misspelled split would otherwise be
    skipped or fail late): ``ConfigError`` naming the parameter ``where`` and :data:`SPLITS`."""
    from stages.config import ConfigError

    bad = [n for n in names if n not in SPLITS]
    if bad:
        raise ConfigError(f"{where}: {', '.join(map(repr, bad))} {'is not a split' if len(bad) == 1 else 'are not splits'} "
                          f"of the dataset schema; the splits are {', '.join(SPLITS)}")


@dataclass(frozen=True)
class DatasetInfo:
    """Contents of ``dataset.json``. ``height``/``width``: stored image size in pixels;
    ``depth_cap_m``: the evaluation cap this dataset's protocol uses, metres."""

    name: str
    source: str
    height: int
    width: int
    depth_cap_m: float
    camera_model: str = "pinhole"
    version: int = SCHEMA_VERSION
    notes: str = ""


@dataclass(frozen=True)
class SequenceMeta:
    """Contents of ``meta.json``. ``K``: 3x3 intrinsics in pixels for the stored images."""

    condition: Literal["day", "night"]
    K: tuple[tuple[float, float, float], ...]
    frames: tuple[str, ...]
    fps: float = 10.0
    layers: tuple[str, ...] = field(default=())  # which OPTIONAL_LAYERS exist for this sequence
    extra: dict = field(default_factory=dict)  # dataset-specific (e.g. nuScenes sample tokens)

    @property
    def K_array(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64)


# ----------------------------------------------------------------------------- writing

def write_dataset_info(root: str | os.PathLike, info: DatasetInfo) -> None:
    io.write_json(Path(root) / "dataset.json", dataclasses.asdict(info))


def write_sequence_meta(root: str | os.PathLike, seq: str, meta: SequenceMeta) -> None:
    K = np.asarray(meta.K, dtype=np.float64)
    if K.shape != (3, 3):
        raise SchemaError(f"sequence {seq}: K must be 3x3, got shape {K.shape}")
    bad = [layer for layer in meta.layers if layer not in OPTIONAL_LAYERS]
    if bad:
        raise SchemaError(f"sequence {seq}: unknown layers {bad}; known: {OPTIONAL_LAYERS}")
    data = dataclasses.asdict(meta)
    data["K"] = K.tolist()
    data["frames"] = list(meta.frames)
    data["layers"] = list(meta.layers)
    io.write_json(Path(root) / "sequences" / seq / "meta.json", data)


def write_frame(
    root: str | os.PathLike,
    seq: str,
    frame: str,
    rgb: np.ndarray,
    depth: np.ndarray | None = None,
    lidar: np.ndarray | None = None,
    regions: np.ndarray | None = None,
    moving: np.ndarray | None = None,
    day_rgb: np.ndarray | None = None,
) -> None:
    """Write one frame's layers. ``rgb``/``day_rgb``: (H, W, 3) uint8 RGB; ``depth``/``lidar``:
    (H, W) float metres (0 = unknown); ``regions``/``moving``: (H, W) uint8."""
    base = Path(root) / "sequences" / seq
    io.write_png(base / "rgb" / f"{frame}.png", rgb)
    if depth is not None:
        io.write_npy(base / "depth" / f"{frame}.npy", np.asarray(depth, dtype=np.float32))
    if lidar is not None:
        io.write_npy(base / "lidar" / f"{frame}.npy", np.asarray(lidar, dtype=np.float32))
    if regions is not None:
        io.write_png(base / "regions" / f"{frame}.png", np.asarray(regions, dtype=np.uint8))
    if moving is not None:
        io.write_png(base / "moving" / f"{frame}.png", np.asarray(moving, dtype=np.uint8))
    if day_rgb is not None:
        io.write_png(base / "day_rgb" / f"{frame}.png", day_rgb)


def write_poses(root: str | os.PathLike, seq: str, poses: np.ndarray) -> None:
    """``poses``: (N, 4, 4) camera-to-world, metres."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise SchemaError(f"sequence {seq}: poses must be (N, 4, 4), got {poses.shape}")
    lines = [" ".join(f"{v:.9g}" for v in p[:3].reshape(-1)) for p in poses]
    io.write_text(Path(root) / "sequences" / seq / "poses.txt", "\n".join(lines) + "\n")


def write_split(root: str | os.PathLike, split: str, entries: Iterable[tuple[str, str]]) -> None:
    lines = [f"{seq} {frame}" for seq, frame in entries]
    io.write_text(Path(root) / "splits" / f"{split}.txt", "\n".join(lines) + ("\n" if lines else ""))


# ----------------------------------------------------------------------------- reading

class DatasetReader:
    """Read a dataset in the schema. Cheap to construct; sequence metadata is cached.

    Example::

        ds = DatasetReader("data/synthnight")
        seq, frame = ds.split("night_test")[0]
        rgb = ds.rgb(seq, frame)          # (H, W, 3) uint8
        K = ds.meta(seq).K_array           # (3, 3) pixels
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        info_path = self.root / "dataset.json"
        if not info_path.is_file():
            raise SchemaError(f"not a dataset (missing {info_path})")
        raw = io.read_json(info_path)
        try:
            self.info = DatasetInfo(**raw)
        except TypeError as exc:
            raise SchemaError(f"{info_path}: {exc}") from exc
        if self.info.version != SCHEMA_VERSION:
            raise SchemaError(f"{info_path}: schema version {self.info.version}, expected {SCHEMA_VERSION}")
        self._meta: dict[str, SequenceMeta] = {}

    # -- metadata
    def sequences(self) -> list[str]:
        seq_dir = self.root / "sequences"
        return sorted(p.name for p in seq_dir.iterdir() if p.is_dir()) if seq_dir.is_dir() else []

    def meta(self, seq: str) -> SequenceMeta:
        if seq not in self._meta:
            path = self.root / "sequences" / seq / "meta.json"
            raw = io.read_json(path)
            try:
                K = np.asarray(raw["K"], dtype=np.float64)
                if K.shape != (3, 3):
                    raise SchemaError(f"{path}: K must be 3x3, got shape {K.shape}")
                meta = SequenceMeta(
                    condition=raw["condition"],
                    K=tuple(tuple(float(v) for v in row) for row in K),
                    frames=tuple(raw["frames"]),
                    fps=float(raw.get("fps", 10.0)),
                    layers=tuple(raw.get("layers", ())),
                    extra=dict(raw.get("extra", {})),
                )
            except KeyError as exc:
                raise SchemaError(f"{path}: missing key {exc}") from exc
            if meta.condition not in ("day", "night"):
                raise SchemaError(f"{path}: condition must be 'day' or 'night', got {meta.condition!r}")
            self._meta[seq] = meta
        return self._meta[seq]

    def split(self, name: str) -> list[tuple[str, str]]:
        path = self.root / "splits" / f"{name}.txt"
        if not path.is_file():
            raise SchemaError(f"missing split file: {path}")
        entries = []
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) != 2:
                raise SchemaError(f"{path}:{lineno}: expected '<seq> <frame>', got {line!r}")
            entries.append((parts[0], parts[1]))
        return entries

    def neighbour(self, seq: str, frame: str, offset: int) -> str | None:
        """Name of the frame ``offset`` steps away in time, or None past the sequence ends."""
        frames = self.meta(seq).frames
        try:
            i = frames.index(frame)
        except ValueError:
            raise SchemaError(f"frame {frame!r} not listed in {self.root}/sequences/{seq}/meta.json") from None
        j = i + offset
        return frames[j] if 0 <= j < len(frames) else None

    def poses(self, seq: str) -> np.ndarray:
        """(N, 4, 4) camera-to-world in metres, one per frame in ``meta(seq).frames`` order."""
        path = self.root / "sequences" / seq / "poses.txt"
        if not path.is_file():
            raise SchemaError(f"missing poses: {path}")
        try:
            rows = np.loadtxt(path, ndmin=2)
        except ValueError as exc:
            raise SchemaError(f"{path}: unreadable ({exc})") from exc
        if rows.shape[1] != 12 or rows.shape[0] != len(self.meta(seq).frames):
            raise SchemaError(
                f"{path}: expected {len(self.meta(seq).frames)} rows of 12 numbers, got {rows.shape}"
            )
        out = np.tile(np.eye(4), (rows.shape[0], 1, 1))
        out[:, :3, :] = rows.reshape(-1, 3, 4)
        return out

    # -- layers
    def _path(self, seq: str, layer: str, frame: str, ext: str) -> Path:
        return self.root / "sequences" / seq / layer / f"{frame}.{ext}"

    def has(self, seq: str, layer: str) -> bool:
        return layer in self.meta(seq).layers

    def rgb(self, seq: str, frame: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        image = io.read_png(self._path(seq, "rgb", frame, "png"), color=True)
        self._check_size(image, seq, "rgb", frame)
        return image

    def day_rgb(self, seq: str, frame: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB: the matched day rendering of a night frame."""
        return io.read_png(self._path(seq, "day_rgb", frame, "png"), color=True)

    def depth(self, seq: str, frame: str) -> np.ndarray:
        """(H, W) float32 dense depth in metres, 0 = unknown."""
        return self._depth_layer(seq, "depth", frame)

    def lidar(self, seq: str, frame: str) -> np.ndarray:
        """(H, W) float32 sparse depth in metres, 0 = no return."""
        return self._depth_layer(seq, "lidar", frame)

    def regions(self, seq: str, frame: str) -> np.ndarray:
        """(H, W) uint8: 0 normal, 1 under-exposed, 2 over-exposed."""
        return io.read_png(self._path(seq, "regions", frame, "png"), color=False)

    def moving(self, seq: str, frame: str) -> np.ndarray:
        """(H, W) uint8: 1 on independently moving objects."""
        return io.read_png(self._path(seq, "moving", frame, "png"), color=False)

    def _depth_layer(self, seq: str, layer: str, frame: str) -> np.ndarray:
        path = self._path(seq, layer, frame, "npy")
        array = io.read_npy(path)
        if array.ndim != 2 or array.dtype != np.float32:
            raise SchemaError(f"{path}: expected (H, W) float32 metres, got {array.shape} {array.dtype}")
        return array

    def _check_size(self, image: np.ndarray, seq: str, layer: str, frame: str) -> None:
        h, w = image.shape[:2]
        if (h, w) != (self.info.height, self.info.width):
            raise SchemaError(
                f"{self._path(seq, layer, frame, 'png')}: size {w}x{h} differs from dataset.json "
                f"{self.info.width}x{self.info.height}"
            )


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after resizing an image by (sx, sy) with pixel centres preserved.

    With integer pixel coordinates at pixel centres, resizing maps u -> (u + 0.5) * s - 0.5,
    so fx, fy scale by s and cx -> (cx + 0.5) * sx - 0.5.
    """
    K = np.asarray(K, dtype=np.float64).copy()
    if K.shape != (3, 3):
        raise SchemaError(f"K must be 3x3, got shape {K.shape}")
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def crop_intrinsics(K: np.ndarray, left: float, top: float) -> np.ndarray:
    """Intrinsics after cropping ``left`` columns and ``top`` rows off an image."""
    K = np.asarray(K, dtype=np.float64).copy()
    K[0, 2] -= left
    K[1, 2] -= top
    return K


def validate_entries(reader: DatasetReader, entries: Sequence[tuple[str, str]], split: str) -> None:
    """Check every split entry names a known sequence and frame; error names the split file."""
    for seq, frame in entries:
        if frame not in reader.meta(seq).frames:
            raise SchemaError(f"{reader.root}/splits/{split}.txt: frame {seq} {frame} is not in meta.json")


def splat_depth(u: np.ndarray, v: np.ndarray, z: np.ndarray, height: int, width: int) -> np.ndarray:
    """Rasterise points into a sparse depth map, keeping the nearest point per pixel (z-buffer).

    Args:
        u, v: (N,) continuous pixel coordinates, integer values at pixel centres (so the
            pixel a point falls in is ``floor(u + 0.5)``, ``floor(v + 0.5)``).
        z: (N,) depth in metres; points with ``z <= 0`` or outside the image are dropped.
        height, width: size of the map in pixels.

    Returns:
        (height, width) float32 metres, 0 where no point landed.
    """
    u, v, z = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (u, v, z))
    if not (u.shape == v.shape == z.shape):
        raise ValueError(f"splat_depth: u, v, z must have the same length, got {u.shape}, {v.shape}, {z.shape}")
    col = np.floor(u + 0.5)
    row = np.floor(v + 0.5)
    keep = (z > 0) & np.isfinite(z) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    out = np.full((height, width), np.inf)
    # minimum.at is unbuffered, so of several points in one pixel the nearest wins
    np.minimum.at(out, (row[keep].astype(np.int64), col[keep].astype(np.int64)), z[keep])
    out[np.isinf(out)] = 0.0
    return out.astype(np.float32)


BUILDING_MARKER = ".building"


def reset_dataset_dir(root: str | os.PathLike) -> Path:
    """Make ``root`` ready for a fresh build and mark it as being built.

    A folder that already holds a dataset (``dataset.json``) or an interrupted build (the
    marker file) is emptied; an empty or missing folder is created; any other non-empty
    folder is refused so a wrong path never deletes someone's files. Write ``dataset.json``
    last and then call :func:`finish_dataset_dir`: readers reject a folder without it.
    """
    import shutil

    root = Path(root)
    if root.exists() and not root.is_dir():
        raise SchemaError(f"output path exists and is not a folder: {root}")
    if root.is_dir() and any(root.iterdir()):
        if not ((root / "dataset.json").is_file() or (root / BUILDING_MARKER).is_file()):
            raise SchemaError(
                f"refusing to overwrite {root}: it is not empty and holds no dataset.json "
                f"(not a dataset written by this project)"
            )
        (root / "dataset.json").unlink(missing_ok=True)
        io.write_text(root / BUILDING_MARKER, "build in progress\n")
        for child in root.iterdir():
            if child.name == BUILDING_MARKER:
                continue
            shutil.rmtree(child) if child.is_dir() else child.unlink()
    io.write_text(root / BUILDING_MARKER, "build in progress\n")
    return root


def finish_dataset_dir(root: str | os.PathLike) -> None:
    """Remove the build marker once ``dataset.json`` is written."""
    root = Path(root)
    if not (root / "dataset.json").is_file():
        raise SchemaError(f"{root}: dataset.json must be written before the build is finished")
    (root / BUILDING_MARKER).unlink(missing_ok=True)
