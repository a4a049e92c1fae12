"""A sweep of DVC experiments run one after the other in the foreground: the driver of ``make sweep``.

``dvc exp run --queue -S 'key=a,b'`` followed by ``dvc queue start`` runs such a grid through a
background celery worker. On the 2-core machines of this project that worker is not reliable:
it failed a task without writing any log, and it shut down for an "empty queue" while a task
it had taken stayed "Running" for ever (one of nine tries). Both are known upstream
(treeverse/dvc#9143, treeverse/dvc#10427, treeverse/dvc#10562).

This driver expands the same ``-S`` grid with DVC's own parser (Hydra's sweep syntax, exactly
what ``--queue`` accepts: ``key=a,b`` is two points, ``seeds=[1024,1]`` one list value, several
``-S`` make their product), and runs each point with ``dvc exp run --temp``: DVC's executor in a
copy of the repository (``.dvc/tmp/exps/``), the workspace untouched, in this process's
foreground with its output streamed. Stages whose dependencies a point does not change are
restored from the run-cache, as in a queued run. Every finished point is an experiment
(``dvc exp show``); a failed point stops the sweep, naming it; running the sweep again after a
failure or a kill restores the finished points from the run-cache instead of training them again::

    python -m stages.tooling.sweep -S 'train_night.steps.mask=mh,none'
    python -m stages.tooling.sweep -S 'train_night.steps.lr=1e-4,2e-4' -S 'seeds=[1024]' --dry-run

At the end it prints ``dvc exp show --md --only-changed --drop '.*/'`` (one row per experiment).
"""
from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Sequence

from stages.config import InputError
from stages.tooling.repro import dvc_executable

SHOW = ["exp", "show", "--md", "--only-changed", "--drop", ".*/"]


class SweepError(InputError, ValueError):
    """A ``-S`` value that DVC's override syntax does not accept; the message names it."""


def expand(set_params: Sequence[str]) -> list[list[str]]:
    """The points of a ``-S`` grid, each as the ``-S`` values of one ``dvc exp run``.

    Args:
        set_params: ``dvc exp run -S`` values: ``key=value``, ``key=v1,v2`` (a sweep),
            ``+key=value`` (a key params.yaml lacks), ``file.yaml:key=value`` (another params file).

    Returns:
        One list per point, in DVC's order (the product over the swept keys); values of
        params.yaml carry no file prefix.

    Raises:
        SweepError: no values, or a value that is not an override (names it).
    """
    if not set_params:
        raise SweepError("no -S values: give at least one, e.g. -S 'train_night.steps.mask=mh,none'")
    from dvc.dependency.param import ParamsDependency
    from dvc.utils.cli_parse import to_path_overrides
    from dvc.utils.hydra import get_hydra_sweeps

    for value in set_params:
        if "=" not in value:
            raise SweepError(f"-S {value!r} is not KEY=VALUE (e.g. 'train_night.steps.mask=mh,none')")
    try:
        sweeps = get_hydra_sweeps(to_path_overrides(set_params))
    except Exception as exc:  # Hydra's parser and DVC raise their own types; both name the value
        raise SweepError(f"-S {' '.join(map(repr, set_params))}: {exc}") from exc
    return [[override if path == ParamsDependency.DEFAULT_PARAMS_FILE else f"{path}:{override}"
             for path, overrides in point.items() for override in overrides] for point in sweeps]


def exp_run_command(dvc: str, point: Sequence[str]) -> list[str]:
    """``dvc exp run --temp -S ...`` for one point."""
    command = [dvc, "exp", "run", "--temp"]
    for value in point:
        command += ["-S", value]
    return command


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stages.tooling.sweep", description=__doc__.split("\n\n")[0])
    parser.add_argument("-S", "--set-param", action="append", default=[], metavar="KEY=VALUES",
                        help="a `dvc exp run -S` value; comma-separated values sweep (repeatable: the product)")
    parser.add_argument("--dry-run", action="store_true", help="print the points and their commands, run nothing")
    args = parser.parse_args(argv)
    root = Path.cwd()
    if not (root / "dvc.yaml").is_file():
        parser.error(f"no dvc.yaml in {root}: run from the repository root")
    try:
        points = expand(args.set_param)
    except SweepError as exc:
        parser.error(str(exc))
    dvc = dvc_executable()
    print(f"{len(points)} experiment(s), one after the other, each in its own copy of the repository")
    for i, point in enumerate(points, 1):
        command = exp_run_command(dvc, point)
        print(f"[{i}/{len(points)}] {shlex.join(['dvc', *command[1:]])}", flush=True)
        if args.dry_run:
            continue
        try:
            done = subprocess.run(command, cwd=root)
        except KeyboardInterrupt:
            print(f"interrupted at point {i}/{len(points)}: the finished ones are experiments "
                  "(`dvc exp show`); the same command again restores them from the run-cache", file=sys.stderr)
            return 130
        if done.returncode != 0:
            print(f"error: point {i}/{len(points)} ({' '.join(point)}) failed with exit code {done.returncode}; "
                  f"{i - 1} finished before it are experiments (`dvc exp show`)", file=sys.stderr)
            return done.returncode
    if args.dry_run:
        return 0
    return subprocess.run([dvc, *SHOW], cwd=root).returncode


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))
