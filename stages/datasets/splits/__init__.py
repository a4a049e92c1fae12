"""The STEPS release's split lists (package data, see CREDITS.md) and their readers.

Files shipped here::

    nuscenes/day_train_split.txt           scene tokens (52 day training scenes)
    nuscenes/night_train_split.txt         scene names (44 night training scenes)
    nuscenes/night_train_split_token.txt   the same 44 scenes as tokens (sorted)
    nuscenes/{day,night}_test_split.txt    CAM_FRONT key-frame file stems (500 each)
    robotcar/<session>/train_split.txt     chunks of timestamps separated by ``------``
    robotcar/<session>/test_split.txt      timestamps

Every reader takes an explicit folder (``splits_dir``) so a user can point a prepare stage
at their own lists in the same formats; ``None`` means the lists shipped here.
"""
from __future__ import annotations

import os
from importlib import resources
from pathlib import Path
from typing import Sequence, TypeVar

T = TypeVar("T")

ROBOTCAR_SESSIONS = ("2014-12-09-13-21-02", "2014-12-16-18-44-24")


class SplitError(ValueError):
    """A split list is missing or malformed; the message names the file and line."""


def splits_root(splits_dir: str | os.PathLike | None = None) -> Path:
    """Folder holding ``nuscenes/`` and ``robotcar/``: ``splits_dir`` or the packaged lists."""
    if splits_dir:
        root = Path(splits_dir)
        if not root.is_dir():
            raise SplitError(f"split folder not found: {root}")
        return root
    return Path(str(resources.files(__name__)))


def split_file(*parts: str, splits_dir: str | os.PathLike | None = None) -> Path:
    path = splits_root(splits_dir).joinpath(*parts)
    if not path.is_file():
        raise SplitError(f"missing split list: {path}")
    return path


def read_list(path: str | os.PathLike) -> list[str]:
    """First column of every non-empty, non-``#`` line, in file order.

    Raises:
        SplitError: naming the file when it holds no entry or repeats one.
    """
    path = Path(path)
    items: list[str] = []
    seen: dict[str, int] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        item = line.split()[0]
        if item in seen:
            raise SplitError(f"{path}:{lineno}: {item!r} repeats line {seen[item]}")
        seen[item] = lineno
        items.append(item)
    if not items:
        raise SplitError(f"{path}: no entries")
    return items


def read_chunks(path: str | os.PathLike) -> list[list[str]]:
    """RobotCar train lists: chunks of timestamps, a ``-----...`` line closing each chunk.

    ``#`` lines (the header and static frames the release commented out) are skipped, the
    second column is ignored and empty chunks are dropped. Each chunk is one sequence: the
    release takes neighbours as list-adjacent entries within a chunk.
    """
    path = Path(path)
    chunks: list[list[str]] = []
    current: list[str] = []
    seen: set[str] = set()
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("-----"):
            if current:
                chunks.append(current)
            current = []
            continue
        item = line.split()[0]
        if not item.isdigit():
            raise SplitError(f"{path}:{lineno}: expected a timestamp, got {item!r}")
        if item in seen:
            raise SplitError(f"{path}:{lineno}: timestamp {item} listed twice")
        seen.add(item)
        current.append(item)
    if current:
        chunks.append(current)
    if not chunks:
        raise SplitError(f"{path}: no entries")
    return chunks


def pick_evenly(items: Sequence[T], count: int) -> list[T]:
    """``count`` items spread evenly over ``items`` (the middle of each of ``count`` equal
    slices), in their original order; all items when ``count >= len(items)``."""
    n = len(items)
    if count <= 0:
        return []
    if count >= n:
        return list(items)
    return [items[int((i + 0.5) * n / count)] for i in range(count)]
