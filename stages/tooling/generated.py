"""The command line shared by the writers of generated files (the stage notebooks,
:mod:`stages.tooling.notebooks`; the pipeline files, :mod:`stages.tooling.dvc_yaml`): write
them, or with ``--check`` exit 1 naming those that differ from their source."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable, Iterable


def main(argv: list[str] | None, what: str, make_target: str, stale: Callable[[], list[str]],
         write_all: Callable[[], Iterable[Path | str]], prog: str | None = None) -> int:
    """``what``: the files in words ("notebooks"); ``make_target``: the target that rewrites them."""
    parser = argparse.ArgumentParser(prog=prog, description=f"Write or check the {what}.")
    parser.add_argument("--check", action="store_true", help=f"fail if one of the {what} is out of date")
    args = parser.parse_args(argv)
    if args.check:
        bad = stale()
        if bad:
            print(f"out-of-date {what}: {bad}; run `make {make_target}`", file=sys.stderr)
            return 1
        print(f"{what} up to date")
        return 0
    for path in write_all():
        print(f"wrote {path}")
    return 0
