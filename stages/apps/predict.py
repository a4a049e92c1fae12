"""The ``predict`` command: a trained checkpoint + images, folders or videos -> depth maps,
depth arrays, the enhanced image and the bridge mask M_uc, one set of files per frame.

Command line (``nightsteps-predict`` is installed by the package; ``python -m stages.apps.predict``
is the same)::

    nightsteps-predict artifacts/train_night/steps/seed1024/checkpoints/best.pt night.png clips/ drive.mp4 \\
        --out predictions/ [--height 96 --width 320] [--scale 5.4 | --median-depth 12]

Python::

    from stages.apps.predict import predict
    frames = predict("artifacts/train_night/steps/seed1024", ["night.png"], "predictions/")

Inputs, in the order given:

* an image file (png, jpg, jpeg, bmp, tif, tiff, webp): one frame named after the file's stem;
* a folder: its image files (not sub-folders), sorted by name with numbers compared as numbers
  (``f2.png`` before ``f10.png``), each named after its stem;
* a video (mp4, avi, mov, mkv, m4v, webm; read with ``cv2.VideoCapture``): every frame, named
  ``<video-stem>_<index:06d>`` with index from 0.

Each frame is read as 8-bit RGB, resized to the network size with OpenCV ``INTER_AREA`` (as the
triplet dataset resizes training frames), run through the method's own preprocessing and
networks (:func:`stages.methods.load_predictor`), and written under ``out_dir`` as:

* ``<name>_depth.npy``: (H, W) float32 depth at the input frame's own resolution H x W. The
  network's disparity is upsampled bilinearly (``align_corners=False``), then converted with
  :func:`~stages.depth.nets.disp_to_depth` (so depth stays within the model's min/max depth).
  Self-supervised monocular depth is known only **up to an unknown scale**: the values are in
  the model's own unit unless ``scale`` (metres per unit, multiplies depth) or ``median_depth_m``
  (each frame rescaled so its median depth is that many metres) is given.
* ``<name>_depth.png``: the colour-mapped *inverse* depth (near = the top of the colour map,
  bright for ``magma``), same size. Range: per image, the 5th to 95th percentile of inverse
  depth (values outside are clipped; a constant map gets the colour map's middle colour), or,
  with ``depth_range=(near, far)``, a fixed range in the output's depth unit, the same for every
  frame (use it for videos: per-image ranges flicker).
* ``<name>_enhanced.png``: the image the depth net saw (STEPS's I' = clamp(I / x, 0, 1), or the
  classical / denoised input of HE / RNW variants), resized back to H x W bilinearly (its detail
  is that of the network size); only for methods with an enhancer.
* ``<name>_mask.png``: STEPS's bridge mask M_uc in (0, 1] as 8-bit gray (round(255 M)), resized
  back to H x W; STEPS only.

Methods without an enhancer (or without a mask) skip those files with a one-line note (stderr and
``metadata.json``), not an error. ``metadata.json`` (written last) records the checkpoint, the
method, the network size, the scale note, the colour mapping and every frame's files. Every file
is written atomically (:mod:`stages.io`).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import re
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Literal, Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from stages import io
from stages.config import ConfigError, build, to_dict
from stages.depth.nets import MIN_INPUT_SIZE, disp_to_depth
from stages.methods.upstream_checkpoints import resolve_checkpoint
from stages.methods.predictor import Predictor, load_predictor
from stages.training import CheckpointError

__all__ = ["PredictConfig", "PredictError", "Source", "SAVE_KINDS", "IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "collect_inputs",
           "colorize_depth", "predict", "run", "main"]

SAVE_KINDS = ("depth_png", "depth_npy", "enhanced", "mask")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")
# Monodepth2's test_simple maps disparity up to its 95th percentile; the 5th percentile as the
# lower end keeps a few far outliers (sky) from flattening the rest.
COLOR_PERCENTILES = (5.0, 95.0)
UNKNOWN_SCALE_NOTE = "depth is up to an unknown scale (self-supervised monocular depth): values are in the model's unit"


class PredictError(ValueError):
    """An input cannot be used (missing, unreadable, empty folder, unopenable video, clashing
    names); the message names the path."""


@dataclass(frozen=True)
class PredictConfig:
    """Options of the predict command (everything but the checkpoint, the inputs and out_dir),
    declared once: :func:`predict` takes them as keyword arguments and the command line's flags
    are made from these fields (``metadata["cli"]``: the argparse settings that differ from
    ``--<name-with-dashes>`` of the field's type)."""

    height: int | None = field(default=None, metadata={"gt": 0, "help": "network input height, multiple of 32, at least 64 (default: the trained size)"})
    width: int | None = field(default=None, metadata={"gt": 0, "help": "network input width, multiple of 32, at least 64 (default: the trained size)"})
    scale: float | None = field(default=None, metadata={"gt": 0, "help": "metres per model unit: multiplies the up-to-scale depth"})
    median_depth_m: float | None = field(default=None, metadata={
        "gt": 0, "help": "rescale each frame so its median depth is this many metres",
        "cli": {"flag": "--median-depth", "metavar": "METRES"}})
    device: str = field(default="cpu", metadata={"help": "torch device: cpu, cuda, cuda:1, ... (default: cpu)"})
    batch_size: int = field(default=1, metadata={"min": 1, "help": "frames per forward pass (default: 1)"})
    precision: Literal["fp32", "bf16"] = field(default="fp32", metadata={
        "help": "depth net arithmetic: fp32, or bf16 (about 1.5x faster on a CPU with native bfloat16, "
                "AVX512-BF16 or AMX, or on a GPU; depth within about 0.5 percent) (default: fp32)",
        "cli": {"choices": ("fp32", "bf16")}})
    save: tuple[str, ...] = field(default=SAVE_KINDS, metadata={
        "help": "outputs to write (default: all)", "cli": {"nargs": "+", "choices": SAVE_KINDS}})
    colormap: str = field(default="magma", metadata={"help": "matplotlib colour map of the depth PNG (default: magma)"})
    depth_range: tuple[float, float] | None = field(default=None, metadata={
        "gt": 0, "help": "fixed colour range of the depth PNG, in the output's depth unit (default: per-image "
                         "5th-95th percentile of inverse depth)",
        "cli": {"nargs": 2, "type": float, "metavar": ("NEAR", "FAR")}})

    def validate(self, section: str) -> None:
        def at(key: str) -> str:
            return f"{section}.{key} ({cli_flag(key)})"

        for key in ("height", "width"):
            value = getattr(self, key)
            if value is not None and (value % 32 or value < MIN_INPUT_SIZE):
                raise ConfigError(f"{at(key)}: {value} must be a multiple of 32 (the encoder's stride) and at least "
                                  f"{MIN_INPUT_SIZE} (the decoder's padding)")
        if self.scale is not None and self.median_depth_m is not None:
            raise ConfigError(f"{section}.scale / median_depth_m: give one of them, not both "
                              f"(scale={self.scale}, median_depth_m={self.median_depth_m})")
        unknown = [s for s in self.save if s not in SAVE_KINDS]
        if unknown or not self.save:
            raise ConfigError(f"{at('save')}: {list(self.save)} must be a non-empty subset of {list(SAVE_KINDS)}")
        if self.depth_range is not None and not self.depth_range[0] < self.depth_range[1]:
            raise ConfigError(f"{at('depth_range')}: need near < far, got {list(self.depth_range)}")
        import matplotlib  # here, not at import time: only the colour mapping needs it

        if self.colormap not in matplotlib.colormaps:
            raise ConfigError(f"{at('colormap')}: {self.colormap!r} is not a matplotlib colour map "
                              "(e.g. magma, plasma, viridis, turbo, gray)")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"{at('device')}: {self.device!r} but CUDA is not available here")


