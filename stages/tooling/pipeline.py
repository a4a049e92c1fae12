"""How a stage notebook turns (params file, overrides, paths) into a validated config and a run,
for the stages of the stage table (:mod:`stages.tooling.stage_table`: which module runs a
stage, which params sections it reads).

Each stage notebook does only::

    cfg = load_stage_config("<stage>", params_path, overrides)
    result = run_stage("<stage>", cfg, **paths)

so the logic lives in tested modules and every notebook reads the same way.
"""
from __future__ import annotations

import importlib
import os
from typing import Any, Mapping

from stages.config import ConfigError, InputError, build, deep_merge, read_params, unset_keys
from stages.tooling.layout import day_checkpoint, day_run_dir, night_checkpoint, night_run_dir, sie_checkpoint, sie_run_dir
from stages.tooling.stage_table import RUNNERS, Runner

__all__ = ["STAGES", "DAG_KEYS", "load_stage_config", "run_stage", "trained_checkpoints", "seeds_of",
           # the artifact layout, kept importable from here for the stage modules that gather runs
           "day_checkpoint", "day_run_dir", "night_run_dir", "sie_checkpoint", "sie_run_dir"]


#: the stage notebooks by name: module, config class, params sections, entry point
#: (:data:`stages.tooling.stage_table.RUNNERS`, the one table of stages)
STAGES: dict[str, Runner] = RUNNERS


# Top-level keys of params.yaml that are not a stage's section: they shape the DAG itself
# (dvc.yaml's ${...}: which dataset, where the raw data lie, which variants, which seeds).
DAG_KEYS = ("data", "raw", "night_methods", "denoised_night_methods", "seeds")


def known_sections() -> list[str]:
    """Every top-level key params.yaml may hold: the DAG keys and each stage's sections."""
    return sorted(set(DAG_KEYS) | {sec.split(".")[0] for s in STAGES.values() for sec in s.sections})


def check_top_level(params: Mapping[str, Any], params_path: str | os.PathLike) -> None:
    """Refuse a top-level key no stage reads (a typo such as ``evalute:`` would otherwise be
    ignored while the stage runs on its defaults)."""
    import difflib

    known = known_sections()
    unknown = sorted(set(params) - set(known))
    if unknown:
        hints = []
        for key in unknown:
            close = difflib.get_close_matches(str(key), known, n=1)
            hints.append(f"'{key}'" + (f" (did you mean '{close[0]}'?)" if close else ""))
        raise ConfigError(f"{params_path}: unknown top-level section(s) {', '.join(hints)}; known: {known}")


def _section(params: Mapping[str, Any], dotted: str, params_path: str | os.PathLike) -> Mapping[str, Any]:
    node: Any = params
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise ConfigError(f"{params_path}: section '{dotted}' not found (missing '{part}')")
        node = node[part]
    if node is None:
        return {}
    if not isinstance(node, Mapping):
        raise ConfigError(f"{params_path}: section '{dotted}' must be a mapping, got {node!r}")
    return node


def spec(stage: str) -> Runner:
    if stage not in STAGES:
        raise ConfigError(f"unknown stage {stage!r}; known stages: {sorted(STAGES)}")
    return STAGES[stage]


def config_class(stage: str) -> type:
    """The stage's config dataclass."""
    s = spec(stage)
    return getattr(importlib.import_module(s.module), s.config_class)


def merged_sections(stage: str, params: Mapping[str, Any], params_path: str | os.PathLike = "<params>",
                    variant: str | None = None) -> tuple[list[str], dict]:
    """(the section names, their merge in order) that configure ``stage``; ConfigError for
    an unknown top-level section, a missing section or a missing variant."""
    check_top_level(params, params_path)
    merged: dict = {}
    names = []
    for section in spec(stage).sections:
        if "{variant}" in section:
            if not variant:
                raise ConfigError(f"stage {stage!r} needs a variant (one of {sorted(params.get('train_night', {}))})")
            section = section.format(variant=variant)
        names.append(section)
        merged = deep_merge(merged, _section(params, section, params_path))
    return names, merged


def unset_stage_keys(stage: str, params: Mapping[str, Any], variant: str | None = None) -> list[str]:
    """The keys of ``stage``'s config that ``params`` leaves to the dataclass defaults
    (:func:`stages.config.unset_keys`); none for profiles/default.yaml, which is complete."""
    return unset_keys(config_class(stage), merged_sections(stage, params, variant=variant)[1])


