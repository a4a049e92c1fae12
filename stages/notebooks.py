"""The stage notebooks, written from one specification so that every notebook has the same
shape: a markdown header (purpose, inputs, outputs, params section), a papermill
``parameters`` cell of plain values, ``cfg = load_stage_config(...)``, ``result =
run_stage(...)``, then display-only cells.

``python -m stages.notebooks`` rewrites ``notebooks/<stage>.ipynb`` (committed without
outputs); ``python -m stages.notebooks --check`` fails if a committed notebook differs from
what this file would write. dvc.yaml runs them with papermill, e.g.::

    papermill notebooks/generate.ipynb artifacts/notebooks/generate.ipynb \
        -p params_path params.yaml -p out_dir data/synthnight ...

Papermill injects only the values it is given and does not recompute anything derived in
the parameters cell, so that cell holds scalars and paths only; ``overrides`` (a mapping,
passed with ``-y``) is validated like params.yaml itself.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import nbformat

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"


@dataclass(frozen=True)
class NotebookSpec:
    stage: str
    title: str
    purpose: str
    inputs: str
    outputs: str
    section: str
    paths: dict[str, str]  # parameter name -> default path (dvc.yaml passes the real ones)
    display: tuple[str, ...] = ()  # display-only code cells
    variant: str | None = None  # default variant for parameterised stages (train_night)
    extra_markdown: str = ""


def _image_cell(path_expr: str) -> str:
    return (
        "from IPython.display import Image, display\n"
        f"display(Image(filename=str({path_expr})))"
    )


def _markdown_file_cell(path_expr: str) -> str:
    return (
        "from pathlib import Path\nfrom IPython.display import Markdown, display\n"
        f"display(Markdown(Path({path_expr}).read_text()))"
    )


SPECS: tuple[NotebookSpec, ...] = (
    NotebookSpec(
        stage="generate",
        title="Generate SynthNight",
        purpose="Render the embedded procedural night/day driving benchmark: day and night "
        "sequences with dense and LiDAR-like depth, exposure-region labels, moving-object masks, "
        "poses, and matched day renderings of the night test frames.",
        inputs="params.yaml section `generate`",
        outputs="`data/synthnight/` (the dataset schema), `artifacts/generate/` (contact sheet, realism statistics)",
        section="generate",
        paths={"out_dir": "data/synthnight", "figures_dir": "artifacts/generate"},
        display=(
            _image_cell("Path(figures_dir) / 'contact_sheet.png'"),
            _markdown_file_cell("Path(figures_dir) / 'realism.md'"),
        ),
    ),
)


def _source(text: str) -> list[str]:
    return text.splitlines(keepends=True)


def build_notebook(spec: NotebookSpec) -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.metadata = {
        "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
        "language_info": {"name": "python"},
    }
    header = (
        f"# {spec.title}\n\n{spec.purpose}\n\n"
        f"- **Inputs:** {spec.inputs}\n- **Outputs:** {spec.outputs}\n"
        f"- **Params section:** `{spec.section}`\n\n"
        "Run by `dvc repro` through papermill; run it by hand with different values through the "
        "`parameters` cell or `papermill ... -y 'overrides: {key: value}'`."
        + (f"\n\n{spec.extra_markdown}" if spec.extra_markdown else "")
    )
    params_lines = ['params_path = "params.yaml"', "overrides = {}  # mapping merged over the params section"]
    if spec.variant is not None:
        params_lines.append(f'variant = "{spec.variant}"')
    params_lines += [f'{name} = "{default}"' for name, default in spec.paths.items()]
    params_cell = nbformat.v4.new_code_cell("\n".join(params_lines))
    params_cell.metadata["tags"] = ["parameters"]
    variant_arg = ", variant=variant" if spec.variant is not None else ""
    load_cell = (
        "from stages.config import to_dict\n"
        "from stages.pipeline import load_stage_config, run_stage\n\n"
        f'cfg = load_stage_config("{spec.stage}", params_path, overrides{variant_arg})\n'
        "to_dict(cfg)"
    )
    path_kwargs = ", ".join(f"{name}={name}" for name in spec.paths)
    run_cell = f'result = run_stage("{spec.stage}", cfg, {path_kwargs})\nresult'
    cells = [
        nbformat.v4.new_markdown_cell(header),
        params_cell,
        nbformat.v4.new_code_cell(load_cell),
        nbformat.v4.new_code_cell(run_cell),
    ]
    cells += [nbformat.v4.new_code_cell(code) for code in spec.display]
    nb.cells = cells
    # cell ids are random by default; fixed ids keep the committed files stable
    for i, cell in enumerate(nb.cells):
        cell["id"] = f"{spec.stage}-{i}"
    return nb


def render(spec: NotebookSpec) -> str:
    return json.dumps(build_notebook(spec), indent=1, sort_keys=True, ensure_ascii=False) + "\n"


def write_all(out_dir: Path = NOTEBOOK_DIR) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for spec in SPECS:
        path = out_dir / f"{spec.stage}.ipynb"
        path.write_text(render(spec))
        written.append(path)
    return written


def stale(out_dir: Path = NOTEBOOK_DIR) -> list[str]:
    """Names of stage notebooks that are missing or differ from their specification."""
    return [
        spec.stage
        for spec in SPECS
        if not (out_dir / f"{spec.stage}.ipynb").is_file()
        or (out_dir / f"{spec.stage}.ipynb").read_text() != render(spec)
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Write or check the stage notebooks.")
    parser.add_argument("--check", action="store_true", help="fail if a notebook is out of date")
    args = parser.parse_args(argv)
    if args.check:
        bad = stale()
        if bad:
            print(f"out-of-date notebooks: {bad}; run `make notebooks`", file=sys.stderr)
            return 1
        print("notebooks up to date")
        return 0
    for path in write_all():
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