def cli_flag(name: str) -> str:
    """The command-line flag of :class:`PredictConfig` field ``name``."""
    f = {f.name: f for f in dataclasses.fields(PredictConfig)}[name]
    return f.metadata.get("cli", {}).get("flag", "--" + name.replace("_", "-"))


# ----------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class Source:
    """One input: an image file (one frame) or a video (``frames`` = the container's frame
    count, 0 when it does not say)."""

    path: Path
    kind: str  # "image" | "video"
    name: str  # the frame name (image) or the video's stem (prefix of its frame names)
    frames: int = 1


def _natural_key(path: Path) -> list:
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", path.name)]


def _image_source(path: Path) -> Source:
    if not cv2.haveImageReader(str(path)):
        raise PredictError(f"unreadable image {path}: OpenCV cannot decode it")
    return Source(path, "image", path.stem)


def _video_source(path: Path) -> Source:
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise PredictError(f"cannot open video {path} (cv2.VideoCapture failed: not a video, or a codec "
                               "this OpenCV build lacks)")
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        cap.release()
    return Source(path, "video", path.stem, max(count, 0))


def collect_inputs(inputs: Sequence[str | os.PathLike]) -> list[Source]:
    """Expand image files, folders and videos into :class:`Source` items, checking each.

    Raises:
        PredictError: no inputs; a path that does not exist; a file that is neither an image nor
            a video by its suffix; an image OpenCV cannot decode; a folder with no images; a
            video that cannot be opened; two inputs that would write the same output names.
    """
    if not inputs:
        raise PredictError("no inputs given (image files, folders of images, or videos)")
    sources: list[Source] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            images = sorted((p for p in path.iterdir() if p.is_file() and not p.name.startswith(".")
                             and p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)
            if not images:
                raise PredictError(f"folder {path} holds no images ({', '.join(IMAGE_SUFFIXES)})")
            sources.extend(_image_source(p) for p in images)
        elif path.is_file():
            suffix = path.suffix.lower()
            if suffix in IMAGE_SUFFIXES:
                sources.append(_image_source(path))
            elif suffix in VIDEO_SUFFIXES:
                sources.append(_video_source(path))
            else:
                raise PredictError(f"unsupported input {path}: expected an image ({', '.join(IMAGE_SUFFIXES)}), "
                                   f"a video ({', '.join(VIDEO_SUFFIXES)}) or a folder of images")
        else:
            raise PredictError(f"input not found: {path}")
    seen: dict[tuple[str, str], Path] = {}
    for s in sources:
        key = (s.kind, s.name)
        if key in seen:
            raise PredictError(f"{seen[key]} and {s.path} would both write outputs named {s.name!r}: "
                               "rename one, or predict them into separate --out folders")
        seen[key] = s.path
    return sources


def _read_image(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)  # 8-bit, 3 channels, whatever was stored
    if bgr is None:
        raise PredictError(f"unreadable image {path}: OpenCV cannot decode it")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _frames(sources: Sequence[Source]) -> Iterator[tuple[str, Source, int, np.ndarray]]:
    """(name, source, frame index, (H, W, 3) uint8 RGB) for every frame, videos decoded lazily."""
    for s in sources:
        if s.kind == "image":
            yield s.name, s, 0, _read_image(s.path)
            continue
        cap = cv2.VideoCapture(str(s.path))
        index = 0
        try:
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                yield f"{s.name}_{index:06d}", s, index, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                index += 1
        finally:
            cap.release()
        if index == 0:
            raise PredictError(f"video {s.path}: no frame could be decoded")


# ----------------------------------------------------------------------------- outputs


def colorize_depth(depth: np.ndarray, colormap: str = "magma",
                   depth_range: tuple[float, float] | None = None) -> np.ndarray:
    """Colour-map inverse depth.

    Args:
        depth: (H, W) positive depth (any unit).
        colormap: matplotlib colour map name.
        depth_range: (near, far) in the unit of ``depth``: inverse depth 1/far..1/near spans
            the map; None: the 5th..95th percentile of this image's inverse depth.

    Returns:
        (H, W, 3) uint8 RGB; near pixels get the top of the map, far ones the bottom, values
        outside the range are clipped; a constant map (no range) gets the middle colour.
    """
    import matplotlib

    if depth.ndim != 2:
        raise ValueError(f"colorize_depth: expected (H, W) depth, got shape {depth.shape}")
    inv = 1.0 / np.maximum(depth.astype(np.float64), 1e-12)
    if depth_range is None:
        lo, hi = np.percentile(inv, COLOR_PERCENTILES)
    else:
        lo, hi = 1.0 / depth_range[1], 1.0 / depth_range[0]
    if hi - lo <= 1e-12 * max(abs(hi), 1.0):
        t = np.full_like(inv, 0.5)
    else:
        t = np.clip((inv - lo) / (hi - lo), 0.0, 1.0)
    rgba = matplotlib.colormaps[colormap](t, bytes=True)
    return np.ascontiguousarray(rgba[..., :3])


def _resize_back(x: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(C, h, w) -> (C, height, width), bilinear with pixel centres (align_corners=False)."""
    if x.shape[-2:] == (height, width):
        return x
    return F.interpolate(x[None], size=(height, width), mode="bilinear", align_corners=False)[0]


def _to_uint8(x: torch.Tensor) -> np.ndarray:
    """(C, H, W) in [0, 1] -> (H, W, C) or (H, W) uint8, round(255 x)."""
    a = (x.clamp(0, 1) * 255.0).round().to(torch.uint8).permute(1, 2, 0).cpu().numpy()
    return a[..., 0] if a.shape[-1] == 1 else np.ascontiguousarray(a)


def _with_size(predictor: Predictor, height: int | None, width: int | None) -> Predictor:
    """The predictor at another network input size (the nets are fully convolutional; the
    frame-0 pipeline reads the size from ``predictor.cfg.data``)."""
    h, w = predictor.size
    h, w = height or h, width or w
    if (h, w) != predictor.size:
        cfg = predictor.cfg
        predictor.cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, height=h, width=w))
    return predictor


def _diagnose_checkpoint(file: Path) -> str | None:
    """A clearer message for a file that is not a nightsteps checkpoint (only on the error
    path: it reads the file again)."""
    try:
        state = torch.load(file, map_location="cpu", weights_only=True)
    except Exception:  # unreadable: the loader's own message says so
        return None
    hint = "expected a best.pt / last.pt written by stages.dag.train (or a training stage's output folder)"
    if not isinstance(state, dict):
        return f"{file} is not a nightsteps checkpoint: it holds a {type(state).__name__}, not a dict; {hint}"
    for key in ("format", "task", "modules"):
        if key not in state:
            keys = sorted(map(str, state))
            shown = keys[:8] + (["..."] if len(keys) > 8 else [])
            return (f"{file} is not a nightsteps checkpoint: missing key {key!r} (top-level keys: {shown}); {hint}")
    return None


def _load(checkpoint: str | os.PathLike, device: str, with_mask: bool, precision: str = "fp32"
          ) -> tuple[Predictor, Path]:
    file = resolve_checkpoint(checkpoint, "checkpoint")
    try:
        return load_predictor(file, device=device, with_mask=with_mask, precision=precision), file
    except ValueError as exc:
        if precision == "fp32":
            raise
        raise PredictError(f"--precision {precision}: {exc}") from exc
    except CheckpointError as exc:
        better = _diagnose_checkpoint(file)
        if better is None:
            raise
        raise CheckpointError(better) from exc


def _notes(predictor: Predictor, save: Sequence[str], out: dict) -> tuple[set[str], list[str]]:
    """Which of "enhanced" / "mask" were asked for and exist in the predictor's output ``out``,
    and one note line naming those asked for that the method does not produce."""
    cfg = predictor.cfg
    can, missing = set(), []
    for kind, key, what in (("enhanced", "enhanced", "no enhancer"), ("mask", "bridge_mask", "no bridge mask M_uc")):
        if kind in save and key in out:
            can.add(kind)
        elif kind in save:
            missing.append((kind, what))
    if not missing:
        return can, []
    files = " and ".join(f"<name>_{kind}.png" for kind, _ in missing)
    has = " and ".join(what for _, what in missing)
    return can, [f"note: method {cfg.method!r} (input_enhancement {cfg.input_enhancement!r}, denoise "
                 f"{cfg.denoise}) has {has}: {files} not written"]


def run(cfg: PredictConfig, checkpoint: str | os.PathLike, inputs: Sequence[str | os.PathLike],
        out_dir: str | os.PathLike, progress: bool = True) -> list[dict]:
    """Predict every frame of ``inputs`` with ``checkpoint``; write the files described in the
    module docstring under ``out_dir``.

    Args:
        cfg: the validated options.
        checkpoint: a ``best.pt`` / ``last.pt`` of a depth method (md2, he, rnw, steps, ...)
            written by :mod:`stages.dag.train`, or a training stage's output folder.
        inputs: image files, folders of images, videos.
        out_dir: output folder (created).
        progress: tqdm bar over frames (stderr).

    Returns:
        one dict per frame: "name", "source", "index" (frame index in a video, 0 for images),
        "height", "width" (the input's size), "depth_median", "depth_min", "depth_max" (output
        unit), "files" {kind: path}.

    Raises:
        PredictError: see :func:`collect_inputs`; an image that cannot be decoded when read.
        CheckpointError: missing checkpoint, not a nightsteps checkpoint (names the file and the
            missing key), not a depth model, weights that do not fit.
    """
    sources = collect_inputs(inputs)  # every input checked before the model is loaded
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise PredictError(f"--out {out_dir} exists and is not a folder")
    predictor, file = _load(checkpoint, cfg.device, with_mask="mask" in cfg.save, precision=cfg.precision)
    trained = predictor.size
    predictor = _with_size(predictor, cfg.height, cfg.width)
    can: set[str] = set()
    notes: list[str] = []
    mcfg = predictor.cfg.model
    known = [s.frames for s in sources]
    total = sum(known) if all(known) else None

    results: list[dict] = []
    pending: list[tuple[str, Source, int, np.ndarray]] = []
    bar = tqdm(total=total, unit="frame", desc="predict", disable=not progress, file=sys.stderr)

    def flush() -> None:
        h, w = predictor.size
        small = [cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA) if rgb.shape[:2] != (h, w) else rgb
                 for _, _, _, rgb in pending]
        x = torch.from_numpy(np.stack(small)).permute(0, 3, 1, 2).float().div_(255.0)
        with torch.inference_mode():
            out = {k: v.detach().to("cpu", torch.float32) for k, v in predictor.predict(x).items()}
            if not results:  # first batch: what this method produces
                found, said = _notes(predictor, cfg.save, out)
                can.update(found)
                notes.extend(said)
                for note in said:
                    tqdm.write(note, file=sys.stderr)
            for i, (name, src, index, rgb) in enumerate(pending):
                oh, ow = rgb.shape[:2]
                depth = disp_to_depth(_resize_back(out["disp"][i], oh, ow), mcfg.min_depth, mcfg.max_depth)[0]
                d = depth.numpy().astype(np.float32)
                if cfg.scale is not None:
                    d = d * np.float32(cfg.scale)
                elif cfg.median_depth_m is not None:
                    d = d * np.float32(cfg.median_depth_m / float(np.median(d)))
                files: dict[str, str] = {}
                if "depth_npy" in cfg.save:
                    files["depth_npy"] = str(out_dir / f"{name}_depth.npy")
                    io.write_npy(files["depth_npy"], d)
                if "depth_png" in cfg.save:
                    files["depth_png"] = str(out_dir / f"{name}_depth.png")
                    io.write_png(files["depth_png"], colorize_depth(d, cfg.colormap, cfg.depth_range))
                if "enhanced" in can:
                    files["enhanced"] = str(out_dir / f"{name}_enhanced.png")
                    io.write_png(files["enhanced"], _to_uint8(_resize_back(out["enhanced"][i], oh, ow)))
                if "mask" in can:
                    files["mask"] = str(out_dir / f"{name}_mask.png")
                    io.write_png(files["mask"], _to_uint8(_resize_back(out["bridge_mask"][i], oh, ow)))
                results.append({"name": name, "source": str(src.path), "index": index, "height": oh, "width": ow,
                                "depth_median": float(np.median(d)), "depth_min": float(d.min()),
                                "depth_max": float(d.max()), "files": files})
        bar.update(len(pending))
        pending.clear()

    names: set[str] = set()
    try:
        for frame in _frames(sources):
            if frame[0] in names:  # e.g. an image named like a video's frame
                raise PredictError(f"{frame[1].path}: output name {frame[0]!r} is already taken by another input")
            names.add(frame[0])
            pending.append(frame)
            if len(pending) == cfg.batch_size:
                flush()
        if pending:
            flush()
    finally:
        bar.close()

    if cfg.scale is not None:
        note = f"depth in metres: the model's depth multiplied by scale = {cfg.scale} (metres per unit, given by the user)"
    elif cfg.median_depth_m is not None:
        note = (f"depth in metres: each frame rescaled so its median depth is {cfg.median_depth_m} m (given by the "
                "user; the scale differs per frame)")
    else:
        note = UNKNOWN_SCALE_NOTE
    meta = {
        "checkpoint": str(file),
        "method": predictor.method,
        "input_enhancement": predictor.cfg.input_enhancement,
        "denoise": predictor.cfg.denoise,
        "checkpoint_step": predictor.info.get("step"),
        "trained_size": list(trained),
        "network_size": list(predictor.size),
        "scale_note": note,
        "scale": cfg.scale,
        "median_depth_m": cfg.median_depth_m,
        "depth_npy": "(H, W) float32 at each input's own resolution; disparity upsampled bilinearly, then "
                     f"converted with disp_to_depth ({mcfg.min_depth}-{mcfg.max_depth} model units)",
        "depth_png": {
            "encodes": "inverse depth; near = top of the colour map",
            "colormap": cfg.colormap,
            "range": ({"near": cfg.depth_range[0], "far": cfg.depth_range[1]} if cfg.depth_range is not None
                      else f"per image: {COLOR_PERCENTILES[0]:g}th-{COLOR_PERCENTILES[1]:g}th percentile of inverse depth"),
        },
        "options": to_dict(cfg),
        "notes": notes,
        "inputs": [str(Path(p)) for p in inputs],
        "frames": results,
    }
    io.write_json(out_dir / "metadata.json", meta)
    return results


def predict(checkpoint: str | os.PathLike, inputs: Sequence[str | os.PathLike] | str | os.PathLike,
            out_dir: str | os.PathLike, *, progress: bool = True, **options: Any) -> list[dict]:
    """Depth (and, for STEPS, the enhanced image and M_uc) for images, folders and videos.

    ``options`` are the fields of :class:`PredictConfig` (height, width, scale,
    median_depth_m, device, batch_size, precision, save, colormap, depth_range), validated (ConfigError
    names the one at fault, an unknown name included); ``inputs`` may be one path. See
    :func:`run` for the rest.

    Example::

        frames = predict("best.pt", ["clip.mp4"], "out/", depth_range=(2.0, 80.0))
        np.load(frames[0]["files"]["depth_npy"]).shape      # (H, W) of the video
    """
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    plain = {k: list(v) if isinstance(v, tuple) else v for k, v in options.items()}
    cfg = build(PredictConfig, plain, "predict")
    return run(cfg, checkpoint, list(inputs), out_dir, progress=progress)


# ----------------------------------------------------------------------------- command line


def _parser() -> argparse.ArgumentParser:
    """The command line: the checkpoint, the inputs, ``--out``, ``--no-progress`` and one flag
    per :class:`PredictConfig` field (unset flags keep the field's default)."""
    p = argparse.ArgumentParser(
        prog="nightsteps-predict",
        description="Depth (up to scale unless --scale / --median-depth), enhanced image and bridge mask M_uc "
                    "from a trained nightsteps checkpoint, for images, folders of images and videos.")
    p.add_argument("checkpoint", metavar="CHECKPOINT", help="best.pt / last.pt written by the train stage, or a training stage's output folder")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="image files, folders of images, videos (mp4, avi, ...)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    hints = typing.get_type_hints(PredictConfig)
    for f in dataclasses.fields(PredictConfig):
        cli = dict(f.metadata.get("cli", {}))
        flag = cli.pop("flag", cli_flag(f.name))
        if "type" not in cli:
            kinds = [t for t in typing.get_args(hints[f.name]) if t is not type(None)] or [hints[f.name]]
            cli["type"] = kinds[0] if kinds[0] in (int, float, str) else str
        p.add_argument(flag, dest=f.name, default=None, help=f.metadata["help"].replace("%", "%%"), **cli)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``nightsteps-predict``; returns 0, or exits with status 2 and a one-line error."""
    parser = _parser()
    args = vars(parser.parse_args(argv))
    fixed = {k: args.pop(k) for k in ("checkpoint", "inputs", "out", "no_progress")}
    options = {k: v for k, v in args.items() if v is not None}
    try:
        predict(fixed["checkpoint"], fixed["inputs"], fixed["out"], progress=not fixed["no_progress"], **options)
    except (PredictError, ConfigError, CheckpointError) as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    return 0


def cli() -> int:
    """The ``nightsteps-predict`` console script: :func:`main` with every user error in one line."""
    from stages.config import run_cli

    return run_cli(main, prog="nightsteps-predict")


if __name__ == "__main__":
    raise SystemExit(cli())