def load_stage_config(
    stage: str,
    params_path: str | os.PathLike | Mapping[str, Any] = "params.yaml",
    overrides: Mapping[str, Any] | None = None,
    variant: str | None = None,
    seed: int | None = None,
) -> Any:
    """Read the stage's params sections, apply ``overrides`` (papermill-injected mapping for
    this stage's merged section) and validate into the stage's config dataclass.

    ``params_path`` may also be an already-loaded params mapping (profiles, tests).
    ``seed`` (the DAG's seeds matrix) replaces ``engine.seed`` of a training stage, after
    ``overrides``.

    Raises:
        ConfigError: an unknown top-level section, a missing section, or a bad value (named).
    """
    s = spec(stage)
    if isinstance(params_path, Mapping):
        params, params_path = params_path, "<params>"
    else:
        params = read_params(params_path)
    names, merged = merged_sections(stage, params, params_path, variant)
    merged = deep_merge(merged, overrides)
    cls = config_class(stage)
    if seed is not None:
        import dataclasses

        if "engine" not in {f.name for f in dataclasses.fields(cls)}:
            raise ConfigError(f"stage {stage!r} trains nothing: it takes no seed (got seed={seed!r})")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ConfigError(f"stage {stage!r}: seed must be an integer, got {seed!r}")
        merged = deep_merge(merged, {"engine": {"seed": seed}})
    return build(cls, merged, "+".join(names))


def run_stage(stage: str, cfg: Any, **paths: Any) -> Any:
    """Run the stage's ``run(cfg, **paths)``."""
    s = spec(stage)
    return getattr(importlib.import_module(s.module), s.function)(cfg, **paths)


def stage_arguments(stage: str, required_only: bool = False) -> list[str]:
    """The keyword arguments the stage's entry point takes besides ``cfg`` (with
    ``required_only``, those without a default)."""
    import inspect

    s = spec(stage)
    fn = getattr(importlib.import_module(s.module), s.function)
    variadic = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    return [name for name, p in inspect.signature(fn).parameters.items()
            if name != "cfg" and p.kind not in variadic
            and not (required_only and p.default is not inspect.Parameter.empty)]


#: the row name of the day prior in the evaluate stage's metrics (artifacts/metrics/<ds>/day.json)
DAY_PRIOR = "day"
#: rows named ``oracle_*`` see the matched day views of the night frames (kind "oracle"): the day
#: prior scored on them (``oracle_day_views``), and night variants trained on them
#: (``data.train_views: day_matched``, e.g. ``oracle_md2``), which are scored on them too
ORACLE_PREFIX = "oracle_"
#: the day prior on the matched day renderings of the night frames (stage score_day)
ORACLE_DAY_VIEWS = "oracle_day_views"
#: the day prior with its BatchNorm statistics re-estimated on the night training frames and no
#: weight changed (AdaBN; stage score_day): what a night method gets without training
DAY_NIGHT_BN = "day_night_bn"


