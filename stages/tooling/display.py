"""What the stage notebooks show after their run cell: each display cell of a notebook written by
:mod:`stages.tooling.notebooks` is one call of a function here, so that the display logic is
tested Python, not source text inside the notebook generator.

Every function takes a path and optional further parts joined onto it
(``show_image(figures_dir, "contact_sheet.png")``), shows the file(s) with IPython's rich
display (inline in Jupyter and in papermill's executed copy; a plain repr elsewhere) and returns
None, so that the call's value adds no ``Out[]`` line to the cell. A missing file raises
FileNotFoundError naming it: a display cell that shows nothing would hide a broken stage.

A training run (summary and learning curves) is shown by
:func:`stages.tooling.display_run.show_run`, apart, so that the notebooks of stages that train
nothing do not depend on the training package.
"""
from __future__ import annotations

from pathlib import Path

from IPython.display import Image, Markdown, display


def existing(path: str | Path, parts: tuple[str, ...] = ()) -> Path:
    """``path / parts...``, or FileNotFoundError naming it."""
    target = Path(path).joinpath(*parts)
    if not target.exists():
        raise FileNotFoundError(f"nothing to show: {target} does not exist")
    return target


def show_image(path: str | Path, *parts: str) -> None:
    """Show one PNG/JPEG file, ``path / parts...``."""
    display(Image(filename=str(existing(path, parts))))


def show_markdown(path: str | Path, *parts: str) -> None:
    """Render one Markdown file, ``path / parts...`` (a stage's table or report)."""
    display(Markdown(existing(path, parts).read_text()))


def show_images_in(path: str | Path, *parts: str) -> None:
    """Every ``*.png`` of the folder ``path / parts...`` in name order, each under its stem."""
    folder = existing(path, parts)
    for image in sorted(folder.glob("*.png")):
        print(image.stem)
        display(Image(filename=str(image)))
