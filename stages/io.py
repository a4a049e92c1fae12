"""Atomic file writing: every output is written to a temporary path beside its target and
renamed into place, so a killed job never leaves a half-written file under the final name."""
from __future__ import annotations

import contextlib
import json
import os
import pickle
import re
import tempfile
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
import torch


_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success rename it to ``path``.

    The temporary name keeps the target's suffix so libraries that infer a format from the
    extension (OpenCV, numpy, torch) behave. On an exception the temporary file is removed
    and any existing ``path`` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp creates the file 0600; give the result the mode a plain open() would
        os.chmod(tmp_path, 0o666 & ~_UMASK)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike, data: Any) -> None:
    """Write ``data`` as indented JSON (keys in insertion order), atomically."""
    write_text(path, json.dumps(data, indent=2) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing file: {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON: {exc}") from exc


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an 8-bit image atomically. ``image``: (H, W) uint8, or (H, W, 3) uint8 in **RGB**
    order (converted to OpenCV's BGR here, the one place that knows about it)."""
    if image.dtype != np.uint8:
        raise ValueError(f"{path}: PNG data must be uint8, got {image.dtype}")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    with atomic_path(path) as tmp:
        # compression level fixed so output bytes are deterministic across runs
        if not cv2.imwrite(str(tmp), image, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
            raise OSError(f"could not write PNG: {path}")


def read_png(path: str | os.PathLike, color: bool = True) -> np.ndarray:
    """Read a PNG as (H, W, 3) uint8 RGB (``color``) or (H, W) uint8. Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing image: {path}")
    flag = cv2.IMREAD_COLOR if color else cv2.IMREAD_UNCHANGED
    image = cv2.imread(str(path), flag)
    if image is None:
        raise ValueError(f"corrupt or unreadable image: {path}")
    if color:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    elif image.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel image, got shape {image.shape}")
    return image


def write_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        np.save(tmp, array, allow_pickle=False)


def read_npy(path: str | os.PathLike) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing array: {path}")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise ValueError(f"corrupt or unreadable array: {path} ({exc})") from exc


def load_torch(path: str | os.PathLike, error: type[Exception] = ValueError) -> Any:
    """``torch.load(path, map_location="cpu", weights_only=True)`` with one-line errors naming
    the file, raised as ``error``. A file that needs arbitrary unpickling (a pickled module, a
    hostile payload) is refused for safety: torch's own message would advise
    ``weights_only=False``, the wrong advice for a file of unknown origin, so it is not repeated.

    Raises:
        ``error``: the file is refused, truncated or not a torch file.
    """
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        text = str(exc)
        found = re.search(r"Unsupported global: GLOBAL (\S+)", text)
        if found:  # the pickle asks for a Python object: loading it could run code
            raise error(f"{path}: refused for safety: it holds the pickled Python object {found.group(1)}, "
                        "beyond tensors and plain data, which could run code when loaded") from None
        detail = re.search(r"WeightsUnpickler error:\s*(.+)", text)
        reason = detail.group(1).strip() if detail else text.splitlines()[0]
        raise error(f"corrupt or unreadable checkpoint {path}: {reason}") from None
    except Exception as exc:  # torch raises several types for truncated / foreign files
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise error(f"corrupt or unreadable checkpoint {path}: {first}") from None