def seeds_of(params: Mapping[str, Any], params_path: str | os.PathLike = "<params>") -> list[int]:
    """The ``seeds`` list every night variant is trained with (dvc.yaml's matrix).

    Raises:
        ConfigError: not a non-empty list of distinct integers.
    """
    seeds = params.get("seeds")
    if (not isinstance(seeds, list) or not seeds
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in seeds)):
        raise ConfigError(f"{params_path}: seeds must be a non-empty list of integers, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"{params_path}: seeds {seeds} lists a seed more than once")
    return list(seeds)


def trained_checkpoints(params_path: str | os.PathLike | Mapping[str, Any] = "params.yaml",
                        root: str | os.PathLike = "artifacts") -> dict[tuple[str, int], str]:
    """Every night run the DAG trains: (variant, seed) -> its ``best.pt``, for each variant of
    ``night_methods`` (stage train_night) then ``denoised_night_methods`` (stage
    train_night_denoised), each with every seed of ``seeds``, by the paths dvc.yaml gives them
    (``<root>/train_night/<variant>/seed<seed>/checkpoints/best.pt``). The day prior of
    seed s is :func:`day_checkpoint` (s), its pretrained SIE :func:`sie_checkpoint` (s).

    Raises:
        ConfigError: a list is malformed, names a variant without a ``train_night`` section,
            names a variant twice, puts a ``denoise: true`` variant in ``night_methods``
            (whose stage passes no denoiser) or a ``denoise: false`` one in
            ``denoised_night_methods``; or ``seeds`` is malformed.
    """
    if isinstance(params_path, Mapping):
        params, params_path = params_path, "<params>"
    else:
        params = read_params(params_path)
    variants = params.get("train_night") or {}
    lists = {}
    for key in ("night_methods", "denoised_night_methods"):
        methods = params.get(key, [] if key == "denoised_night_methods" else None)
        if not isinstance(methods, list) or not all(isinstance(m, str) for m in methods):
            raise ConfigError(f"{params_path}: {key} must be a list of variant names, got {methods!r}")
        unknown = [m for m in methods if m not in variants]
        if unknown:
            raise ConfigError(f"{params_path}: {key} {unknown} have no section under train_night")
        for m in methods:
            merged = deep_merge(params.get("train_common") or {}, variants[m] or {})
            on_day_views = (merged.get("data") or {}).get("train_views", "frames") == "day_matched"
            if on_day_views != m.startswith(ORACLE_PREFIX):
                raise ConfigError(
                    f"{params_path}: {key} lists {m!r}, whose train_night.{m}.data.train_views is "
                    f"{'day_matched' if on_day_views else 'frames'}: a variant trained on the matched day views "
                    f"is an oracle row and must be named {ORACLE_PREFIX}<name> (it is scored on the day views), "
                    f"and only such variants may carry that prefix")
            denoise = bool(merged.get("denoise", False))
            if denoise != (key == "denoised_night_methods"):
                other = "denoised_night_methods" if denoise else "night_methods"
                raise ConfigError(f"{params_path}: {key} lists {m!r}, whose train_night.{m}.denoise is "
                                  f"{str(denoise).lower()}: list it under {other}")
        lists[key] = methods
    every = lists["night_methods"] + lists["denoised_night_methods"]
    repeated = sorted({m for m in every if every.count(m) > 1})
    if repeated:
        raise ConfigError(f"{params_path}: {repeated} listed more than once in night_methods / denoised_night_methods")
    seeds = seeds_of(params, params_path)
    return {(m, seed): night_checkpoint(m, seed, root) for m in every for seed in seeds}


def main(argv: list[str] | None = None) -> int:
    """Run one stage without a notebook, e.g. under torchrun on several GPUs::

        torchrun --standalone --nproc_per_node 8 -m stages.tooling.pipeline train_night --variant steps \\
            --seed 1024 --path data_dir=data/nuscenes --path out_dir=artifacts/train_night/steps/seed1024 \\
            --path day_checkpoint=artifacts/train_day/seed1024/checkpoints/best.pt \\
            --path sie_checkpoint=artifacts/pretrain_sie/seed1024/checkpoints/best.pt

    The config is validated exactly as in the notebook (params file + ``--set`` overrides);
    ``--seed`` replaces ``engine.seed`` as the DAG's seeds matrix does. A ``--path`` name the
    stage does not take is refused, naming those it takes.
    """
    import argparse
    import json

    import yaml

    parser = argparse.ArgumentParser(prog="python -m stages.tooling.pipeline", description=main.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("stage", choices=sorted(STAGES))
    parser.add_argument("--variant", default=None,
                        help="train_night variant (md2, he, rnw, steps, ...); for score, the scored row's method")
    parser.add_argument("--seed", type=int, default=None,
                        help="training stages: replaces engine.seed; for score, the scored run's seed")
    parser.add_argument("--params", default="params.yaml", help="params file (default params.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a key of the stage's merged section, dotted (engine.max_steps=10); "
                             "the value is read as YAML")
    parser.add_argument("--path", action="append", default=[], metavar="NAME=PATH",
                        help="a path argument of the stage's run() (data_dir, out_dir, ...)")
    args = parser.parse_args(argv)

    overrides: dict = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            parser.error(f"--set expects KEY=VALUE, got {item!r}")
        node = overrides
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = yaml.safe_load(value)
    paths = {}
    for item in args.path:
        name, sep, value = item.partition("=")
        if not sep or not name:
            parser.error(f"--path expects NAME=PATH, got {item!r}")
        paths[name] = value
    accepted = stage_arguments(args.stage)
    unknown = sorted(set(paths) - set(accepted))
    if unknown:
        parser.error(f"stage {args.stage} takes no --path {', '.join(unknown)}; it takes: {', '.join(accepted)}")
    if "params_path" in accepted:
        paths.setdefault("params_path", args.params)
    # stage score takes the variant and the seed as run() arguments (dvc.yaml's -p method / -p seed),
    # not as config: they name the scored run, and its config comes from the checkpoint
    variant, seed = args.variant, args.seed
    if "method" in accepted and variant is not None:
        paths.setdefault("method", variant)
        variant = None
    if "seed" in accepted and seed is not None:
        paths.setdefault("seed", seed)
        seed = None
    missing = [name for name in stage_arguments(args.stage, required_only=True) if name not in paths]
    if missing:
        parser.error(f"stage {args.stage} needs {' '.join(f'--path {n}=VALUE' for n in missing)}")
    try:
        cfg = load_stage_config(args.stage, args.params, overrides, variant=variant, seed=seed)
    except ConfigError as exc:
        parser.exit(2, f"error: {exc}\n")
    try:
        result = run_stage(args.stage, cfg, **paths)
    except InputError as exc:  # bad input (a config, a refused checkpoint): one line naming it
        parser.exit(2, f"error: {exc}\n")
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(result, indent=1, default=str))
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))
